"""Input checks of the texture stage (§5.1): the crop and its landmarks, rejected with a
message naming the problem and what to do."""
from __future__ import annotations

import numpy as np

from .errors import TextureError
from .control_points import augmented_control_points

MIN_CROP_PX = 64


MIN_EYE_DISTANCE_PX = 16.0


def check_control_points(points: np.ndarray, what: str) -> None:
    """Reject degenerate control points: non-finite, collapsed, collinear or with a tiny face.
    points: (178, 2) or (68, 2). Raises TextureError."""
    pts = np.asarray(points, np.float64)
    if not np.all(np.isfinite(pts)):
        raise TextureError(f"{what}: landmarks contain NaN or infinite values — the detection failed; capture again")
    centred = pts - pts.mean(0)
    sv = np.linalg.svd(centred, compute_uv=False)
    if sv[0] < 1e-6 or sv[1] / sv[0] < 0.2:
        raise TextureError(f"{what}: degenerate control points (collapsed or nearly collinear, spread ratio "
                           f"{sv[1] / max(sv[0], 1e-12):.3f}) — the landmark detection is wrong; capture again")
    eyes = np.linalg.norm(pts[36:42].mean(0) - pts[42:48].mean(0))
    if eyes < MIN_EYE_DISTANCE_PX:
        raise TextureError(f"{what}: the eyes are only {eyes:.1f} px apart (need ≥ {MIN_EYE_DISTANCE_PX:.0f}) — "
                           "the face is too small in the image; move the subject closer or zoom in")


def check_texture_inputs(crop: np.ndarray, crop_points: np.ndarray, control_ref: np.ndarray) -> np.ndarray:
    """Validate the crop and its landmarks; return the 178 crop control points.

    crop: (h, w, 3) uint8 BGR; crop_points: (68, 2) crop pixels. Raises TextureError naming the
    problem: not an image, crop too small, landmarks outside the crop, degenerate or mirrored
    landmarks."""
    if not isinstance(crop, np.ndarray) or crop.ndim != 3 or crop.shape[2] != 3 or crop.dtype != np.uint8:
        desc = f"{crop.shape} {crop.dtype}" if isinstance(crop, np.ndarray) else type(crop).__name__
        raise TextureError(f"face crop must be an (h, w, 3) uint8 BGR image, got {desc}")
    h, w = crop.shape[:2]
    if min(h, w) < MIN_CROP_PX:
        raise TextureError(f"face crop is too small ({w}×{h} px, need ≥ {MIN_CROP_PX} px a side) — "
                           "the face is too small or cut off; move the subject closer and capture again")
    pts = np.asarray(crop_points, np.float64)
    if pts.shape != (68, 2):
        raise TextureError(f"crop_points must be (68, 2) crop pixels, got shape {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise TextureError("crop_points contain NaN or infinite values — the detection failed; capture again")
    tol = 1.0
    outside = np.flatnonzero((pts[:, 0] < -tol) | (pts[:, 1] < -tol) | (pts[:, 0] > w - 1 + tol) | (pts[:, 1] > h - 1 + tol))
    if len(outside):
        raise TextureError(f"{len(outside)} landmark(s) lie outside the {w}×{h} face crop (e.g. #{outside[0]} at "
                           f"{pts[outside[0]].round(1).tolist()}) — the face is cut off at the image edge; "
                           "centre the subject and capture again")
    q = augmented_control_points(pts)
    check_control_points(q, "face crop")
    # orientation and anisotropy of the best affine map texture → crop
    P = np.c_[control_ref, np.ones(len(control_ref))]
    L = np.linalg.lstsq(P, q, rcond=None)[0][:2].T
    det = np.linalg.det(L)
    if det <= 0:
        raise TextureError("the landmarks are mirrored relative to the reference layout (left and right swapped) — "
                           "check the image orientation / landmark order")
    sv = np.linalg.svd(L, compute_uv=False)
    if sv[1] / sv[0] < 0.25:
        raise TextureError(f"degenerate control points: the face is squashed {sv[0] / sv[1]:.1f}:1 relative to the "
                           "reference layout (extreme head turn or a wrong detection) — face the cameras and capture again")
    return q
