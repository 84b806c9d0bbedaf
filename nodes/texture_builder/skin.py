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
