"""Face texture generation: the subject's face warped into the rig's texture layout (paper §5.1).

The best camera's face crop is warped onto the rig's 1024² reference face texture ``I_ref``
(§4.1, Fig. 4) by moving-least-squares image deformation (Schaefer et al. 2006, the paper's
[44]) driven by 178 control points: the 68 landmarks plus two points inserted between
consecutive landmarks along each facial contour (§5.1, Fig. 9). The warped face is composited
into ``I_ref`` through the artist mask ``I_mask`` (Eq. 1), and the specular highlights of the
lighting rig are inpainted out of the eyes (Fig. 10). Beyond the paper (its Fig. 16): outside
the mask, ``I_ref``'s skin is recoloured toward the subject's own skin tone sampled from the
cheeks and forehead, so a head without a helmet shows no seam of a foreign skin. Two more
deviations, both in :func:`build_texture_plan`: the eye openings of p_ref are added to I_mask
(the eyes must come from the photo even where the head mesh has holes for them), and I_mask is
limited to the face region bounded by the jaw contour (:func:`face_region_mask`), because beyond
it the photo shows hair, ears or background.

Direction of the warp: for every texture pixel we need the position in the crop it samples, so
MLS is solved with control points ``p = p_ref`` (texture pixels) and ``q`` = the crop's
points, evaluated at texture positions ``v``; the result is a backward map for ``cv2.remap``.
With ``p`` fixed by the rig, every MLS variant used here is linear in ``q`` (affine,
similarity) or a normalisation of a linear function of ``q`` (rigid), so the weights, moment
matrices and their inverses at the grid points are folded once per rig into one matrix
(:class:`MLSOperator`); per capture the warp is a matrix product with ``q``.

Stage function (docs/CONTRACTS.md): ``build_face_texture(crop, crop_points, rig, **opts)``.
Commands: ``avatarbooth texture``, ``avatarbooth bench-texture``, ``avatarbooth eval-texture``.
"""
from __future__ import annotations

import json
import sys
import time
import weakref
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

try:  # the runtime is built by another part; keep this module importable without it
    from avatarbooth.runtime import Node, StageFailure
except ImportError:  # pragma: no cover - only while the runtime is missing
    class Node:  # type: ignore[no-redef]
        """Stand-in until avatarbooth.runtime exists."""

    class StageFailure(RuntimeError):  # type: ignore[no-redef]
        pass


# --------------------------------------------------------------------------------------------
# Control points (§5.1, Fig. 9)

#: iBUG contours that get auxiliary points: (first, last, closed). The inner lip (60–67) gets none.
CONTOURS: tuple[tuple[int, int, bool], ...] = (
    (0, 16, False),    # jaw
    (17, 21, False),   # subject's right brow
    (22, 26, False),   # subject's left brow
    (27, 30, False),   # nose bridge
    (31, 35, False),   # lower nose
    (36, 41, True),    # subject's right eye
    (42, 47, True),    # subject's left eye
    (48, 59, True),    # outer lip
)
#: points inserted between two consecutive landmarks
INSERTED_PER_SEGMENT = 2


def _contour_segments() -> np.ndarray:
    """(S, 2) int: the landmark index pairs (a, b) of every contour segment, in contour order."""
    segments = []
    for first, last, closed in CONTOURS:
        idx = list(range(first, last + 1))
        if closed:
            idx.append(first)
        segments.extend(zip(idx[:-1], idx[1:]))
    return np.asarray(segments, dtype=int)


SEGMENTS = _contour_segments()
#: 68 + 2 · 55 = 178 control points
N_CONTROL_POINTS = 68 + INSERTED_PER_SEGMENT * len(SEGMENTS)


def augmented_control_points(landmarks: np.ndarray) -> np.ndarray:
    """The paper's 178 control points (§5.1, Fig. 9): the 68 landmarks, then two points on the
    line between every pair of consecutive landmarks of the jaw, brows, nose bridge, lower nose,
    eyes (closed) and outer lip (closed), at 1/3 and 2/3.

    landmarks: (68, 2) pixels, iBUG order. Returns (178, 2) float64 in the same pixels; rows
    0–67 are the landmarks, then segment by segment in :data:`SEGMENTS` order.
    """
    lm = np.asarray(landmarks, dtype=np.float64)
    if lm.shape[-2:] != (68, 2) and lm.shape[-2:] != (68, 3):
        raise TextureError(f"landmarks must be (68, 2), got shape {lm.shape}")
    lm = lm[..., :2]
    a, b = lm[SEGMENTS[:, 0]], lm[SEGMENTS[:, 1]]
    t = np.arange(1, INSERTED_PER_SEGMENT + 1) / (INSERTED_PER_SEGMENT + 1)  # 1/3, 2/3
    inserted = a[:, None, :] + t[None, :, None] * (b - a)[:, None, :]        # (S, 2, 2)
    return np.concatenate([lm, inserted.reshape(-1, 2)], axis=0)


# --------------------------------------------------------------------------------------------
# Moving least squares (Schaefer, McPhail & Warren 2006)

MLS_KINDS = ("affine", "similarity", "rigid")
_EPS_D2 = 1e-8  # px²: floor of the squared distance in the weights (v on a control point)


def _perp(x: np.ndarray) -> np.ndarray:
    """(x, y)⊥ = (−y, x), Schaefer et al.'s perpendicular operator, on the last axis."""
    return np.stack([-x[..., 1], x[..., 0]], axis=-1)


def _mls_frame(v: np.ndarray, p: np.ndarray, alpha: float):
    """Weights w_i = |p_i − v|^(−2α), their sum, the weighted centroid p* and p̂_i = p_i − p*.

    v: (G, 2), p: (N, 2). Returns w (G, N), W (G,), p_star (G, 2), p_hat (G, N, 2).
    """
    d2 = np.square(v[:, None, :] - p[None, :, :]).sum(-1)
    w = 1.0 / np.maximum(d2, _EPS_D2) ** alpha
    W = w.sum(1)
    p_star = (w @ p) / W[:, None]
    p_hat = p[None, :, :] - p_star[:, None, :]
    return w, W, p_star, p_hat


def mls_deform_points(v: np.ndarray, p: np.ndarray, q: np.ndarray, kind: str = "affine",
                      alpha: float = 1.0, chunk: int = 8192) -> np.ndarray:
    """Moving-least-squares deformation f(v) evaluated point by point, directly from the closed
    forms of Schaefer et al. 2006 (affine Eq. 5, similarity Eq. 6–7, rigid Eq. 8). This is the
    exact reference the fast grid warp is tested against.

    v: (G, 2) positions to deform; p: (N, 2) control points at rest; q: (N, 2) their deformed
    positions; alpha: weight falloff. Returns (G, 2) float64: f(v), in q's units.
    """
    if kind not in MLS_KINDS:
        raise ValueError(f"MLS kind must be one of {MLS_KINDS}, got {kind!r}")
    v = np.asarray(v, np.float64).reshape(-1, 2)
    p = np.asarray(p, np.float64)
    q = np.asarray(q, np.float64)
    out = np.empty_like(v)
    for s in range(0, len(v), chunk):
        vc = v[s:s + chunk]
        w, W, p_star, p_hat = _mls_frame(vc, p, alpha)
        q_star = (w @ q) / W[:, None]
        q_hat = q[None, :, :] - q_star[:, None, :]
        v_hat = vc - p_star
        if kind == "affine":
            M = np.einsum("gn,gni,gnj->gij", w, p_hat, p_hat)
            R = np.einsum("gn,gni,gnj->gij", w, p_hat, q_hat)
            f = np.einsum("gi,gij,gjk->gk", v_hat, np.linalg.inv(M), R) + q_star
        else:
            # A_i = w_i [p̂_i; −p̂_i⊥] [v̂; −v̂⊥]ᵀ; f⃗ = Σ q̂_i A_i
            left = np.stack([p_hat, -_perp(p_hat)], axis=-2)            # (g, N, 2, 2) rows
            right = np.stack([v_hat, -_perp(v_hat)], axis=-2)           # (g, 2, 2) rows
            A = w[..., None, None] * np.einsum("gnij,gkj->gnik", left, right)
            f_vec = np.einsum("gni,gnij->gj", q_hat, A)
            if kind == "similarity":
                mu = np.einsum("gn,gni,gni->g", w, p_hat, p_hat)
                f = f_vec / mu[:, None] + q_star
            else:
                norm = np.linalg.norm(f_vec, axis=1, keepdims=True)
                f = np.linalg.norm(v_hat, axis=1, keepdims=True) * f_vec / np.maximum(norm, 1e-300) + q_star
        out[s:s + chunk] = f
    return out


@dataclass
class MLSOperator:
    """MLS with fixed rest points p, as a linear operator on the deformed points q.

    For affine MLS f(v) = Σ_j A_j(v) q_j with scalar A_j(v) = (v − p*) M⁻¹ w_j p̂_jᵀ + w_j/W
    (M = Σ w p̂ᵀp̂; the q* term drops because Σ w_j p̂_j = 0). For similarity f(v) =
    Σ_j q_j (A_j/μ_s) + Σ_j (w_j/W) q_j with Schaefer's 2×2 A_j (Σ_j A_j = 0 for the same
    reason); rigid normalises the first sum to length |v − p*|. Everything that depends on p and
    v only is precomputed here, once per rig.

    Attributes: kind; centroid (G, N) w/W; affine (G, N) A (affine only); rot (G, 2N, 2) the
    A_j/μ_s stacked (similarity/rigid); v_hat_norm (G,) |v − p*| (rigid).
    """

    kind: str
    centroid: np.ndarray
    affine: np.ndarray | None = None
    rot: np.ndarray | None = None
    v_hat_norm: np.ndarray | None = None

    @classmethod
    def build(cls, v: np.ndarray, p: np.ndarray, kind: str = "affine", alpha: float = 1.0,
              chunk: int = 2048) -> "MLSOperator":
        """Precompute the operator for positions v (G, 2) and rest control points p (N, 2)."""
        if kind not in MLS_KINDS:
            raise ValueError(f"MLS kind must be one of {MLS_KINDS}, got {kind!r}")
        v = np.asarray(v, np.float64).reshape(-1, 2)
        p = np.asarray(p, np.float64)
        G, N = len(v), len(p)
        centroid = np.empty((G, N))
        affine = np.empty((G, N)) if kind == "affine" else None
        rot = np.empty((G, 2 * N, 2), np.float32) if kind != "affine" else None
        v_hat_norm = np.empty(G) if kind == "rigid" else None
        for s in range(0, G, chunk):
            sl = slice(s, s + chunk)
            w, W, p_star, p_hat = _mls_frame(v[sl], p, alpha)
            v_hat = v[sl] - p_star
            centroid[sl] = w / W[:, None]
            if kind == "affine":
                M = np.einsum("gn,gni,gnj->gij", w, p_hat, p_hat)
                a = np.einsum("gi,gij->gj", v_hat, np.linalg.inv(M))
                affine[sl] = w * np.einsum("gj,gnj->gn", a, p_hat) + centroid[sl]
            else:
                left = np.stack([p_hat, -_perp(p_hat)], axis=-2)
                right = np.stack([v_hat, -_perp(v_hat)], axis=-2)
                A = w[..., None, None] * np.einsum("gnij,gkj->gnik", left, right)
                if kind == "similarity":
                    A /= np.einsum("gn,gni,gni->g", w, p_hat, p_hat)[:, None, None, None]
                else:  # rigid: only the direction matters; scale for float32 range
                    A /= np.abs(A).reshape(len(A), -1).max(1)[:, None, None, None] + 1e-300
                    v_hat_norm[sl] = np.linalg.norm(v_hat, axis=1)
                rot[sl] = A.reshape(len(A), 2 * N, 2)
        return cls(kind, centroid, affine, rot, v_hat_norm)

    def apply(self, q: np.ndarray) -> np.ndarray:
        """f(v) at all precomputed positions for deformed points q (N, 2). Returns (G, 2) float64."""
        q = np.asarray(q, np.float64)
        if self.kind == "affine":
            import cv2

            return cv2.gemm(self.affine, np.ascontiguousarray(q), 1.0, None, 0.0)  # faster than numpy for (G, N)·(N, 2)
        f_vec = np.einsum("m,gmj->gj", q.reshape(-1).astype(np.float32), self.rot).astype(np.float64)
        if self.kind == "rigid":
            norm = np.linalg.norm(f_vec, axis=1, keepdims=True)
            f_vec = self.v_hat_norm[:, None] * f_vec / np.maximum(norm, 1e-300)
        return f_vec + self.centroid @ q


def coarse_grid_positions(size: int, step: int) -> np.ndarray:
    """Positions of the coarse MLS grid, laid out so that ``cv2.resize`` by ``step`` followed by
    a crop of ``step`` pixels on each side interpolates it bilinearly to every texture pixel
    without clamping: grid index k sits at ``step·k − step/2 − 0.5`` for k = 0 … size/step + 1.

    Returns (n, n, 2) float64 texture pixels (x, y), n = size/step + 2.
    """
    if size % step:
        raise ValueError(f"grid step {step} must divide the texture size {size}")
    n = size // step + 2
    x = step * np.arange(n) - step / 2.0 - 0.5
    gx, gy = np.meshgrid(x, x)
    return np.stack([gx, gy], axis=-1)


def upsample_grid_map(grid_map: np.ndarray, size: int, step: int) -> np.ndarray:
    """Bilinear upsampling of a coarse map laid out by :func:`coarse_grid_positions`.

    grid_map: (n, n, C) float32. Returns (size, size, C) float32 (C = 1 is squeezed).
    """
    import cv2

    n = grid_map.shape[0]
    big = cv2.resize(grid_map, (n * step, n * step), interpolation=cv2.INTER_LINEAR)
    return big[step:step + size, step:step + size]


def grid_range_for_box(box: tuple[int, int, int, int], size: int, step: int) -> tuple[int, int, int, int]:
    """Index range (kx0, ky0, kx1, ky1), end exclusive, of the :func:`coarse_grid_positions`
    points needed to interpolate every texture pixel of ``box`` = (x0, y0, x1, y1) bilinearly."""
    n = size // step + 2
    x0, y0, x1, y1 = box
    return (max(0, x0 // step), max(0, y0 // step),
            min(n, (x1 - 1) // step + 3), min(n, (y1 - 1) // step + 3))


def upsample_grid_box(sub_map: np.ndarray, krange: tuple[int, int, int, int],
                      box: tuple[int, int, int, int], step: int) -> np.ndarray:
    """Bilinear upsampling of the grid points ``krange`` (a sub-grid of
    :func:`coarse_grid_positions`) to the texture pixels of ``box``; equal to
    ``upsample_grid_map(full)[y0:y1, x0:x1]``. sub_map: (ky1 − ky0, kx1 − kx0, C) float32."""
    import cv2

    kx0, ky0 = krange[0], krange[1]
    x0, y0, x1, y1 = box
    h, w = sub_map.shape[:2]
    big = cv2.resize(sub_map, (w * step, h * step), interpolation=cv2.INTER_LINEAR)
    ox, oy = x0 - step * (kx0 - 1), y0 - step * (ky0 - 1)   # texture x = index + step·(k0 − 1)
    return np.ascontiguousarray(big[oy:oy + (y1 - y0), ox:ox + (x1 - x0)])


def texture_pixel_positions(size: int) -> np.ndarray:
    """(size·size, 2) float64 (x, y) of every texture pixel, row-major."""
    x = np.arange(size, dtype=np.float64)
    gx, gy = np.meshgrid(x, x)
    return np.stack([gx.ravel(), gy.ravel()], axis=1)


# --------------------------------------------------------------------------------------------
# Errors, result, per-rig plan

class TextureError(ValueError):
    """The texture cannot be built from this input; the message says why and what to do."""


@dataclass
class FaceTextureResult:
    """What :func:`build_face_texture` returns.

    image: (S, S, 3) uint8 BGR, the face texture I_tex (Eq. 1, highlights removed).
    skin_tone: (3,) float BGR, the subject's skin tone sampled from cheeks and forehead.
    timings_ms: warp, composite, inpaint (and their total, ``texture``).
    coverage: fraction of the mask's weight that the crop covered (1.0 = all of the face).
    highlight_pixels: number of texture pixels inpainted in the eyes.
    debug: intermediate images when ``debug=True`` (warped, mask, highlight_mask, ...).
    """

    image: np.ndarray
    skin_tone: np.ndarray
    timings_ms: dict
    coverage: float = 1.0
    highlight_pixels: int = 0
    control_points: np.ndarray | None = None       # (178, 2) in crop pixels
    control_points_ref: np.ndarray | None = None   # (178, 2) in texture pixels
    pyramid_levels: int = 0                        # times the crop was halved before the warp
    debug: dict = field(default_factory=dict)


def _polygon_mask(size: int, polygon: np.ndarray, shrink: float = 1.0) -> np.ndarray:
    """(size, size) bool: the filled polygon (K, 2), optionally scaled about its centroid."""
    import cv2

    poly = np.asarray(polygon, np.float64)
    c = poly.mean(0)
    poly = c + shrink * (poly - c)
    m = np.zeros((size, size), np.uint8)
    cv2.fillPoly(m, [np.round(poly * 16).astype(np.int32)], 1, lineType=cv2.LINE_8, shift=4)
    return m.astype(bool)


def skin_sample_mask(p_ref: np.ndarray, size: int) -> np.ndarray:
    """Where the skin tone is sampled (Fig. 16 extension): both cheeks (between the lower eyelid,
    the nose, the mouth corner and the jaw, shrunk to 60 % about their centres) and a forehead
    band above the brows. p_ref: (68, 2) texture pixels. Returns (size, size) bool."""
    p = np.asarray(p_ref, np.float64)
    right = p[[41, 40, 31, 48, 4, 3, 2, 1]]
    left = p[[46, 47, 35, 54, 12, 13, 14, 15]]
    brow_to_nose = np.linalg.norm(p[27] - p[33])
    up = np.array([0.0, -1.0])
    fh_low = p[[19, 20, 21, 22, 23, 24]] + up * 0.12 * brow_to_nose
    fh_high = fh_low[::-1] + up * 0.30 * brow_to_nose
    forehead = np.concatenate([fh_low, fh_high])
    return (_polygon_mask(size, right, 0.6) | _polygon_mask(size, left, 0.6)
            | _polygon_mask(size, forehead, 0.9))


def robust_skin_tone(pixels: np.ndarray) -> np.ndarray:
    """Skin tone of a set of BGR pixels (K, 3): the per-channel median of the pixels whose
    brightness lies between its 20th and 90th percentile (drops shadows, hair, specularities).
    Returns (3,) float64 BGR."""
    px = np.asarray(pixels, np.float64).reshape(-1, 3)
    if len(px) == 0:
        return np.full(3, np.nan)
    lum = px @ np.array([0.114, 0.587, 0.299])
    lo, hi = np.percentile(lum, [20, 90])
    keep = (lum >= lo) & (lum <= hi)
    return np.median(px[keep] if keep.sum() >= 8 else px, axis=0)


def skin_likeness(image_bgr: np.ndarray, tone_bgr: np.ndarray, sigma: float = 12.0) -> np.ndarray:
    """How skin-like each pixel of I_ref is: exp(−ΔE²/2σ²) with ΔE the CIELAB distance to the
    reference skin tone, lightness counted half (so shading stays skin; teeth, lips, the mouth
    interior and eye whites score low and are not recoloured). Returns (H, W) float32 in [0, 1]."""
    import cv2

    lab = cv2.cvtColor(image_bgr, cv2.COLOR_BGR2LAB).astype(np.float32)
    tone = cv2.cvtColor(np.clip(tone_bgr, 0, 255).astype(np.uint8).reshape(1, 1, 3), cv2.COLOR_BGR2LAB)
    d = lab - tone.reshape(3).astype(np.float32)
    d[..., 0] *= 0.5 * 100.0 / 255.0
    d2 = np.square(d).sum(-1)
    return np.exp(-d2 / (2 * sigma * sigma)).astype(np.float32)


@dataclass
class EyeROI:
    """One eye in the texture: ROI (x0, y0, x1, y1) and the eye-opening mask inside it."""

    box: tuple[int, int, int, int]
    opening: np.ndarray        # (h, w) uint8 {0, 1}
    kernel: int                # top-hat structuring element size (px)
    dilate: int                # dilation radius of the highlight mask (px)


def eye_rois(p_ref: np.ndarray, size: int) -> list[EyeROI]:
    """The two eye ROIs of the texture from the eye landmarks of p_ref (§5.1, Fig. 10): the eye
    contour's bounding box grown by half the eye width (context for the inpainting), and the
    eye opening (the contour polygon grown by 2 px) where highlights are searched."""
    import cv2

    rois = []
    for first in (36, 42):
        eye = np.asarray(p_ref, np.float64)[first:first + 6]
        width = float(np.linalg.norm(eye[3] - eye[0]))
        lo = np.floor(eye.min(0) - 0.5 * width).astype(int)
        hi = np.ceil(eye.max(0) + 0.5 * width).astype(int)
        x0, y0 = np.maximum(lo, 0)
        x1, y1 = np.minimum(hi, size)
        opening = np.zeros((y1 - y0, x1 - x0), np.uint8)
        cv2.fillPoly(opening, [np.round((eye - [x0, y0]) * 16).astype(np.int32)], 1, shift=4)
        opening = cv2.dilate(opening, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5)))
        kernel = int(max(5, round(0.2 * width)) | 1)
        dilate = int(max(2, round(0.03 * width)))
        rois.append(EyeROI((int(x0), int(y0), int(x1), int(y1)), opening, kernel, dilate))
    return rois


def specular_highlight_mask(roi_bgr: np.ndarray, eye: EyeROI, min_value: float = 175.0,
                            min_contrast: float = 40.0, above_sclera: float = 20.0,
                            max_blob_fraction: float = 0.05) -> np.ndarray:
    """The specularity mask of one eye ROI (§5.1, Fig. 10): intensity thresholding then
    morphological dilation. Brightness is max(B, G, R); inside the eye opening a pixel is a
    highlight when it is at least ``min_value``, at least ``above_sclera`` brighter than the
    95th percentile of the opening (the sclera's level: a highlight outshines the eye white),
    and at least ``min_contrast`` above the morphological opening of the brightness (a white
    top-hat with a disc of ~1/5 eye width: small bright spots only). Bright blobs larger than
    ``max_blob_fraction`` of the opening are dropped (an over-exposed eye white, not a glint).
    Returns (h, w) uint8 {0, 255}."""
    import cv2

    value = roi_bgr.max(axis=2)
    inside = eye.opening > 0
    if not inside.any():
        return np.zeros(value.shape, np.uint8)
    threshold = max(float(min_value), float(np.percentile(value[inside], 95)) + float(above_sclera))
    se = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (eye.kernel, eye.kernel))
    tophat = cv2.morphologyEx(value, cv2.MORPH_TOPHAT, se)
    mask = ((value >= threshold) & (tophat >= min_contrast) & inside).astype(np.uint8)
    if not mask.any():
        return mask
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    too_big = np.flatnonzero(stats[:, cv2.CC_STAT_AREA] > max_blob_fraction * inside.sum())
    too_big = too_big[too_big > 0]
    if len(too_big):
        mask[np.isin(labels, too_big)] = 0
    mask *= 255
    if mask.any():
        d = 2 * eye.dilate + 1
        mask = cv2.dilate(mask, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (d, d)))
    return mask


def remove_eye_highlights(texture: np.ndarray, rois: list[EyeROI], radius: float = 3.0,
                          **threshold_opts) -> tuple[np.ndarray, np.ndarray]:
    """Inpaint the lighting rig's specular highlights out of both eyes (§5.1, Fig. 10; Navier–
    Stokes inpainting, the paper's [10], ``cv2.INPAINT_NS``), ROI by ROI. Pixels outside the
    highlight mask are left bit-for-bit unchanged.

    texture: (S, S, 3) uint8 BGR, modified in place and returned. Returns (texture, mask (S, S)
    uint8 {0, 255}).
    """
    import cv2

    full_mask = np.zeros(texture.shape[:2], np.uint8)
    for eye in rois:
        x0, y0, x1, y1 = eye.box
        roi = texture[y0:y1, x0:x1]
        mask = specular_highlight_mask(roi, eye, **threshold_opts)
        if not mask.any():
            continue
        filled = cv2.inpaint(np.ascontiguousarray(roi), mask, radius, cv2.INPAINT_NS)
        sel = mask > 0
        roi[sel] = filled[sel]
        full_mask[y0:y1, x0:x1] = mask
    return texture, full_mask


@dataclass
class TexturePlan:
    """Everything of the texture stage that depends only on the rig (and the options), built
    once at node setup: p_ref's 178 control points, the coarse grid and its MLS operator, the
    mask and the composite's constant terms, the skin-sampling pixels, the eye ROIs."""

    size: int
    kind: str
    grid_step: int
    alpha: float
    p_ref: np.ndarray              # (68, 2)
    control_ref: np.ndarray        # (178, 2)
    grid: np.ndarray               # (ny, nx, 2): the coarse grid points that cover ``box``
    grid_range: tuple[int, int, int, int]  # their index range (kx0, ky0, kx1, ky1) in the full grid
    operator: MLSOperator
    reference: np.ndarray          # (S, S, 3) uint8 I_ref
    mask: np.ndarray               # (S, S) float32 I_mask
    mask_grid: np.ndarray          # (ny, nx) float32: I_mask at the grid points
    box: tuple[int, int, int, int]  # (x0, y0, x1, y1): bounding box of I_mask > 0, the only part warped
    mask_box: np.ndarray           # (h, w) float32 I_mask inside the box
    not_skin: np.ndarray           # (S, S) uint8 1 where I_ref is not skin (skin-likeness < 0.5): not recoloured
    skin_rows: np.ndarray          # box-relative rows / cols of the pixels where the skin tone is sampled
    skin_cols: np.ndarray
    reference_tone: np.ndarray     # (3,) BGR skin tone of I_ref at those pixels
    eyes: list[EyeROI]
    build_ms: float = 0.0


def _rig_inputs(rig) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
    size = int(rig.face_texture_size)
    ref = np.asarray(rig.reference_texture())
    mask = np.asarray(rig.face_mask(), np.float32)
    p_ref = np.asarray(rig.p_ref, np.float64)
    if ref.shape != (size, size, 3) or ref.dtype != np.uint8:
        raise TextureError(f"rig reference texture must be ({size}, {size}, 3) uint8, got {ref.shape} {ref.dtype}"
                           " — rebuild the rig (avatarbooth rig build)")
    if mask.shape != (size, size) or not np.all(np.isfinite(mask)) or mask.min() < -1e-3 or mask.max() > 1 + 1e-3:
        raise TextureError(f"rig face mask must be ({size}, {size}) float in [0, 1], got {mask.shape}"
                           " — rebuild the rig (avatarbooth rig build)")
    if p_ref.shape != (68, 2) or not np.all(np.isfinite(p_ref)) or p_ref.min() < 0 or p_ref.max() > size - 1:
        rng = f"x {p_ref[:, 0].min():.0f}…{p_ref[:, 0].max():.0f}, y {p_ref[:, 1].min():.0f}…{p_ref[:, 1].max():.0f}" \
            if p_ref.ndim == 2 and p_ref.shape[-1] == 2 else f"shape {p_ref.shape}"
        raise TextureError(f"rig p_ref must be (68, 2) finite face-texture pixels inside 0…{size - 1}, got {rng}"
                           " — rebuild the rig (avatarbooth rig build)")
    return size, ref, np.clip(mask, 0.0, 1.0), p_ref


def eye_opening_mask(p_ref: np.ndarray, size: int, grow: float = 1.25, feather_px: float = 2.0) -> np.ndarray:
    """The eye openings of the layout (the eye contours of p_ref grown by ``grow`` about their
    centres, feathered), added to I_mask: the eyeballs take their texture from the eye area of
    the face map (§4.1) and the highlights are removed there (Fig. 10), so the subject's eyes must
    be composited even where the head mesh has holes for them. Returns (size, size) float32."""
    import cv2

    m = np.zeros((size, size), np.float32)
    for first in (36, 42):
        eye = np.asarray(p_ref, np.float64)[first:first + 6]
        c = eye.mean(0)
        poly = c + grow * (eye - c)
        cv2.fillPoly(m, [np.round(poly * 16).astype(np.int32)], 1.0, cv2.LINE_AA, shift=4)
    return cv2.GaussianBlur(m, (0, 0), feather_px) if feather_px > 0 else m


def face_region_mask(p_ref: np.ndarray, size: int, margin: float = 0.0, feather_px: float = 5.0,
                     upper_jaw_pull: tuple = (0.025, 0.02, 0.01)) -> np.ndarray:
    """Where the photo shows face (a guard beyond the paper): the convex hull of the jaw contour
    0–16 and the band straight above its ends (forehead and scalp), plus a band along each brow,
    grown (or, negative, shrunk) by ``margin`` of the texture width and feathered. Beyond the jaw contour the
    photo shows hair, ears or background, which the artist mask may still let in at the temples;
    there the skin-toned I_ref is used instead. Returns (size, size) float32 in [0, 1]."""
    import cv2

    p = np.asarray(p_ref, np.float64)
    m = np.zeros((size, size), np.uint8)
    # the jaw's upper points sit on the silhouette, where the photo turns to hair, ears or
    # background: pull them in (in proportion to the jaw width) so that edge is not taken
    jaw = p[0:17].copy()
    width = float(np.linalg.norm(p[16] - p[0]))
    centre_x = (p[0, 0] + p[16, 0]) / 2
    for k, pull in enumerate(upper_jaw_pull):
        for i in (k, 16 - k):
            jaw[i, 0] += np.sign(centre_x - jaw[i, 0]) * pull * width
    cap = np.array([[jaw[16, 0], -size], [jaw[0, 0], -size]])  # straight up from the jaw's ends
    hull = cv2.convexHull(np.round(np.concatenate([jaw, cap]) * 16).astype(np.int32))
    cv2.fillPoly(m, [hull], 1, cv2.LINE_8, shift=4)
    # the brows may reach beyond the jaw's ends in the layout: keep them (a band along each brow)
    thick = max(3, int(round(0.35 * np.linalg.norm(p[19] - p[37]))))
    for first in (17, 22):
        cv2.polylines(m, [np.round(p[first:first + 5] * 16).astype(np.int32)], False, 1, thick, cv2.LINE_8, shift=4)
    r = int(round(abs(margin) * size))
    if r:
        se = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
        m = cv2.dilate(m, se) if margin > 0 else cv2.erode(m, se)
    return cv2.GaussianBlur(m.astype(np.float32), (0, 0), feather_px)


def non_skin_parts_mask(rig, size: int, parts=("teeth", "tongue"), grow_px: int = 4) -> np.ndarray:
    """Where the rig's teeth and tongue take their texture (their UV triangles, grown): never
    recoloured toward the skin tone. Zero when the rig has no such parts. Returns (size, size)
    float32 in {0, 1}."""
    import cv2

    m = np.zeros((size, size), np.uint8)
    rig_parts = getattr(rig, "parts", None) or {}
    uv = getattr(rig, "uv", None)
    for name in parts:
        part = rig_parts.get(name)
        if part is None or uv is None or getattr(part, "material", "face") != "face":
            continue
        px = np.asarray(uv, np.float64)[np.asarray(part.triangles)] * size - 0.5   # (T, 3, 2)
        cv2.fillPoly(m, list(np.round(px * 16).astype(np.int32)), 1, cv2.LINE_8, shift=4)
    if grow_px and m.any():
        m = cv2.dilate(m, np.ones((2 * grow_px + 1,) * 2, np.uint8))
    return m.astype(np.float32)


def build_texture_plan(rig, kind: str = "affine", grid_step: int = 8, alpha: float = 1.0,
                       contour_guard: bool = True) -> TexturePlan:
    """Precompute the rig-dependent part of the texture stage (see :class:`TexturePlan`)."""
    import cv2

    t0 = time.perf_counter()
    size, ref, mask, p_ref = _rig_inputs(rig)
    mask = np.maximum(mask, eye_opening_mask(p_ref, size))
    if contour_guard:
        mask = mask * face_region_mask(p_ref, size)
    control_ref = augmented_control_points(p_ref)
    check_control_points(control_ref, "the rig's p_ref")
    ys, xs = np.nonzero(mask > 1e-3)
    if len(ys) == 0:
        raise TextureError("the rig's face mask is empty — rebuild the rig (avatarbooth rig build)")
    box = (int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1)
    krange = grid_range_for_box(box, size, grid_step)
    kx0, ky0, kx1, ky1 = krange
    grid = coarse_grid_positions(size, grid_step)[ky0:ky1, kx0:kx1]  # only what the mask's box needs
    operator = MLSOperator.build(grid.reshape(-1, 2), control_ref, kind, alpha)
    mask_grid = cv2.remap(mask, grid[..., 0].astype(np.float32), grid[..., 1].astype(np.float32),
                          cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    skin = skin_sample_mask(p_ref, size) & (mask > 0.9)
    if skin.sum() < 100:
        skin = skin_sample_mask(p_ref, size)
    rows, cols = np.nonzero(skin)
    rows, cols = rows[::3], cols[::3]  # every third pixel is plenty for a median
    reference_tone = robust_skin_tone(ref[rows, cols])
    likeness = (skin_likeness(ref, reference_tone) * (1.0 - non_skin_parts_mask(rig, size))).astype(np.float32)
    x0, y0, x1, y1 = box
    plan = TexturePlan(
        size=size, kind=kind, grid_step=grid_step, alpha=alpha, p_ref=p_ref, control_ref=control_ref,
        grid=grid, grid_range=krange, operator=operator, reference=ref, mask=mask, mask_grid=mask_grid, box=box,
        mask_box=np.ascontiguousarray(mask[y0:y1, x0:x1]), not_skin=(likeness < 0.5).astype(np.uint8),
        skin_rows=rows - y0, skin_cols=cols - x0, reference_tone=reference_tone, eyes=eye_rois(p_ref, size))
    plan.build_ms = (time.perf_counter() - t0) * 1e3
    return plan


_PLANS: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def texture_plan(rig, kind: str = "affine", grid_step: int = 8, alpha: float = 1.0) -> TexturePlan:
    """:func:`build_texture_plan`, cached per rig object and options."""
    key = (kind, int(grid_step), float(alpha))
    try:
        per_rig = _PLANS.setdefault(rig, {})
    except TypeError:  # rig not weak-referenceable: no caching
        return build_texture_plan(rig, kind, grid_step, alpha)
    if key not in per_rig:
        per_rig[key] = build_texture_plan(rig, kind, grid_step, alpha)
    return per_rig[key]


# --------------------------------------------------------------------------------------------
# Input checks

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


# --------------------------------------------------------------------------------------------
# The stage

def composite_face_texture(warped_box: np.ndarray, plan: TexturePlan, gain: np.ndarray,
                           mask_box: np.ndarray | None = None) -> np.ndarray:
    """Eq. 1, I_tex = I_mask · I_warped + (1 − I_mask) · I_ref, where I_ref's skin (the pixels
    whose skin-likeness is ≥ 0.5) is first recoloured by the per-channel ``gain`` (subject tone /
    reference tone), a lookup table (the Fig. 16 extension; gain = 1 gives the paper's Eq. 1
    exactly). The warped
    image is only needed inside the mask's bounding box ``plan.box``.

    warped_box: (h, w, 3) uint8, the warped crop inside plan.box; gain: (3,); mask_box: the mask
    inside the box if not plan.mask_box. Returns (S, S, 3) uint8."""
    import cv2

    g = np.asarray(gain, np.float64)
    if np.all(np.abs(g - 1.0) < 1e-3):
        out = plan.reference.copy()
    else:
        lut = np.clip(np.round(np.arange(256.0)[:, None] * g[None, :]), 0, 255).astype(np.uint8).reshape(1, 256, 3)
        out = cv2.LUT(plan.reference, lut)
        cv2.copyTo(plan.reference, plan.not_skin, out)  # teeth, tongue, eye whites keep their colour
    x0, y0, x1, y1 = plan.box
    m = plan.mask_box if mask_box is None else mask_box
    out[y0:y1, x0:x1] = cv2.blendLinear(warped_box, np.ascontiguousarray(out[y0:y1, x0:x1]), m, 1.0 - m)
    return out


def build_face_texture(crop: np.ndarray, crop_points: np.ndarray, rig, *, kind: str = "affine",
                       grid_step: int = 8, alpha: float = 1.0, exact: bool = False,
                       remove_highlights: bool = True, skin_blend: float = 1.0,
                       highlight_min_value: float = 175.0, highlight_min_contrast: float = 40.0,
                       prefilter: bool = True,
                       debug: bool = False, plan: TexturePlan | None = None) -> FaceTextureResult:
    """The face texture of one capture (§5.1): MLS-warp the crop onto the rig's layout, composite
    by Eq. 1 over I_ref, inpaint the eye highlights.

    crop: (h, w, 3) uint8 BGR face crop of the best camera; crop_points: (68, 2) its landmarks in
    crop pixels; rig: anything with ``face_texture_size``, ``reference_texture()``,
    ``face_mask()``, ``p_ref``. Options: ``kind`` affine | similarity | rigid; ``grid_step``
    coarse grid spacing in texture px; ``exact`` per-pixel MLS (slow, for tests);
    ``skin_blend`` in [0, 1], how far I_ref's skin outside the mask moves to the subject's tone
    (0 = the paper's Eq. 1); ``prefilter`` halves the crop (``cv2.pyrDown``) while it has ≥ 2
    crop px per texture px, so the bilinear remap does not alias. Raises :class:`TextureError` on
    bad input.
    """
    import cv2

    if plan is None:
        plan = texture_plan(rig, kind, grid_step, alpha)
    S, step = plan.size, plan.grid_step
    timings = {}
    t0 = time.perf_counter()
    q = check_texture_inputs(crop, crop_points, plan.control_ref)
    levels = 0
    if prefilter:  # an 18 MP crop is 2–3 crop px per texture px: halve it first (anti-aliasing)
        while crop_texture_scale(q, plan.control_ref) >= 2.0 and min(crop.shape[:2]) >= 2 * MIN_CROP_PX:
            crop = cv2.pyrDown(crop)
            q = q / 2.0
            levels += 1
    h, w = crop.shape[:2]

    # --- warp: backward map texture → crop, inside the mask's bounding box only
    grid_map, fmap = warp_map(plan, q)
    inside = ((grid_map[..., 0] >= -0.5) & (grid_map[..., 0] <= w - 0.5)
              & (grid_map[..., 1] >= -0.5) & (grid_map[..., 1] <= h - 0.5))
    check_fold_over(grid_map, plan.mask_grid)
    x0, y0, x1, y1 = plan.box
    if exact:
        gy, gx = np.mgrid[y0:y1, x0:x1]
        v = np.stack([gx.ravel(), gy.ravel()], 1).astype(np.float64)
        fmap = mls_deform_points(v, plan.control_ref, q, plan.kind, plan.alpha).reshape(y1 - y0, x1 - x0, 2)
        fmap = fmap.astype(np.float32)
        warped = cv2.remap(crop, fmap, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    else:
        m1, m2 = cv2.convertMaps(fmap, None, cv2.CV_16SC2)
        warped = cv2.remap(crop, m1, m2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    t1 = time.perf_counter()

    # --- composite (Eq. 1), restricted to where the crop has data, with the Fig. 16 skin tone
    mask_box = None
    coverage = 1.0
    if not inside.all():
        valid = cv2.GaussianBlur(inside.astype(np.float32), (3, 3), 0)
        valid = np.where(inside, valid, 0.0).astype(np.float32)
        total = float(plan.mask_grid.sum())
        coverage = float((plan.mask_grid * valid).sum() / total) if total > 0 else 1.0
        if coverage < 0.5:
            raise TextureError(f"the face crop covers only {coverage:.0%} of the texture's face region — the crop "
                               "is cut too tight or the landmarks are wrong; check the landmark detector's crop")
        mask_box = plan.mask_box * upsample_grid_box(valid, plan.grid_range, plan.box, step)
    samples = warped[plan.skin_rows, plan.skin_cols]
    if mask_box is not None:
        samples = samples[mask_box[plan.skin_rows, plan.skin_cols] > 0.5]
    skin_tone = robust_skin_tone(samples) if len(samples) >= 8 else plan.reference_tone.copy()
    gain = np.clip(skin_tone / np.maximum(plan.reference_tone, 1.0), 0.25, 4.0)
    gain = 1.0 + float(skin_blend) * (gain - 1.0)
    image = composite_face_texture(warped, plan, gain, mask_box)
    t2 = time.perf_counter()

    # --- specular highlights in the eyes (Fig. 10)
    hl_mask = None
    if remove_highlights:
        before = image.copy() if debug else None
        image, hl_mask = remove_eye_highlights(image, plan.eyes, min_value=highlight_min_value,
                                               min_contrast=highlight_min_contrast)
    t3 = time.perf_counter()

    timings = {"warp": (t1 - t0) * 1e3, "composite": (t2 - t1) * 1e3, "inpaint": (t3 - t2) * 1e3}
    timings["texture"] = timings["warp"] + timings["composite"] + timings["inpaint"]
    result = FaceTextureResult(image=image, skin_tone=skin_tone, timings_ms=timings, coverage=coverage,
                               highlight_pixels=int((hl_mask > 0).sum()) if hl_mask is not None else 0,
                               control_points=q * 2.0 ** levels, control_points_ref=plan.control_ref,
                               pyramid_levels=levels)
    if debug:
        warped_full = np.zeros((S, S, 3), np.uint8)
        warped_full[y0:y1, x0:x1] = warped
        mask_full = plan.mask.copy()
        if mask_box is not None:
            mask_full[y0:y1, x0:x1] = mask_box
        result.debug = {"warped": warped_full, "map_box": fmap, "grid_map": grid_map, "mask": mask_full,
                        "highlight_mask": hl_mask if hl_mask is not None else np.zeros((S, S), np.uint8),
                        "before_inpaint": before if remove_highlights else image.copy()}
    return result


def warp_map(plan: TexturePlan, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The backward map of the fast warp: MLS solved at the coarse grid points (one matrix
    product with q, :class:`MLSOperator`), upsampled bilinearly to the pixels of ``plan.box``.
    q: (178, 2) crop control points. Returns (grid_map (ny, nx, 2), map (h, w, 2)) float32,
    crop pixels."""
    grid_map = plan.operator.apply(q).reshape(plan.grid.shape).astype(np.float32)
    return grid_map, upsample_grid_box(grid_map, plan.grid_range, plan.box, plan.grid_step)


def crop_texture_scale(q: np.ndarray, control_ref: np.ndarray) -> float:
    """Crop pixels per texture pixel: sqrt(|det|) of the best affine map from the texture's
    control points (178, 2) to the crop's q (178, 2)."""
    P = np.c_[control_ref, np.ones(len(control_ref))]
    L = np.linalg.lstsq(P, q, rcond=None)[0][:2]
    return float(np.sqrt(abs(np.linalg.det(L))))


def check_fold_over(grid_map: np.ndarray, mask_grid: np.ndarray, max_fraction: float = 0.02) -> None:
    """Reject a warp that folds over inside the face (the crop's landmarks cross each other):
    the Jacobian determinant of the coarse backward map must be positive on at least
    1 − max_fraction of the masked cells. grid_map (n, n, 2), mask_grid (n, n)."""
    dx = grid_map[:-1, 1:] - grid_map[:-1, :-1]
    dy = grid_map[1:, :-1] - grid_map[:-1, :-1]
    det = dx[..., 0] * dy[..., 1] - dx[..., 1] * dy[..., 0]
    wgt = mask_grid[:-1, :-1] > 0.5
    if wgt.sum() == 0:
        return
    folded = float(((det <= 0) & wgt).sum() / wgt.sum())
    if folded > max_fraction:
        raise TextureError(f"degenerate control points: the warp folds over on {folded:.0%} of the face "
                           "(landmarks cross each other) — the landmark detection is wrong; capture again")


# --------------------------------------------------------------------------------------------
# Encoding, stand-in rig

def encode_png(image_bgr: np.ndarray, compression: int = 1) -> bytes:
    """PNG bytes of a BGR uint8 image, tagged sRGB (an sRGB chunk after IHDR)."""
    import cv2
    import zlib

    ok, buf = cv2.imencode(".png", image_bgr, [cv2.IMWRITE_PNG_COMPRESSION, int(compression),
                                               cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE])
    if not ok:
        raise TextureError("could not encode the texture as PNG")
    data = buf.tobytes()
    chunk = b"sRGB" + b"\x00"
    srgb = len(b"\x00").to_bytes(4, "big") + chunk + zlib.crc32(chunk).to_bytes(4, "big")
    return data[:33] + srgb + data[33:]


#: mean iBUG-68 shape of 31 frontal faces (30 London set + the astronaut, dlib, Procrustes-aligned,
#: mirror-symmetrised), scaled to a 640 px jaw width and centred in a 1024² layout
MEAN_SHAPE_1024 = np.array([
    [192.0, 381.8], [198.8, 465.5], [211.4, 546.8], [225.8, 628.3], [249.7, 705.9], [292.9, 772.0],
    [354.9, 824.7], [428.1, 862.1], [512.0, 873.3], [595.9, 862.1], [669.1, 824.7], [731.1, 772.0],
    [774.3, 705.9], [798.2, 628.3], [812.6, 546.8], [825.2, 465.5], [832.0, 381.8], [243.9, 310.1],
    [280.7, 264.3], [339.1, 246.7], [399.7, 253.4], [457.8, 275.0], [566.2, 275.0], [624.3, 253.4],
    [684.9, 246.7], [743.3, 264.3], [780.1, 310.1], [512.0, 341.9], [512.0, 393.2], [512.0, 443.1],
    [512.0, 495.0], [453.6, 543.5], [481.8, 552.6], [512.0, 559.8], [542.2, 552.6], [570.4, 543.5],
    [314.5, 363.0], [348.1, 338.1], [391.9, 338.4], [429.9, 366.4], [390.0, 377.2], [346.6, 378.8],
    [594.1, 366.4], [632.1, 338.4], [675.9, 338.1], [709.5, 363.0], [677.4, 378.8], [634.0, 377.2],
    [396.7, 660.1], [440.5, 633.9], [481.3, 619.5], [512.0, 627.8], [542.7, 619.5], [583.5, 633.9],
    [627.3, 660.1], [584.3, 685.4], [544.5, 695.7], [512.0, 698.3], [479.5, 695.7], [439.7, 685.4],
    [417.4, 659.9], [480.8, 651.1], [512.0, 653.3], [543.2, 651.1], [606.6, 659.9], [543.1, 654.3],
    [512.0, 657.6], [480.9, 654.3]])


class StandInRig:
    """A stand-in for the rig's texture API (benchmarks and tests without assets/rig/): p_ref =
    :data:`MEAN_SHAPE_1024`, a flat skin-coloured I_ref and a feathered elliptical mask from the
    jaw up over the forehead."""

    face_texture_size = 1024
    version = "stand-in"

    def __init__(self, colour_bgr=(150, 170, 205)):
        import cv2

        S = self.face_texture_size
        self.p_ref = MEAN_SHAPE_1024.copy()
        self._ref = np.empty((S, S, 3), np.uint8)
        self._ref[:] = np.asarray(colour_bgr, np.uint8)
        m = np.zeros((S, S), np.float32)
        p = self.p_ref
        cx = (p[0, 0] + p[16, 0]) / 2
        top = p[19, 1] - 0.45 * (p[8, 1] - p[27, 1])
        cy, ay = (top + p[8, 1]) / 2, (p[8, 1] - top) / 2
        ax = (p[16, 0] - p[0, 0]) / 2 * 1.0
        cv2.ellipse(m, (int(cx), int(cy)), (int(ax), int(ay)), 0, 0, 360, 1.0, -1)
        self._mask = cv2.GaussianBlur(m, (0, 0), 12)

    def reference_texture(self) -> np.ndarray:
        return self._ref.copy()

    def face_mask(self) -> np.ndarray:
        return self._mask.copy()


# --------------------------------------------------------------------------------------------
# Node

#: launch parameters passed on to build_face_texture
OPTION_KEYS = ("kind", "grid_step", "alpha", "remove_highlights", "skin_blend",
               "highlight_min_value", "highlight_min_contrast")


def load_texture_rig(name: str | None = None):
    """The rig whose texture layout is used: ``avatarbooth.rig.load_rig()``, or the
    :class:`StandInRig` when ``name == "stand-in"`` (tests, benchmarks without assets)."""
    if name == "stand-in":
        return StandInRig()
    try:
        from avatarbooth.rig import load_rig
    except ImportError as exc:
        raise TextureError(f"the rig package is not available ({exc}) — build the rig (avatarbooth rig build) "
                           "or pass --stand-in-rig") from exc
    return load_rig()


class TextureBuilder(Node):
    """FaceLandmarks → FaceTexture: :func:`build_face_texture` on the best camera's face crop."""

    name = "texture_builder"
    inputs = ["FaceLandmarks"]
    outputs = ["FaceTexture"]

    def setup(self):
        self.rig = load_texture_rig(self.params.get("rig"))
        self.opts = {k: self.params[k] for k in OPTION_KEYS if k in self.params}
        self.plan = texture_plan(self.rig, self.opts.get("kind", "affine"), self.opts.get("grid_step", 8),
                                 self.opts.get("alpha", 1.0))
        # warm-up on a drawn face so the first capture does not pay for first-touch allocations
        crop, pts = _drawn_face()
        build_face_texture(crop, pts, self.rig, plan=self.plan)

    def process(self, inputs, ctx):
        from avatarbooth.messages import FaceTexture

        lm = inputs["FaceLandmarks"]
        if (ctx.overrides or {}).get("generic_face"):  # paper §7: the generic face for this subject
            image, tone, timings = self.plan.reference.copy(), self.plan.reference_tone, {"texture": 0.0}
        else:
            try:
                res = build_face_texture(np.asarray(lm.crop), np.asarray(lm.crop_points), self.rig, plan=self.plan,
                                         **{k: v for k, v in self.opts.items() if k not in ("kind", "grid_step", "alpha")})
            except TextureError as exc:
                raise StageFailure(f"face texture ({lm.best_camera}): {exc}") from exc
            image, tone, timings = res.image, res.skin_tone, dict(res.timings_ms)
        t0 = time.perf_counter()
        png = encode_png(image)
        timings["png"] = (time.perf_counter() - t0) * 1e3
        return [FaceTexture(png=png, camera=str(lm.best_camera), size=int(image.shape[0]),
                            skin_tone=[float(x) for x in tone],
                            timings_ms={k: round(float(v), 3) for k, v in timings.items()})]


def _drawn_face(size: int = 400) -> tuple[np.ndarray, np.ndarray]:
    """A flat skin-coloured crop with the contours of :data:`MEAN_SHAPE_1024` drawn in (warm-up)."""
    import cv2

    img = np.full((size, size, 3), (120, 150, 200), np.uint8)
    pts = (MEAN_SHAPE_1024 - 512) * (size / 1024 * 0.8) + size / 2
    for a, b in SEGMENTS:
        cv2.line(img, tuple(np.round(pts[a]).astype(int)), tuple(np.round(pts[b]).astype(int)), (40, 50, 70), 2)
    return img, pts


# --------------------------------------------------------------------------------------------
# Debug pictures, evaluation helpers

def draw_control_points(image: np.ndarray, points: np.ndarray, radius: int = 3) -> np.ndarray:
    """A copy of image with the 68 landmarks in red and the 110 inserted points in blue (Fig. 9)."""
    import cv2

    out = image.copy()
    r = max(1, int(round(radius * max(image.shape[:2]) / 1024)))
    for i, (x, y) in enumerate(np.asarray(points, np.float64)):
        colour = (0, 0, 255) if i < 68 else (255, 0, 0)
        cv2.circle(out, (int(round(x * 16)), int(round(y * 16))), r * 16, colour, -1, cv2.LINE_AA, shift=4)
    return out


def write_debug_images(folder: str | Path, crop: np.ndarray, result: FaceTextureResult) -> list[str]:
    """``--debug``: warped.png, mask.png, highlight_mask.png, points_source.png (crop with its
    control points), points_result.png (texture with p_ref's control points). Returns paths."""
    import cv2

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    d = result.debug
    images = {
        "warped.png": d["warped"],
        "mask.png": np.clip(d["mask"] * 255 + 0.5, 0, 255).astype(np.uint8),
        "highlight_mask.png": d["highlight_mask"],
        "before_inpaint.png": d["before_inpaint"],
        "points_source.png": draw_control_points(crop, result.control_points),
        "points_result.png": draw_control_points(result.image, result.control_points_ref),
    }
    paths = []
    for name, img in images.items():
        path = folder / name
        cv2.imwrite(str(path), img)
        paths.append(str(path))
    return paths


def detect_texture_landmarks(image_bgr: np.ndarray) -> np.ndarray | None:
    """The landmark detector's 68 points on an image (the project's dlib backend; dlib directly
    when that module is unavailable). Returns (68, 2) float or None when no face is found."""
    try:
        from avatarbooth.nodes.landmarks.backends import get_backend

        faces = get_backend("dlib").detect(image_bgr, {})
        return np.asarray(faces[0].points, np.float64)[:, :2] if faces else None
    except ImportError:
        return _dlib_landmarks(image_bgr)


def _dlib_model_path() -> str:
    try:
        import face_recognition_models

        return face_recognition_models.pose_predictor_model_location()
    except Exception:  # face_recognition_models needs pkg_resources, gone from new setuptools
        import importlib.util

        spec = importlib.util.find_spec("face_recognition_models")
        if spec is None or not spec.submodule_search_locations:
            raise TextureError("face_recognition_models is not installed — pip install face_recognition_models")
        return str(Path(list(spec.submodule_search_locations)[0]) / "models" / "shape_predictor_68_face_landmarks.dat")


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


# --------------------------------------------------------------------------------------------
# Commands

def _fail(msg: str) -> int:
    print(f"avatarbooth: {msg}", file=sys.stderr)
    return 1


def _write_bytes_atomic(path: Path, data: bytes) -> None:
    import os

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def _texture_opts(args) -> dict:
    return {"kind": args.kind, "grid_step": args.grid_step, "remove_highlights": not args.no_highlights,
            "skin_blend": args.skin_blend}


def cmd_texture(args) -> int:
    """``avatarbooth texture CAPTURE_DIR --out face.png``: landmarks, then the face texture."""
    from avatarbooth.recording import RecordingError, read_capture

    try:
        capture = read_capture(args.capture_dir)
    except (RecordingError, OSError) as exc:
        return _fail(f"{args.capture_dir}: {exc}")
    try:
        from avatarbooth.nodes.landmark_detector import LandmarkError, detect_stereo_landmarks
    except ImportError as exc:
        return _fail(f"the landmark detector is not available ({exc})")
    try:
        sl = detect_stereo_landmarks(capture.c1_jpeg, capture.c2_jpeg, capture.calibration, args.detector)
    except LandmarkError as exc:
        return _fail(f"{args.capture_dir}: {exc}")
    try:
        rig = load_texture_rig("stand-in" if args.stand_in_rig else None)
        res = build_face_texture(sl.crop, sl.crop_points, rig, debug=bool(args.debug), **_texture_opts(args))
    except TextureError as exc:
        return _fail(f"{args.capture_dir}: {exc}")
    t0 = time.perf_counter()
    png = encode_png(res.image)
    png_ms = (time.perf_counter() - t0) * 1e3
    out = Path(args.out)
    _write_bytes_atomic(out, png)
    debug_paths = write_debug_images(args.debug, sl.crop, res) if args.debug else []
    report = {
        "capture": str(args.capture_dir), "out": str(out), "camera": sl.best_camera, "size": int(res.image.shape[0]),
        "skin_tone_bgr": [round(float(x), 1) for x in res.skin_tone], "coverage": round(res.coverage, 4),
        "highlight_pixels": res.highlight_pixels, "crop_size": [int(sl.crop.shape[1]), int(sl.crop.shape[0])],
        "timings_ms": {**{k: round(v, 2) for k, v in res.timings_ms.items()}, "png": round(png_ms, 2),
                       "landmarks": sl.timings_ms.get("total_ms")},
        "budget_ms": 80.0, "debug": debug_paths,
    }
    if args.json:
        print(json.dumps(report))
    else:
        t = report["timings_ms"]
        print(f"{out}: {report['size']}² face texture from {sl.best_camera}, skin tone BGR {report['skin_tone_bgr']}, "
              f"warp {t['warp']:.1f} + composite {t['composite']:.1f} + inpaint {t['inpaint']:.1f} = "
              f"{t['texture']:.1f} ms (budget 80 ms), png {t['png']:.1f} ms")
        for p in debug_paths:
            print(f"  debug: {p}")
    return 0


def _test_face(image_path: str | None) -> tuple[np.ndarray, np.ndarray, str]:
    """(crop, crop_points, name) of a face for benchmarks: an image file, or scikit-image's
    astronaut; the crop is cut like the landmark detector cuts it."""
    import cv2

    if image_path:
        img = cv2.imread(str(image_path))
        if img is None:
            raise TextureError(f"{image_path}: not a readable image")
        name = str(image_path)
    else:
        try:
            import skimage.data
        except ImportError as exc:
            raise TextureError("scikit-image is not installed (pip install scikit-image) — or pass --image") from exc
        img = cv2.cvtColor(skimage.data.astronaut(), cv2.COLOR_RGB2BGR)
        name = "skimage.data.astronaut"
    pts = detect_texture_landmarks(img)
    if pts is None:
        raise TextureError(f"{name}: no face found")
    return _crop_like_detector(img, pts) + (name,)


def _crop_like_detector(img: np.ndarray, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    try:
        from avatarbooth.nodes.landmarks.geometry import face_crop_box

        x0, y0, x1, y1 = face_crop_box(pts, (img.shape[1], img.shape[0]))
    except ImportError:
        x0, y0, x1, y1 = 0, 0, img.shape[1], img.shape[0]
    return np.ascontiguousarray(img[y0:y1, x0:x1]), pts - [x0, y0]


def _capture_face(folder: str) -> tuple[np.ndarray, np.ndarray, str]:
    """(crop, crop_points, name) of a capture folder, through the landmark detector."""
    from avatarbooth.nodes.landmark_detector import LandmarkError, detect_stereo_landmarks
    from avatarbooth.recording import RecordingError, read_capture

    try:
        cap = read_capture(folder)
        sl = detect_stereo_landmarks(cap.c1_jpeg, cap.c2_jpeg, cap.calibration)
    except (RecordingError, LandmarkError, OSError) as exc:
        raise TextureError(f"{folder}: {exc}") from exc
    return sl.crop, sl.crop_points, f"{folder} ({sl.best_camera})"


def cmd_bench_texture(args) -> int:
    """``avatarbooth bench-texture``: warp + composite + inpaint timings vs budget and paper."""
    try:
        crop, pts, name = _capture_face(args.capture) if args.capture else _test_face(args.image)
        rig = load_texture_rig("stand-in" if args.stand_in_rig else None)
    except TextureError as exc:
        return _fail(str(exc))
    t0 = time.perf_counter()
    plan = build_texture_plan(rig, args.kind, args.grid_step)
    setup_ms = (time.perf_counter() - t0) * 1e3
    keys = ("warp", "composite", "inpaint", "texture", "png")
    runs = {k: [] for k in keys}
    cpu = []
    for i in range(args.warmup + args.repeat):
        c0 = time.process_time()
        res = build_face_texture(crop, pts, rig, plan=plan, **_texture_opts(args))
        c1 = time.process_time()
        t1 = time.perf_counter()
        encode_png(res.image)
        if i >= args.warmup:
            for k in keys[:-1]:
                runs[k].append(res.timings_ms[k])
            runs["png"].append((time.perf_counter() - t1) * 1e3)
            cpu.append((c1 - c0) * 1e3)
    try:
        import os

        load = os.getloadavg()[0]
    except (AttributeError, OSError):
        load = float("nan")
    stats = {k: {"median": round(float(np.median(v)), 2), "p95": round(float(np.percentile(v, 95)), 2),
                 "min": round(float(np.min(v)), 2)} for k, v in runs.items()}
    paper = {"warp": 760.0, "composite": 780.0, "texture": 1540.0}
    report = {"image": name, "crop_size": [int(crop.shape[1]), int(crop.shape[0])], "rig": getattr(rig, "version", "?"),
              "kind": args.kind, "grid_step": args.grid_step, "repeat": args.repeat, "setup_ms": round(setup_ms, 1),
              "stats_ms": stats, "budget_ms": 80.0, "paper_ms": paper,
              "within_budget": stats["texture"]["median"] <= 80.0,
              "speedup_vs_paper": round(paper["texture"] / max(stats["texture"]["median"], 1e-9), 1),
              "cpu_ms_median": round(float(np.median(cpu)), 2), "load_average_1min": round(load, 2),
              "pyramid_levels": res.pyramid_levels}
    if args.json:
        print(json.dumps(report))
    else:
        print(f"texture stage on {name} ({crop.shape[1]}×{crop.shape[0]} crop), rig {report['rig']}, {args.kind} MLS on a "
              f"{args.grid_step} px grid, {args.repeat} runs; setup (per rig, once) {setup_ms:.0f} ms")
        print(f"{'step':10s} {'median':>8s} {'p95':>8s} {'min':>8s}  paper")
        for k in keys:
            print(f"{k:10s} {stats[k]['median']:8.1f} {stats[k]['p95']:8.1f} {stats[k]['min']:8.1f}  "
                  f"{paper.get(k, float('nan')):6.0f}")
        print(f"CPU time (all threads) per texture, median {report['cpu_ms_median']:.1f} ms; load average {load:.1f} "
              f"on {os.cpu_count()} CPUs (timings are wall clock, shared machine)")
        print(f"budget warp+composite+inpaint ≤ 80 ms: {'OK' if report['within_budget'] else 'OVER'} "
              f"({report['speedup_vs_paper']}× faster than the paper's 1.54 s)")
    return 0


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


def _preview(crop: np.ndarray, pts: np.ndarray, image: np.ndarray, found: np.ndarray | None, p_ref: np.ndarray) -> np.ndarray:
    """Before/after picture: the crop with its landmarks | the texture with p_ref (green) and the
    landmarks found on it (red), both 512 px high."""
    import cv2

    h = 512
    s = h / crop.shape[0]
    left = cv2.resize(crop, (int(round(crop.shape[1] * s)), h), interpolation=cv2.INTER_AREA)
    for x, y in pts * s:
        cv2.circle(left, (int(x), int(y)), 2, (0, 0, 255), -1)
    right = cv2.resize(image, (h, h), interpolation=cv2.INTER_AREA)
    k = h / image.shape[0]
    for x, y in p_ref * k:
        cv2.circle(right, (int(x), int(y)), 3, (0, 200, 0), 1)
    if found is not None:
        for x, y in found * k:
            cv2.circle(right, (int(x), int(y)), 1, (0, 0, 255), -1)
    plain = cv2.resize(image, (h, h), interpolation=cv2.INTER_AREA)
    return np.concatenate([left, plain, right], axis=1)


def render_on_rig(rig, texture: np.ndarray, weights: np.ndarray | None = None, size: int = 512) -> np.ndarray | None:
    """Front and side views of the rig's head, eyes and teeth textured with ``texture`` (the
    rig's orthographic preview renderer), face weights ``weights`` (15,) or all 0.5. None when
    the rig has no mesh (the stand-in) or its preview module is missing."""
    try:
        from avatarbooth.rig.preview import render
    except ImportError:
        return None
    if not hasattr(rig, "face_mesh") or not hasattr(rig, "parts"):
        return None
    verts = rig.face_mesh(np.full(len(rig.face_names), 0.5) if weights is None else np.asarray(weights, float))
    parts = [rig.parts[n] for n in ("head", "eye_left", "eye_right", "teeth") if n in rig.parts]
    tris = np.concatenate([p.triangles for p in parts])
    e1 = verts[tris[:, 1]] - verts[tris[:, 0]]
    e2 = verts[tris[:, 2]] - verts[tris[:, 0]]
    fn = np.cross(e1, e2)
    normals = np.zeros_like(verts)
    for k in range(3):
        np.add.at(normals, tris[:, k], fn)
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    lm = verts[np.asarray(rig.landmark_vertices)]
    centre = (lm.min(0) + lm.max(0)) / 2
    scale = 0.65 * size / float(np.ptp(lm[:, 1]))
    views = [render(verts, tris, normals, center=centre, scale=scale, size=(size, size), view=v, uv=rig.uv,
                    textures=[texture], tri_texture=np.zeros(len(tris), int)) for v in ("front", "side")]
    return np.concatenate(views, axis=1)


def _eyes_preview(res: FaceTextureResult, plan: TexturePlan, zoom: int = 3) -> np.ndarray:
    """Both eye ROIs, zoomed: before inpainting | highlight mask in red | after."""
    import cv2

    x0 = min(e.box[0] for e in plan.eyes)
    y0 = min(e.box[1] for e in plan.eyes)
    x1 = max(e.box[2] for e in plan.eyes)
    y1 = max(e.box[3] for e in plan.eyes)
    before = res.debug["before_inpaint"]
    marked = before.copy()
    marked[res.debug["highlight_mask"] > 0] = (0, 0, 255)
    rows = [img[y0:y1, x0:x1] for img in (before, marked, res.image)]
    out = np.concatenate(rows, axis=0)
    return cv2.resize(out, None, fx=zoom, fy=zoom, interpolation=cv2.INTER_NEAREST)


def cmd_eval_texture(args) -> int:
    """``avatarbooth eval-texture [DIR]``: landmarks on the produced textures vs p_ref on real
    photos (and the astronaut), grid-vs-exact map error, before/after previews."""
    import cv2
    import glob

    try:
        rig = load_texture_rig("stand-in" if args.stand_in_rig else None)
    except TextureError as exc:
        return _fail(str(exc))
    plan = texture_plan(rig, args.kind, args.grid_step)
    files = []
    for d in args.faces or []:
        if (Path(d) / "capture.json").is_file():
            files.append(d)
        elif Path(d).is_dir() and any((c / "capture.json").is_file() for c in Path(d).iterdir()):
            files += sorted(str(c) for c in Path(d).iterdir() if (c / "capture.json").is_file())
        elif Path(d).is_dir():
            files += sorted(glob.glob(str(Path(d) / "*.jpg")) + glob.glob(str(Path(d) / "*.png")))
        else:
            files.append(d)
    names = files + (["astronaut"] if not args.no_astronaut else [])
    if args.limit:
        names = names[:args.limit]
    preview = Path(args.preview) if args.preview else None
    if preview:
        preview.mkdir(parents=True, exist_ok=True)
    rows = []
    for name in names:
        try:
            if (Path(name) / "capture.json").is_file():
                crop, pts, label = _capture_face(name)
            else:
                crop, pts, label = _test_face(None if name == "astronaut" else name)
            ev = evaluate_texture_alignment(crop, pts, rig, plan=plan, debug=bool(preview), **_texture_opts(args))
        except TextureError as exc:
            rows.append({"image": name, "error": str(exc)})
            continue
        row = {"image": label, "found": ev["found"]}
        if ev["found"]:
            row.update(mean_px=round(ev["mean_px"], 2), max_px=round(ev["max_px"], 2),
                       mean_pct_width=round(ev["mean_pct_width"], 3), inner_pct_width=round(ev["inner_pct_width"], 3),
                       jaw_pct_width=round(ev["jaw_pct_width"], 3))
        res = ev["result"]
        row.update(highlight_pixels=res.highlight_pixels, coverage=round(res.coverage, 4),
                   texture_ms=round(res.timings_ms["texture"], 1))
        if args.exact:
            q = check_texture_inputs(crop, pts, plan.control_ref)
            row["map_error"] = map_error_px(plan, q)
        if preview:
            stem = "astronaut" if name == "astronaut" else Path(name).stem
            cv2.imwrite(str(preview / f"{stem}_before_after.png"),
                        _preview(crop, pts, res.image, ev.get("points"), rig.p_ref))
            cv2.imwrite(str(preview / f"{stem}_texture.png"), res.image)
            if res.debug:
                cv2.imwrite(str(preview / f"{stem}_eyes.png"), _eyes_preview(res, plan))
            on_rig = render_on_rig(rig, res.image)
            if on_rig is not None:
                cv2.imwrite(str(preview / f"{stem}_on_rig.png"), on_rig)
        rows.append(row)
    ok = [r for r in rows if r.get("found")]
    summary = {"images": len(rows), "found": len(ok), "errors": sum("error" in r for r in rows),
               "limit_pct_width": 1.5}
    if ok:
        m = np.array([r["mean_pct_width"] for r in ok])
        summary.update(mean_pct_width=round(float(m.mean()), 3), worst_pct_width=round(float(m.max()), 3),
                       mean_px=round(float(np.mean([r["mean_px"] for r in ok])), 2),
                       within_limit=int((m <= 1.5).sum()),
                       inner_pct_width=round(float(np.mean([r["inner_pct_width"] for r in ok])), 3),
                       jaw_pct_width=round(float(np.mean([r["jaw_pct_width"] for r in ok])), 3))
    if args.exact and ok:
        summary["map_error_mean_px"] = round(float(np.mean([r["map_error"]["float"]["mean_px"] for r in ok if "map_error" in r])), 4)
        summary["map_error_mean_px_fixed"] = round(float(np.mean([r["map_error"]["fixed"]["mean_px"] for r in ok if "map_error" in r])), 4)
    report = {"rig": getattr(rig, "version", "?"), "kind": args.kind, "summary": summary, "rows": rows,
              "preview": str(preview) if preview else None}
    if args.json:
        print(json.dumps(report))
    else:
        for r in rows:
            if "error" in r:
                print(f"{r['image']}: {r['error']}")
            elif not r["found"]:
                print(f"{r['image']}: no face found on the texture")
            else:
                extra = f", map error {r['map_error']['float']['mean_px']:.3f} px" if "map_error" in r else ""
                print(f"{Path(r['image']).name}: landmarks on texture vs p_ref mean {r['mean_px']:.1f} px = "
                      f"{r['mean_pct_width']:.2f} % of the width (inner 17–67 {r['inner_pct_width']:.2f} %, jaw "
                      f"{r['jaw_pct_width']:.2f} %, max {r['max_px']:.1f} px){extra}")
        print(json.dumps(summary))
        if preview:
            print(f"previews: {preview}")
    return 0


def register(subparsers) -> None:
    """Add ``texture``, ``bench-texture`` and ``eval-texture`` to the avatarbooth command."""
    def common(p):
        p.add_argument("--kind", choices=MLS_KINDS, default="affine", help="MLS variant (default affine)")
        p.add_argument("--grid-step", type=int, default=8, help="coarse MLS grid spacing in texture px (default 8)")
        p.add_argument("--no-highlights", action="store_true", help="keep the eye highlights")
        p.add_argument("--skin-blend", type=float, default=1.0,
                       help="0..1: recolour I_ref's skin outside the mask toward the subject's tone (0 = paper Eq. 1)")
        p.add_argument("--stand-in-rig", action="store_true", help="use the built-in stand-in layout instead of the rig")
        p.add_argument("--json", action="store_true", help="print one JSON object")

    p = subparsers.add_parser("texture", help="build a capture's 1024² face texture (paper §5.1)")
    p.add_argument("capture_dir", help="a capture folder (c1.jpg, c2.jpg, calibration.json)")
    p.add_argument("--out", required=True, help="where to write the PNG")
    p.add_argument("--debug", metavar="DIR", help="write warped image, mask, highlight mask, control points")
    p.add_argument("--detector", default=None, help="landmark backend (default: the detector's default)")
    common(p)
    p.set_defaults(func=cmd_texture)

    p = subparsers.add_parser("bench-texture", help="time warp + composite + inpaint against the budget (0.08 s)")
    p.add_argument("--image", help="a face photo (default: scikit-image's astronaut)")
    p.add_argument("--capture", help="a capture folder: its landmark detector crop (18 MP scale) is timed")
    p.add_argument("--repeat", type=int, default=30)
    p.add_argument("--warmup", type=int, default=3)
    common(p)
    p.set_defaults(func=cmd_bench_texture)

    p = subparsers.add_parser("eval-texture", help="landmarks on produced textures vs p_ref on real photos")
    p.add_argument("faces", nargs="*", help="face photos, folders of them (e.g. ../shared/data/faces_london), "
                   "capture folders or folders of captures (avatarbooth synth --faces ...)")
    p.add_argument("--no-astronaut", action="store_true", help="skip scikit-image's astronaut")
    p.add_argument("--exact", action="store_true", help="also measure grid vs exact per-pixel MLS (seconds per image)")
    p.add_argument("--preview", metavar="DIR", help="write before/after pictures here (photo | texture | "
                   "landmarks; eyes before/after inpainting; the texture on the rig's head)")
    p.add_argument("--limit", type=int, default=0, help="at most this many images")
    common(p)
    p.set_defaults(func=cmd_eval_texture)
