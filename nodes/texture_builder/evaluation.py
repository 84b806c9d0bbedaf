"""Evaluation helpers of the texture stage: the landmark detector run on a produced texture
(alignment to p_ref) and the grid warp's error against exact per-pixel MLS."""
from __future__ import annotations


import numpy as np

from .errors import TextureError
from .mls import mls_deform_points
from .plan import TexturePlan
from .warp import warp_map
from .stage import build_face_texture

def detect_texture_landmarks(image_bgr: np.ndarray) -> np.ndarray | None:
    """The landmark detector's 68 points on an image (the project's dlib backend; dlib directly
    when that module is unavailable). Returns (68, 2) float or None when no face is found."""
    try:
        from avatarbooth.nodes.landmark_detector.backends import get_backend

        faces = get_backend("dlib").detect(image_bgr, {})
        return np.asarray(faces[0].points, np.float64)[:, :2] if faces else None
    except ImportError:
        return _dlib_landmarks(image_bgr)


def _dlib_model_path() -> str:
    from avatarbooth.models import ModelMissing, dlib_shape_predictor

    try:
        return str(dlib_shape_predictor(68))
    except ModelMissing as exc:
        raise TextureError(str(exc)) from None


_DLIB: dict = {}


def _dlib_landmarks(image_bgr: np.ndarray) -> np.ndarray | None:
    import cv2
    import dlib

    if not _DLIB:
        _DLIB["det"] = dlib.get_frontal_face_detector()
        _DLIB["sp"] = dlib.shape_predictor(_dlib_model_path())
    g = cv2.cvtColor(image_bgr, cv2.COLOR_BGR2GRAY)
    s = min(1.0, 700.0 / max(g.shape))
    small = cv2.resize(g, None, fx=s, fy=s, interpolation=cv2.INTER_AREA) if s < 1 else g
    rects = _DLIB["det"](small, 1)
    if not rects:
        return None
    r = max(rects, key=lambda r: r.area())
    R = dlib.rectangle(int(r.left() / s), int(r.top() / s), int(r.right() / s), int(r.bottom() / s))
    shape = _DLIB["sp"](g, R)
    return np.array([[p.x, p.y] for p in shape.parts()], np.float64)


def map_error_px(plan: TexturePlan, q: np.ndarray) -> dict:
    """Grid warp vs exact per-pixel MLS: |map_grid − map_exact| in crop pixels at every texture
    pixel of the warped box, both for the float map and the 16SC2 fixed-point map cv2.remap
    uses. Returns mean/p99/max px over the box and the mean inside the mask (I_mask > 0.5).
    Takes seconds (exact MLS on every pixel)."""
    import cv2

    _, fmap = warp_map(plan, q)
    m1, m2 = cv2.convertMaps(fmap, None, cv2.CV_16SC2)
    fx, fy = cv2.convertMaps(m1, m2, cv2.CV_32FC1)
    fixed = np.stack([fx, fy], -1)
    x0, y0, x1, y1 = plan.box
    gy, gx = np.mgrid[y0:y1, x0:x1]
    v = np.stack([gx.ravel(), gy.ravel()], 1).astype(np.float64)
    exact = mls_deform_points(v, plan.control_ref, q, plan.kind, plan.alpha).reshape(y1 - y0, x1 - x0, 2)
    inside = plan.mask_box > 0.5
    out = {}
    for name, m in (("float", fmap), ("fixed", fixed)):
        e = np.linalg.norm(m - exact, axis=-1)
        out[name] = {"mean_px": float(e.mean()), "mean_px_mask": float(e[inside].mean()),
                     "p99_px": float(np.percentile(e, 99)), "max_px": float(e.max())}
    return out


def evaluate_texture_alignment(crop: np.ndarray, pts: np.ndarray, rig, plan: TexturePlan | None = None,
                               **opts) -> dict:
    """Build the texture and run the landmark detector on it: distance of its 68 points to
    p_ref (px and % of the texture width). Returns a dict (``found`` False when no face)."""
    res = build_face_texture(crop, pts, rig, plan=plan, **opts)
    S = res.image.shape[1]
    p_ref = np.asarray(rig.p_ref, np.float64)
    found = detect_texture_landmarks(res.image)
    out = {"found": found is not None, "result": res}
    if found is not None:
        d = np.linalg.norm(found - p_ref, axis=1)
        out.update(mean_px=float(d.mean()), max_px=float(d.max()), mean_pct_width=float(100 * d.mean() / S),
                   inner_pct_width=float(100 * d[17:].mean() / S), jaw_pct_width=float(100 * d[:17].mean() / S),
                   points=found)
    return out
