"""Landmark misses on annotated photos: which photos a backend failed on, and a picture of each.

A miss is a photo where the backend found no face at the annotated one, or whose points lie
more than :data:`MISS_NME` (normalised mean error, :func:`.evaluate.nme`) from the annotation:
the face was not found or the points landed elsewhere.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

#: NME above which the points count as landed elsewhere
MISS_NME = 0.5


def is_miss(nme_value: float | None) -> bool:
    """True for no matched face (None) or an NME above :data:`MISS_NME`."""
    return nme_value is None or not np.isfinite(nme_value) or nme_value > MISS_NME


def miss_picture(bgr: np.ndarray, truth: np.ndarray, points: np.ndarray | None, caption: str,
                 max_side: int = 1024) -> bytes:
    """JPEG bytes of the photo with the annotation (green) and the backend's points (red, when
    it found a face), scaled so the longer side is at most ``max_side`` px.

    Args:
        bgr: (H, W, 3) uint8; truth: (68, 2) px; points: (68, 2) px or None.
    """
    import cv2

    s = min(1.0, max_side / max(bgr.shape[:2]))
    img = cv2.resize(bgr, (round(bgr.shape[1] * s), round(bgr.shape[0] * s)), interpolation=cv2.INTER_AREA) if s < 1 else bgr.copy()
    for pts, colour in ((truth, (0, 200, 0)), (points, (0, 0, 255))):
        if pts is None:
            continue
        for x, y in np.asarray(pts, np.float64) * s:
            cv2.circle(img, (int(round(x)), int(round(y))), 3, colour, -1, cv2.LINE_AA)
    cv2.putText(img, caption, (10, 30), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (0, 0, 0), 4, cv2.LINE_AA)
    cv2.putText(img, caption, (10, 30), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (255, 255, 255), 2, cv2.LINE_AA)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])
    if not ok:
        raise RuntimeError("could not encode the miss picture")
    return buf.tobytes()


def write_miss_picture(out_dir: str | os.PathLike, image_path: str | os.PathLike, backend: str, bgr: np.ndarray,
                       truth: np.ndarray, points: np.ndarray | None, nme_value: float | None) -> str:
    """Write ``OUT/<photo stem>-<backend>-miss.jpg``; returns its path."""
    from avatarbooth.recording import write_bytes_atomic

    caption = f"{Path(image_path).name} {backend}: " + ("no face" if nme_value is None else f"NME {nme_value:.3f}")
    path = Path(out_dir) / f"{Path(image_path).stem}-{backend}-miss.jpg"
    path.parent.mkdir(parents=True, exist_ok=True)
    write_bytes_atomic(path, miss_picture(bgr, truth, points, caption))
    return str(path)
