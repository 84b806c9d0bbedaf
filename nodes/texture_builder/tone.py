"""Making the photo's face sit on the avatar (the Fig. 16 extension, §7): the face fades into the
subject's skin tone over a band inside the mask (its low frequencies move to the tone, its
detail stays), I_ref's skin takes the tone, and the inner mouth of a smiling or
open-mouthed photo is painted with lip colour (the avatar's neutral mouth is closed)."""
from __future__ import annotations

import numpy as np

#: width of the band inside the face mask over which the face's colour fades into the skin tone,
#: as a fraction of the texture side (0.08 lowered the London renders' seam, ΔE00 3.42 -> 3.08,
#: but brought I_ref's painted shading back into the de-lit face: docs/LIKENESS.md)
FADE_FRACTION = 0.05
#: inner-lip gap over mouth width above which the photo's mouth counts as open (closed ≈ 0–0.05)
MOUTH_OPEN_RATIO = 0.06
#: the mouth corners this far (fraction of the mouth width) above the lips' centre line: a smile
SMILE_RATIO = 0.08


def feathered_face_weight(mask: np.ndarray, band_px: float) -> np.ndarray:
    """The compositing weight of Eq. 1 with a feathered edge: ``mask`` (S, S) in [0, 1] times a
    smoothstep of the distance (px) inside ``mask > 0.5`` over ``band_px``, so the face fades into
    the (skin-toned) I_ref before the mask ends. Returns (S, S) float32."""
    import cv2

    inside = (mask > 0.5).astype(np.uint8)
    d = cv2.distanceTransform(inside, cv2.DIST_L2, 5)
    t = np.clip(d / max(band_px, 1e-6), 0.0, 1.0)
    return (mask * (t * t * (3.0 - 2.0 * t))).astype(np.float32)


def edge_ramp(mask: np.ndarray, band_px: float) -> np.ndarray:
    """(S, S) float32 in [0, 1]: 1 − smoothstep(distance inside ``mask > 0.5`` / ``band_px``) —
    1 at the mask's edge and beyond, 0 deeper than the band."""
    import cv2

    d = cv2.distanceTransform((mask > 0.5).astype(np.uint8), cv2.DIST_L2, 5)
    t = np.clip(d / max(band_px, 1e-6), 0.0, 1.0)
    return (1.0 - t * t * (3.0 - 2.0 * t)).astype(np.float32)


def low_resolution(image: np.ndarray, scale: int = 8) -> np.ndarray:
    """``image`` (h, w[, c]) reduced to (h // scale, w // scale) by area averaging, float32 — the
    resolution :func:`low_frequencies` works at."""
    import cv2

    h, w = image.shape[:2]
    return cv2.resize(np.asarray(image, np.float32), (max(1, w // scale), max(1, h // scale)),
                      interpolation=cv2.INTER_AREA)


def low_frequencies(image: np.ndarray, scale: int = 8, sigma: float = 2.0) -> np.ndarray:
    """(h // scale, w // scale, 3) float32: ``image`` (h, w, 3) at 1/``scale`` resolution blurred
    by a Gaussian of σ = ``sigma`` px there (σ ≈ 16 px at full resolution for the defaults)."""
    import cv2

    h, w = image.shape[:2]
    small = cv2.resize(image, (max(1, w // scale), max(1, h // scale)), interpolation=cv2.INTER_AREA)
    return cv2.GaussianBlur(small.astype(np.float32), (0, 0), sigma)


def fade_to_tone(warped_box: np.ndarray, ramp_small: np.ndarray, target_low: np.ndarray) -> np.ndarray:
    """The face fades into the skin beside it near the mask's edge, its detail kept: the low
    frequencies L of the warped face (:func:`low_frequencies`) move toward ``target_low`` (the low
    frequencies of the toned I_ref, same shape) by ``ramp_small`` (h', w') in [0, 1] (the band
    at low resolution): I' = I + up(ramp · (T − L)). warped_box (h, w, 3) uint8 BGR. Returns
    (h, w, 3) uint8."""
    import cv2

    h, w = warped_box.shape[:2]
    shift = (np.asarray(target_low, np.float32) - low_frequencies(warped_box)) * ramp_small[..., None]
    up = cv2.resize(shift, (w, h), interpolation=cv2.INTER_LINEAR)
    return np.clip(cv2.add(warped_box.astype(np.float32), up), 0, 255).astype(np.uint8)


def mouth_needs_fill(points: np.ndarray) -> bool:
    """True when the photo's mouth (68 landmarks, (68, 2) px, image y down) is open or smiling:
    the inner-lip gap over the mouth width above MOUTH_OPEN_RATIO, or both corners (48, 54) raised
    above the lips' centre (51, 57) by SMILE_RATIO of the width."""
    p = np.asarray(points, np.float64)
    width = float(np.linalg.norm(p[48] - p[54]))
    gap = float(np.mean([np.linalg.norm(p[a] - p[b]) for a, b in ((61, 67), (62, 66), (63, 65))]))
    centre_y = 0.5 * (p[51, 1] + p[57, 1])
    raised = min(centre_y - p[48, 1], centre_y - p[54, 1]) / width
    return gap / width > MOUTH_OPEN_RATIO or raised > SMILE_RATIO


def inner_mouth_mask(p_ref: np.ndarray, size: int, grow: float = 1.6, feather_px: float = 1.5) -> np.ndarray:
    """The inner mouth of the layout: the inner-lip polygon (landmarks 60–67 of p_ref) grown
    ``grow`` times vertically about its centre line, feathered. Returns (size, size) float32."""
    import cv2

    poly = np.asarray(p_ref, np.float64)[60:68].copy()
    c = poly.mean(0)
    poly[:, 1] = c[1] + grow * (poly[:, 1] - c[1]) + np.sign(poly[:, 1] - c[1]) * 1.5
    m = np.zeros((size, size), np.float32)
    cv2.fillPoly(m, [np.round(poly * 16).astype(np.int32)], 1.0, cv2.LINE_AA, shift=4)
    return cv2.GaussianBlur(m, (0, 0), feather_px) if feather_px > 0 else m


def lip_mask(p_ref: np.ndarray, size: int) -> np.ndarray:
    """(size, size) bool: the lips of the layout (outer lip 48–59 minus the grown inner mouth)."""
    import cv2

    m = np.zeros((size, size), np.uint8)
    cv2.fillPoly(m, [np.round(np.asarray(p_ref, np.float64)[48:60] * 16).astype(np.int32)], 1, cv2.LINE_8, shift=4)
    return (m > 0) & (inner_mouth_mask(p_ref, size, feather_px=0) < 0.5)


def mouth_region(p_ref: np.ndarray, size: int) -> tuple[tuple[int, int, int, int], np.ndarray, np.ndarray]:
    """The layout's mouth, once per rig: its box (x0, y0, x1, y1) round the lips, and inside it
    the inner-mouth weight (h, w) float32 (:func:`inner_mouth_mask`) and the lips (h, w) bool
    (:func:`lip_mask`)."""
    inner = inner_mouth_mask(p_ref, size)
    lips = lip_mask(p_ref, size)
    ys, xs = np.nonzero((inner > 1e-3) | lips)
    x0, y0, x1, y1 = int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1
    return (x0, y0, x1, y1), np.ascontiguousarray(inner[y0:y1, x0:x1]), np.ascontiguousarray(lips[y0:y1, x0:x1])


def fill_inner_mouth(image: np.ndarray, box, inner: np.ndarray, lips: np.ndarray) -> np.ndarray:
    """Paint the inner mouth of ``image`` (S, S, 3) uint8 BGR — the weight ``inner`` (h, w) inside
    ``box`` (see :func:`mouth_region`) — with the lips' colour (median of the darker 70 % of the
    ``lips`` pixels, which drops teeth and highlights). In place; returns ``image``."""
    x0, y0, x1, y1 = box
    part = image[y0:y1, x0:x1]
    px = part[lips].astype(np.float64)
    if len(px) < 8:
        return image
    lum = px @ np.array([0.114, 0.587, 0.299])
    colour = np.median(px[lum <= np.percentile(lum, 70)], axis=0)
    w = inner[..., None]
    part[:] = np.clip(np.round(part.astype(np.float32) * (1.0 - w) + colour[None, None, :] * w), 0, 255).astype(np.uint8)
    return image


def body_skin_mask(body_bgr: np.ndarray, skin_bgr, tolerance: float = 40.0) -> np.ndarray:
    """(H, W) bool: where the template body texture (H, W, 3) BGR shows skin (neck, ears, back of
    the head; every channel within ``tolerance`` DN of the texture's skin colour ``skin_bgr``)."""
    return np.abs(body_bgr.astype(np.float32) - np.asarray(skin_bgr, np.float32)).max(-1) <= tolerance


def tone_body_texture(body_bgr: np.ndarray, skin: np.ndarray, skin_colour, tone_bgr) -> np.ndarray:
    """The body texture with its skin (``skin`` (H, W) uint8, 1 = skin, see :func:`body_skin_mask`)
    brought to the subject's skin tone: each skin pixel scaled per channel by tone / the skin's
    colour ``skin_colour`` (3,) BGR, so the texture's own shading stays (Fig. 16: every visible
    skin area gets the face's tone). Returns a new (H, W, 3) uint8 image."""
    import cv2

    gain = np.clip(np.asarray(tone_bgr, np.float64) / np.maximum(np.asarray(skin_colour, np.float64), 1.0), 0.25, 4.0)
    lut = np.clip(np.round(np.arange(256.0)[:, None] * gain[None, :]), 0, 255).astype(np.uint8).reshape(1, 256, 3)
    out = body_bgr.copy()
    cv2.copyTo(cv2.LUT(body_bgr, lut), skin, out)
    return out
