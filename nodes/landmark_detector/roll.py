"""Faces with the head rolled: detect on the photo turned upright, map the points back.

dlib's HOG detector was trained on upright faces and loses a head rolled by more than ≈ 15–20°
(measured with ``eval landmarks --roll``: on a small face in a large photo it found nothing at
+15° and +30° and put the points elsewhere at −30°). When the detector finds no upright HOG face
(nothing, or only boxes from MediaPipe's detector), :func:`detect_rolled` runs it again on
the photo turned by each of :data:`ROLL_ANGLES_DEG`; a face found there (box and points turned
back into the photo) replaces the upright detection of the same face when its HOG margin is
higher, and is added when it is a face the upright pass missed.
"""
from __future__ import annotations

import numpy as np

from .backends import Face

#: the turns tried, degrees (counter-clockwise as seen): with the detector's own ≈ ±20° of
#: tolerance they cover heads rolled up to ≈ 45°
ROLL_ANGLES_DEG = (-25.0, 25.0)


def turned(bgr: np.ndarray, degrees: float) -> tuple[np.ndarray, np.ndarray]:
    """(the photo turned by ``degrees`` about its centre on a canvas holding all of it, the (2, 3)
    affine map from photo pixels to the turned photo's)."""
    import cv2

    h, w = bgr.shape[:2]
    A = cv2.getRotationMatrix2D((w / 2.0, h / 2.0), float(degrees), 1.0)
    c, s = abs(A[0, 0]), abs(A[0, 1])
    W, H = int(np.ceil(h * s + w * c)), int(np.ceil(h * c + w * s))
    A[0, 2] += W / 2.0 - w / 2.0
    A[1, 2] += H / 2.0 - h / 2.0
    return cv2.warpAffine(bgr, A, (W, H), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE), A


def face_turned_back(face: Face, A: np.ndarray) -> Face:
    """``face`` found in the turned photo, in the photo's pixels (A: photo -> turned photo): its
    points mapped back, its box the points' bounding box grown as the detector's was."""
    import cv2

    Ainv = cv2.invertAffineTransform(A)
    pts = np.asarray(face.points, np.float64) @ Ainv[:, :2].T + Ainv[:, 2]
    x0, y0, x1, y1 = face.box
    grow = 0.5 * max(0.0, (x1 - x0) - float(np.ptp(face.points[:, 0])))
    lo, hi = pts.min(0) - grow, pts.max(0) + grow
    extra = dict(face.extra)
    extra["roll_turn_deg"] = round(float(np.degrees(np.arctan2(A[1, 0], A[0, 0]))), 2)
    return Face((float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])), float(face.score), pts, extra)


def _hog_score(faces: list[Face]) -> float:
    """The strongest HOG margin among the faces whose box came from HOG (−inf without any)."""
    s = [f.score for f in faces if "box_from" not in f.extra]
    return max(s) if s else -np.inf


def _iou(a, b) -> float:
    ax0, ay0, ax1, ay1 = a
    bx0, by0, bx1, by1 = b
    iw, ih = max(0.0, min(ax1, bx1) - max(ax0, bx0)), max(0.0, min(ay1, by1) - max(ay0, by0))
    inter = iw * ih
    union = (ax1 - ax0) * (ay1 - ay0) + (bx1 - bx0) * (by1 - by0) - inter
    return inter / union if union > 0 else 0.0


def detect_rolled(detect, bgr, faces: list[Face], confident_score: float,
                  angles=ROLL_ANGLES_DEG, overlap: float = 0.3) -> list[Face]:
    """``faces`` (what ``detect(bgr)`` found upright), completed from the photo turned by each of
    ``angles`` when they hold no confident HOG face: a face found turned (and turned back) takes
    the place of the upright HOG face it overlaps (IoU > ``overlap``) when its HOG margin is
    higher, and is added when it overlaps none and clears the SVM's threshold.

    Args:
        detect: (H, W, 3) BGR -> list[Face] (the backend's detection without this sweep).
        bgr: the photo, or a function giving it (called only when the turns are tried: the
            whole photo need not be decoded otherwise); faces: its upright detections; confident_score: the HOG margin at
            which the upright detections are kept without trying turns.
    """
    if _hog_score(faces) >= confident_score:
        return faces
    bgr = bgr() if callable(bgr) else bgr
    out = list(faces)
    for a in angles:
        img, A = turned(bgr, a)
        for f in (face_turned_back(g, A) for g in detect(img) if "box_from" not in g.extra):
            hits = [i for i, g in enumerate(out) if _iou(f.box, g.box) > overlap]
            if not hits:
                if f.score > 0.0:  # a face of its own: only above the SVM's threshold
                    out.append(f)
                continue
            i = max(hits, key=lambda i: _iou(f.box, out[i].box))
            # a HOG face beats a weaker HOG face; a face MediaPipe boxed (whose probability is no
            # HOG margin) gives way to a turned face only above the SVM's own threshold
            mediapipe = "box_from" in out[i].extra
            if (f.score > 0.0) if mediapipe else (f.score > out[i].score):
                out[i] = f
    out.sort(key=lambda f: -f.area)
    return out
