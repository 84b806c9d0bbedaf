"""The operator console's landmark preview: the best camera's face crop with its 68 points and
the failing QA checks named, written to STORE/<capture_id>/landmarks_preview.jpg.
"""
from __future__ import annotations

import numpy as np


#: height in pixels of the operator console's landmark preview (DESIGN "Next": the QA advice and
#: landmark preview within a second)
PREVIEW_HEIGHT_PX = 480
PREVIEW_FILE = "landmarks_preview.jpg"


def draw_landmark_preview(crop: np.ndarray, points: np.ndarray, qa=None, *, height_px: int = PREVIEW_HEIGHT_PX,
                          quality: int = 85) -> bytes:
    """A small JPEG of the best camera's face crop with its 68 landmarks drawn, for the operator (§5.1 QA).

    crop: (h, w, 3) uint8 BGR full-resolution face crop; points: (68, 2) crop pixels (iBUG order);
    qa: the capture's QA list of ``{check, ok, ...}`` — the failing checks are named in a caption.
    Returns the JPEG bytes of an image ``height_px`` tall (width keeps the crop's aspect): the points as
    green dots joined per iBUG contour (jaw, brows, nose, eyes, lips), a red caption strip when a check fails.
    """
    import cv2

    crop = np.asarray(crop)
    if crop.ndim != 3 or crop.shape[2] != 3 or crop.shape[0] < 2 or crop.shape[1] < 2:
        raise ValueError(f"draw_landmark_preview: crop must be (h, w, 3) uint8 BGR, got shape {crop.shape}")
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    s = height_px / crop.shape[0]
    w = max(1, int(round(crop.shape[1] * s)))
    if s < 0.5:   # a full-resolution crop: nearest samples at twice the size, then a 2x2 box (<1 ms vs ~11 ms)
        crop = cv2.resize(crop, (2 * w, 2 * height_px), interpolation=cv2.INTER_NEAREST)
    img = cv2.resize(crop, (w, height_px), interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
    img = np.ascontiguousarray(img, dtype=np.uint8)
    p = pts * s   # pixel centres: (0, 0) is the centre of the top-left pixel, same for both scales up to s/2 px
    ok = np.isfinite(p).all(axis=1)
    shift = 4   # sub-pixel drawing: coordinates in 1/16 px
    q = np.round(np.where(ok[:, None], p, 0) * (1 << shift)).astype(np.int32)
    if len(q) == 68:
        contours = [(0, 17, False), (17, 22, False), (22, 27, False), (27, 31, False), (31, 36, False),
                    (36, 42, True), (42, 48, True), (48, 60, True), (60, 68, True)]
        for a, b, closed in contours:
            if ok[a:b].all():
                cv2.polylines(img, [q[a:b]], closed, (80, 200, 80), 1, cv2.LINE_AA, shift)
    r = max(2, int(round(height_px / 240)))
    for (x, y), good in zip(q, ok):
        if good:
            cv2.circle(img, (int(x), int(y)), r << shift, (0, 255, 0), -1, cv2.LINE_AA, shift)
    failing = [str(item.get("check", "")) for item in (qa or []) if isinstance(item, dict) and not item.get("ok", True)]
    if failing:
        text = "check: " + ", ".join(failing)
        scale = 0.5 * height_px / 480
        (tw, th), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
        bar = th + base + 8
        img[-bar:] = (img[-bar:] * 0.35).astype(np.uint8)
        img[-bar:, :, 2] = np.maximum(img[-bar:, :, 2], 110)
        cv2.putText(img, text, (6, height_px - base - 4), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1, cv2.LINE_AA)
    good_jpeg, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not good_jpeg:
        raise ValueError("draw_landmark_preview: OpenCV could not encode the preview JPEG")
    return buf.tobytes()


def preview_path(store, capture_id: str):
    """STORE/<capture_id>/landmarks_preview.jpg, or None without a store or with an id that names no folder."""
    from pathlib import Path

    if not store or not capture_id or "/" in capture_id or "\\" in capture_id or capture_id in (".", ".."):
        return None
    return Path(store) / capture_id / PREVIEW_FILE

