"""Skin tone (the Fig. 16 extension beyond the paper's Eq. 1): where it is sampled, its robust
estimate, and how skin-like each pixel of I_ref is."""
from __future__ import annotations

import numpy as np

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


#: the hairline band: how deep inside the face mask's edge (fraction of the texture side)
HAIRLINE_BAND = 0.10


def hairline_band(mask: np.ndarray, p_ref: np.ndarray, size: int, band: float = HAIRLINE_BAND) -> np.ndarray:
    """(size, size) float32 in [0, 1]: where the photo's hair may lie inside the face mask — a band
    ``band`` · size deep along the mask's edge, above the lower lip's bottom (landmark 57: the
    hairline, temples and sideburns, and the dark silhouette edge the photo shows at the cheeks'
    sides; a beard on the chin below is the subject's), off the brows and eyes (landmarks 17–26,
    36–47, grown by 4 % of the side) and feathered; and the whole forehead down to 4 % of the side
    above the brows (a fringe reaches deeper than the band, and where the avatar's fringe is cut
    clear of the brows the photo's painted one showed as a dark notch; docs/LIKENESS.md). The
    texture stage takes skin for the dark, not-skin texels there. Cut at the nose's tip (landmark 30), the cheeks' lower sides kept the
    dark line; on the 20 London captures the cut at 57 took the seam 3.14 → 2.98 and the shape
    NME 0.0535 → 0.0526, the distance 0.558 → 0.557 (at the chin, 8: distance 0.560)."""
    import cv2

    from .tone import edge_ramp

    p = np.asarray(p_ref, np.float64)
    w = edge_ramp(mask, band * size)
    w[int(round(p[57, 1])):] = 0.0
    # the forehead above the brows too: a fringe reaches further down than the band is deep
    top = int(round(float(p[17:27, 1].min()) - 0.04 * size))
    w[:max(0, top)] = np.maximum(w[:max(0, top)], (mask[:max(0, top)] > 0.5).astype(np.float32))
    keep = np.zeros((size, size), np.uint8)
    for idx in (range(17, 22), range(22, 27), range(36, 42), range(42, 48)):
        cv2.fillConvexPoly(keep, np.round(cv2.convexHull(p[list(idx)].astype(np.float32))).astype(np.int32), 1)
    grow = max(1, int(round(0.04 * size)))
    keep = cv2.dilate(keep, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * grow + 1, 2 * grow + 1)))
    w = w * (1.0 - keep.astype(np.float32))
    return cv2.GaussianBlur(w.astype(np.float32), (0, 0), 4.0)


def hair_in_band(image_bgr: np.ndarray, band: np.ndarray, tone_bgr: np.ndarray, darker: float = 0.85) -> np.ndarray:
    """(h, w) float32 in [0, 1]: how much of each texel of ``image_bgr`` (h, w, 3) uint8 in the
    hairline ``band`` (h, w) is the photo's hair, not skin — not skin-like
    (:func:`skin_likeness` of the subject's ``tone_bgr``) and darker than ``darker`` × the tone's
    luma (hair left in the texture where the avatar's hair cards do not reach drew dark smudges
    at the temples and along the forehead's top)."""
    import cv2

    h, w = image_bgr.shape[:2]
    k = 4           # read at a quarter of the resolution: the smudges are broad, and it is 16× cheaper
    small = cv2.resize(image_bgr, (max(1, w // k), max(1, h // k)), interpolation=cv2.INTER_AREA)
    band_small = cv2.resize(np.asarray(band, np.float32), (small.shape[1], small.shape[0]), interpolation=cv2.INTER_AREA)
    lum_w = np.array([0.114, 0.587, 0.299], np.float32)
    lum = small.astype(np.float32) @ lum_w
    tone_lum = float(np.asarray(tone_bgr, np.float32) @ lum_w)
    dark = np.clip((darker * tone_lum - lum) / max(0.1 * tone_lum, 1.0) + 0.5, 0.0, 1.0)
    hair = band_small * (1.0 - skin_likeness(small, tone_bgr)) * dark
    hair = cv2.GaussianBlur(hair.astype(np.float32), (0, 0), 0.75)
    return np.clip(cv2.resize(hair, (w, h), interpolation=cv2.INTER_LINEAR), 0.0, 1.0)
