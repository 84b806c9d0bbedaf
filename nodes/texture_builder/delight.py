"""Taking the photo's shading out of the face texture (paper §5.1 bakes the photo's light into
the texture; a consumer then lights it again, so the face looks darker and contrastier than the
person). A first-order spherical-harmonics light, L(n) = a₀ + a·n, is fitted to the face's low
frequencies over its skin with the layout's surface normals (the mid identity's, §4.1), and the
face is divided by L relative to its mean — the albedo's own variation, and the detail finer
than the low frequencies, stay.

Robust by construction: the fit is on low frequencies of skin only (eyes, brows, lips, nostrils
and the mask's feather left out) with Cauchy-reweighted least squares, the correction is a smooth
low-resolution map, its gain is clipped to [``GAIN_MIN``, ``GAIN_MAX``], and a fit that explains
little of the skin's variation (R² below ``MIN_R2``) changes nothing.
"""
from __future__ import annotations

import numpy as np

#: the correction's gain bounds (a sideways normal must not blow the jaw up)
GAIN_MIN, GAIN_MAX = 0.8, 1.25
#: σ (low-resolution px, × SCALE texture px) of the normals' smoothing: the light is taken out of
#: the face's large curvature (cheeks, jaw, temples), not of the nose's or the lips' own relief
NORMAL_BLUR = 2.0
#: below this fraction of the skin's low-frequency luminance variance explained, no correction
MIN_R2 = 0.15
#: the low-resolution factor of the fit and the correction (as tone.low_frequencies)
SCALE = 8


def layout_head(rig):
    """(the rig's layout camera, the mid identity's vertices (V, 3) rig frame, the head's triangles
    (T, 3), their vertex normals (V, 3)): the head as the face layout shows it; None for a rig
    without a layout camera or head."""
    from avatarbooth.render import vertex_normals
    from avatarbooth.rig.face_holes import layout_camera

    cam = layout_camera(rig)
    if cam is None or "head" not in getattr(rig, "parts", {}):
        return None
    verts = np.asarray(rig.face_mesh(np.full(len(rig.face_names), 0.5)), np.float64)
    tris = np.asarray(rig.parts["head"].triangles)
    return cam, verts, tris, vertex_normals(verts, tris)


def layout_normals(rig, box) -> np.ndarray | None:
    """(h/8, w/8, 3) float32 unit surface normals of the head skin seen in the face layout inside
    ``box`` (x0, y0, x1, y1) (the mid identity, the rig's frame: +z toward the layout camera), NaN
    where no head skin is; None for a rig without a layout camera."""
    import cv2

    from avatarbooth.render import rasterize_attributes

    head = layout_head(rig)
    if head is None:
        return None
    cam, verts, tris, n = head
    attr, depth = rasterize_attributes(cam, verts, tris, (n + 1.0) / 2.0)
    x0, y0, x1, y1 = box
    nrm = attr[y0:y1, x0:x1] * 2.0 - 1.0
    seen = (depth[y0:y1, x0:x1] < 0.999 * 100.0).astype(np.float32)
    h, w = nrm.shape[:2]
    size = (max(1, w // SCALE), max(1, h // SCALE))
    small = cv2.GaussianBlur(cv2.resize(nrm * seen[..., None], size, interpolation=cv2.INTER_AREA), (0, 0), NORMAL_BLUR)
    cover = cv2.resize(seen, size, interpolation=cv2.INTER_AREA)
    cover = np.minimum(cover, cv2.erode(cover, np.ones((3, 3), np.uint8)))
    small = small / np.maximum(np.linalg.norm(small, axis=-1, keepdims=True), 1e-6)
    small[cover < 0.99] = np.nan
    return small.astype(np.float32)


def skin_fit_mask(p_ref: np.ndarray, mask_box_small: np.ndarray, box) -> np.ndarray:
    """(h/8, w/8) bool: where the light is fitted — the mask's core (> 0.95) less the eyes and
    brows, the nose's underside and the lips (their colour is not skin's) and the upper forehead
    (where the photo's hairline may lie), in the box's low resolution."""
    import cv2

    x0, y0, _, _ = box
    h, w = mask_box_small.shape
    out = (mask_box_small > 0.95).astype(np.uint8)
    p = (np.asarray(p_ref, np.float64) - [x0, y0]) / SCALE
    for idx, grow in ((list(range(17, 22)) + list(range(36, 42)), 1.6), (list(range(22, 27)) + list(range(42, 48)), 1.6),
                      (list(range(31, 36)) + [33], 1.5), (list(range(48, 60)), 1.35)):
        q = p[idx]
        c = q.mean(0)
        hull = cv2.convexHull(np.round((c + grow * (q - c)) * 16).astype(np.int32))
        cv2.fillConvexPoly(out, hull, 0, cv2.LINE_8, shift=4)
    top = float(p[17:27, 1].min() - 0.35 * np.linalg.norm(p[27] - p[33]))
    out[: max(0, int(np.floor(top)))] = 0
    return out.astype(bool)


def fit_first_order_light(lum: np.ndarray, normals: np.ndarray, rounds: int = 3) -> tuple[np.ndarray, float]:
    """L(n) = a₀ + a·n fitted to luminances ``lum`` (N,) at unit normals (N, 3) by Cauchy-
    reweighted least squares. Returns (coefficients (4,), R² of the fit)."""
    A = np.c_[np.ones(len(lum)), normals]
    wts = np.ones(len(lum))
    coef = np.zeros(4)
    for _ in range(rounds + 1):
        sw = np.sqrt(wts)
        coef = np.linalg.lstsq(A * sw[:, None], lum * sw, rcond=None)[0]
        res = lum - A @ coef
        c = 2.385 * max(1.4826 * float(np.median(np.abs(res))), 1e-6)
        wts = 1.0 / (1.0 + (res / c) ** 2)
    var = float(np.var(lum))
    r2 = 1.0 - float(np.var(lum - A @ coef)) / var if var > 0 else 0.0
    return coef, r2


def delight_gain(low_box: np.ndarray, normals: np.ndarray, fit_mask: np.ndarray) -> tuple[np.ndarray | None, dict]:
    """The de-lighting gain (h/8, w/8) float32 of a face whose low frequencies are ``low_box``
    (h/8, w/8, 3) BGR: mean(L) / L(n) over the skin, clipped; 1 where no normal is. None (and
    why, in the info) when the fit explains too little. Returns (gain or None, info)."""
    lum = low_box @ np.array([0.114, 0.587, 0.299], np.float32)
    ok = fit_mask & np.all(np.isfinite(normals), axis=-1) & (lum > 5.0)
    if ok.sum() < 30:
        return None, {"applied": False, "reason": "too little skin"}
    coef, r2 = fit_first_order_light(lum[ok].astype(np.float64), normals[ok].astype(np.float64))
    info = {"r2": round(r2, 3), "light": [round(float(c), 2) for c in coef]}
    if r2 < MIN_R2 or coef[0] <= 0:
        return None, {**info, "applied": False, "reason": "the shading explains little of the skin"}
    n = np.where(np.isfinite(normals), normals, 0.0)
    shade = coef[0] + n @ coef[1:]
    level = float(np.mean(shade[ok]))
    gain = np.clip(level / np.maximum(shade, 1e-3), GAIN_MIN, GAIN_MAX)
    gain[~np.all(np.isfinite(normals), axis=-1)] = 1.0
    return gain.astype(np.float32), {**info, "applied": True}


def shading_r2(low_box: np.ndarray, normals: np.ndarray, fit_mask: np.ndarray) -> float:
    """How much of the skin's low-frequency luminance the normals explain (R² of
    :func:`fit_first_order_light`): the photo's baked-in shading; ≈ 0 once it is taken out."""
    lum = low_box @ np.array([0.114, 0.587, 0.299], np.float32)
    ok = fit_mask & np.all(np.isfinite(normals), axis=-1) & (lum > 5.0)
    if ok.sum() < 30:
        return float("nan")
    return fit_first_order_light(lum[ok].astype(np.float64), normals[ok].astype(np.float64))[1]


def apply_gain(warped_box: np.ndarray, gain_small: np.ndarray) -> np.ndarray:
    """``warped_box`` (h, w, 3) uint8 times the gain map upsampled smoothly. Returns uint8."""
    import cv2

    h, w = warped_box.shape[:2]
    g = cv2.resize(cv2.GaussianBlur(gain_small, (0, 0), 1.0), (w, h), interpolation=cv2.INTER_LINEAR)
    return cv2.multiply(np.ascontiguousarray(warped_box), cv2.merge([g, g, g]), dtype=cv2.CV_8U)  # rounds, saturates
