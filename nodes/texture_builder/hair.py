"""The subject's hair, eyebrows and irises as the face photo shows them (for the bare head's hair,
paper §7: without the helmet the avatar's scalp needs the subject's hair).

:func:`measure_hair` is a pure function of the best camera's face crop and its 68 landmarks
(and the pupils, when the iris model found them). It labels the crop's pixels as skin (close to
the colour of the cheeks), background (close to the colour of the crop's upper border, the booth's
backdrop) or hair (neither), then reads the hair in four regions set by the face's size — W the
jaw width (landmarks 0–16), H the brow-to-chin height:

- scalp: above the brows over the face's width — hair or skin there tells *bald* from the rest;
- top: how far the head's silhouette reaches above the brows, and how wide it is at the temples
  — a large one is *volume*;
- sides: beside the cheeks, outside the jaw line, from the eyes to the chin — *medium*;
- below: beside the neck, from the chin down — *long* (a ponytail or braid over a shoulder
  counts, one side suffices).

Hair tied back tight to the head has the silhouette of *short* hair from the front: that is its
class here (the exporter draws it as a tied-back style for a female subject).

Colours are sRGB 0–255 medians: the hair over its labelled pixels, the eyebrows over the darker
half of the brow region (landmarks 17–26), the iris over an annulus around each pupil inside the
eye outline, without the pupil, the lids and the specular highlight.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

HAIR_CLASSES = ("bald", "short", "medium", "long", "volume")
#: the longer side of the crop as measured (pixels)
MEASURE_PX = 256
#: Lab distance (OpenCV 8-bit Lab, lightness weighted half) beyond which a pixel is not skin /
#: not background, in units of that model's robust spread (floored)
SKIN_K, BACKGROUND_K = 3.0, 4.0
#: the crown is hair, not a bald scalp, when it is less red than the face's skin by this much
#: (OpenCV Lab a, ≈ CIE a*; skin owes its redness to blood, hair of any colour has less) or darker
#: by this much (OpenCV L, 255 = L* 100); hair pixels lie within HAIR_K of the hair's own spread
CROWN_MIN_LESS_RED, CROWN_MIN_DARKER = 4.0, 25.0
HAIR_K = 3.0
SKIN_SPREAD_MIN, BACKGROUND_SPREAD_MIN = 6.0, 4.0
#: class thresholds (fractions of a region's pixels; extents in units of W and H)
BALD_MAX_HAIR = 0.35
LONG_MIN_HAIR = 0.30
MEDIUM_MIN_HAIR = 0.15
VOLUME_MIN_SIDES = 0.60
VOLUME_MIN_WIDTH_W = 1.55
VOLUME_MIN_TOP_H = 0.95


@dataclass
class HairMeasurement:
    """What :func:`measure_hair` found. Colours are sRGB (R, G, B) 0–255 or None."""

    hair_class: str
    hair_rgb: tuple | None
    eyebrow_rgb: tuple | None
    iris_rgb: tuple | None
    scores: dict = field(default_factory=dict)


def _lab(bgr: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.cvtColor(np.ascontiguousarray(bgr, np.uint8), cv2.COLOR_BGR2LAB).astype(np.float32)


def _poly_mask(shape, pts) -> np.ndarray:
    import cv2

    m = np.zeros(shape[:2], np.uint8)
    cv2.fillPoly(m, [np.round(np.asarray(pts)).astype(np.int32)], 1)
    return m.astype(bool)


def _model(lab_pixels: np.ndarray, spread_min: float) -> tuple[np.ndarray, float]:
    """(median Lab (3,), robust spread): the median and 1.4826 × the median absolute distance."""
    lab_pixels = lab_pixels[:: max(1, len(lab_pixels) // 4000)]    # a subsample is plenty
    med = np.median(lab_pixels, axis=0)
    d = _dist(lab_pixels, med)
    return med, max(spread_min, 1.4826 * float(np.median(d)))


def _dist(lab: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Lab distance with lightness counted half (shading changes L more than the colour)."""
    d = lab - ref
    return np.sqrt(0.25 * d[..., 0] ** 2 + d[..., 1] ** 2 + d[..., 2] ** 2)


def _rgb(bgr_pixels: np.ndarray) -> tuple | None:
    if len(bgr_pixels) < 8:
        return None
    b, g, r = np.median(bgr_pixels.reshape(-1, 3), axis=0)
    return (int(round(r)), int(round(g)), int(round(b)))


def backdrop_mask(lab: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, list]:
    """(h, w) bool: the backdrop — pixels near one of three colour clusters of the crop's upper
    border (its top rows and its sides down to the chin: the booth's backdrop around the head,
    vignetting and shadows included); clusters with under 15 % of the border (hair touching
    it) are not backdrop. Returns (mask, cluster Lab medians)."""
    import cv2

    h, w = lab.shape[:2]
    band = max(2, int(0.03 * min(h, w)))
    y_stop = int(np.clip(p[8, 1], band + 1, h))
    border = np.concatenate([lab[:band, :].reshape(-1, 3), lab[:y_stop, :band].reshape(-1, 3),
                             lab[:y_stop, w - band:].reshape(-1, 3)])
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 20, 0.5)
    sample = np.ascontiguousarray(border[:: max(1, len(border) // 4000)], np.float32)
    _, lbl, _ = cv2.kmeans(sample, 3, None, crit, 2, cv2.KMEANS_PP_CENTERS)
    bg = np.zeros((h, w), bool)
    centres = []
    for c in range(3):
        members = sample[lbl.ravel() == c]
        if len(members) < 0.15 * len(sample):
            continue
        ref, spread = _model(members, BACKGROUND_SPREAD_MIN)
        centres.append(ref.tolist())
        bg |= _dist(lab, ref) < BACKGROUND_K * spread
    k = np.ones((5, 5), np.uint8)
    bg = cv2.morphologyEx(cv2.morphologyEx(bg.astype(np.uint8), cv2.MORPH_OPEN, k), cv2.MORPH_CLOSE, k)
    return bg.astype(bool), centres


def skin_model(lab: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, float]:
    """(median Lab, spread) of the face's skin: inside the jaw and brow outline, without eyes,
    brows and mouth."""
    face = _poly_mask(lab.shape, np.concatenate([p[0:17], p[26:16:-1]]))
    for poly in (p[36:42], p[42:48], p[48:60], p[17:22], p[22:27]):
        c = poly.mean(0)
        face &= ~_poly_mask(lab.shape, c + 1.6 * (poly - c))
    if face.sum() < 50:
        raise ValueError("the face region of the crop is too small to measure the hair")
    return _model(lab[face], SKIN_SPREAD_MIN)


def silhouette_top(fg: np.ndarray, p: np.ndarray) -> float:
    """Row of the head's top above the brows: over the middle of the face (±0.3 W), the highest
    row that is more than half foreground and joined to the brows by such rows with gaps of
    under 0.15 H (a pale forehead's highlight can read as backdrop)."""
    W = float(np.linalg.norm(p[16] - p[0]))
    H = max(1.0, float(p[8, 1] - p[17:27, 1].min()))
    cx = 0.5 * float(p[0, 0] + p[16, 0])
    x0, x1 = int(max(0, cx - 0.3 * W)), int(min(fg.shape[1], cx + 0.3 * W))
    by = int(np.clip(p[17:27, 1].min(), 1, fg.shape[0]))
    if x1 <= x0:
        return float(by)
    filled = np.flatnonzero(fg[:by, x0:x1].mean(1) > 0.5)[::-1]     # from the brows upwards
    top, last = by, by
    for y in filled:
        if last - y > 0.15 * H:
            break
        top = last = y
    return float(top)


def hair_labels(bgr: np.ndarray, p: np.ndarray, lab: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, dict]:
    """(hair (h, w) bool, foreground (h, w) bool — not backdrop —, models) of a face crop.

    The crown (the upper quarter of the head between its silhouette's top and the brows) gives
    the hair's colour model unless it is the skin's colour (a bald head: no hair at all);
    hair is then foreground nearer the hair model than the skin model, within its spread.
    `lab`: the crop in OpenCV Lab (float32) when already converted."""
    lab = _lab(bgr) if lab is None else lab
    bg, centres = backdrop_mask(lab, p)
    skin, s_spread = skin_model(lab, p)
    # a pale forehead can be as near the backdrop as the skin: it is foreground when it is
    # within the skin's spread and nearer the skin than the backdrop's clusters
    d_s = _dist(lab, skin)
    d_bg = np.min([_dist(lab, np.asarray(c, np.float32)) for c in centres], axis=0) if centres else np.inf
    fg = ~bg | ((d_s < SKIN_K * s_spread) & (d_s < d_bg))
    W = float(np.linalg.norm(p[16] - p[0]))
    cx = 0.5 * float(p[0, 0] + p[16, 0])
    brow_y = float(p[17:27, 1].min())
    top_y = silhouette_top(fg, p)
    crown = np.zeros_like(fg)
    crown[int(top_y):int(max(top_y + 2, top_y + 0.25 * (brow_y - top_y))),
          int(max(0, cx - 0.3 * W)):int(cx + 0.3 * W)] = True
    crown &= fg
    models = {"skin_lab": skin.tolist(), "skin_spread": round(s_spread, 2), "background_lab": centres,
              "top_y": top_y}
    if crown.sum() < 20:
        return np.zeros_like(fg), fg, {**models, "crown_skin_distance": 0.0}
    ref, h_spread = _model(lab[crown], 6.0)
    d_light, d_red = float(ref[0] - skin[0]), float(ref[1] - skin[1])
    models.update(crown_lab=[round(float(x), 1) for x in ref], hair_lab=ref.tolist(), hair_spread=round(h_spread, 2),
                  crown_minus_skin=[round(d_light, 1), round(d_red, 1)])
    if d_red > -CROWN_MIN_LESS_RED and d_light > -CROWN_MIN_DARKER:
        return np.zeros_like(fg), fg, models          # the crown is skin: bald
    d_h = _dist(lab, ref)
    hair = fg & (d_h < d_s) & (d_h < HAIR_K * h_spread)
    import cv2

    hair = cv2.morphologyEx(hair.astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8)).astype(bool)
    return hair, fg, models


def _frac(mask: np.ndarray, x0, x1, y0, y1) -> float:
    """Fraction of `mask` set in the box [x0, x1) × [y0, y1) (clipped to the image)."""
    h, w = mask.shape
    x0, x1 = int(max(0, round(x0))), int(min(w, round(x1)))
    y0, y1 = int(max(0, round(y0))), int(min(h, round(y1)))
    if x1 <= x0 or y1 <= y0:
        return 0.0
    return float(mask[y0:y1, x0:x1].mean())


def classify_hair(hair: np.ndarray, fg: np.ndarray, p: np.ndarray) -> tuple[str, dict]:
    """The hair class from the labelled crop and the 68 points; returns (class, region scores)."""
    like = hair
    W = float(np.linalg.norm(p[16] - p[0]))
    brow_y = float(p[17:27, 1].min())
    chin_y = float(p[8, 1])
    H = max(1.0, chin_y - brow_y)
    cx = 0.5 * float(p[0, 0] + p[16, 0])
    eye_y = float(p[36:48, 1].mean())
    left_x, right_x = float(p[0:5, 0].min()), float(p[12:17, 0].max())
    top_y = silhouette_top(fg, p)
    sc = (cx - 0.3 * W, cx + 0.3 * W, top_y, top_y + 0.4 * (brow_y - top_y))
    s = {
        "scalp": _frac(hair, *sc) / max(1e-6, _frac(fg, *sc)),
        "sides": max(_frac(like, left_x - 0.30 * W, left_x - 0.04 * W, eye_y, chin_y - 0.1 * H),
                     _frac(like, right_x + 0.04 * W, right_x + 0.30 * W, eye_y, chin_y - 0.1 * H)),
        "below": max(_frac(like, cx - 0.80 * W, cx - 0.42 * W, chin_y + 0.05 * H, chin_y + 0.45 * H),
                     _frac(like, cx + 0.42 * W, cx + 0.80 * W, chin_y + 0.05 * H, chin_y + 0.45 * H)),
        "top_h": (brow_y - top_y) / H,
    }
    # the hair's width halfway up the scalp band
    y_t = int(np.clip(top_y + 0.3 * (brow_y - top_y), 0, hair.shape[0] - 1))
    band = hair[max(0, y_t - 3):y_t + 4].mean(0) > 0.5
    xs = np.flatnonzero(band)
    s["width_w"] = (float(xs.max() - xs.min()) / W) if len(xs) > 1 else 0.0
    s = {k: round(float(v), 3) for k, v in s.items()}
    if s["scalp"] < BALD_MAX_HAIR:
        cls = "bald"
    elif (s["width_w"] >= VOLUME_MIN_WIDTH_W or s["top_h"] >= VOLUME_MIN_TOP_H
          or s["sides"] >= VOLUME_MIN_SIDES):
        cls = "volume"
    elif s["below"] >= LONG_MIN_HAIR:
        cls = "long"
    elif s["sides"] >= MEDIUM_MIN_HAIR:
        cls = "medium"
    else:
        cls = "short"
    return cls, s


def eyebrow_rgb(bgr: np.ndarray, p: np.ndarray, lab: np.ndarray | None = None) -> tuple | None:
    """Median colour of the darker half of the brow regions (landmarks 17–21, 22–26, widened)."""
    lab = _lab(bgr) if lab is None else lab
    px = []
    for poly in (p[17:22], p[22:27]):
        thick = 0.12 * float(np.linalg.norm(poly[-1] - poly[0]))
        m = _poly_mask(bgr.shape, np.concatenate([poly + [0, -thick], poly[::-1] + [0, thick]]))
        if m.any():
            L = lab[m][:, 0]
            px.append(bgr[m][L <= np.median(L)])
    return _rgb(np.concatenate(px)) if px else None


def iris_rgb(bgr: np.ndarray, p: np.ndarray, pupils: np.ndarray | None = None) -> tuple | None:
    """Median iris colour of both eyes: an annulus of 0.45–0.95 × the iris radius (0.21 × the eye
    width, the iris ≈ 11.7 mm of a ≈ 28 mm eye) around each pupil (the iris model's, else the
    eye outline's centre), inside the eye outline, without highlights (the brightest 10 %)."""
    h, w = bgr.shape[:2]
    px = []
    for k, eye in enumerate((p[36:42], p[42:48])):
        c = np.asarray(pupils[k], float) if pupils is not None else eye.mean(0)
        r = 0.21 * float(np.linalg.norm(eye[3] - eye[0]))
        if r < 2 or not np.all(np.isfinite(c)):
            continue
        x0, y0 = int(max(0, c[0] - r - 1)), int(max(0, c[1] - r - 1))
        x1, y1 = int(min(w, c[0] + r + 2)), int(min(h, c[1] + r + 2))
        if x1 <= x0 or y1 <= y0:
            continue
        yy, xx = np.mgrid[y0:y1, x0:x1]
        d = np.hypot(xx - c[0], yy - c[1])
        m = (d > 0.45 * r) & (d < 0.95 * r) & _poly_mask((y1 - y0, x1 - x0), eye - [x0, y0])
        if m.sum() < 6:
            continue
        win = bgr[y0:y1, x0:x1][m]
        lum = win.astype(np.float32).mean(1)
        px.append(win[lum <= np.percentile(lum, 90)])
    return _rgb(np.concatenate(px)) if px else None


def measure_hair(bgr: np.ndarray, points: np.ndarray, pupils: np.ndarray | None = None) -> HairMeasurement:
    """Hair class and colour, eyebrow colour and iris colour of a face crop.

    bgr: (h, w, 3) uint8 crop with the hair around the face (the landmark stage's crop: 0.6 of
    the face box at the sides, 1.0 above); points: (68, 2) iBUG landmarks in crop pixels;
    pupils: (2, 2) [subject's right, left] in crop pixels or None. Raises ValueError for a crop
    too small to measure."""
    import cv2

    full = np.asarray(bgr)
    p_full = np.asarray(points, np.float64).reshape(68, 2)
    if full.ndim != 3 or full.shape[2] != 3 or min(full.shape[:2]) < 32:
        raise ValueError(f"the face crop is {full.shape}; expected (h, w, 3) of at least 32 px")
    # the regions and colours need no detail: measured on the crop reduced to MEASURE_PX (the
    # irises on the full crop, in windows round the eyes)
    f = min(1.0, MEASURE_PX / max(full.shape[:2]))
    bgr = cv2.resize(full, None, fx=f, fy=f, interpolation=cv2.INTER_AREA) if f < 1.0 else full
    p = p_full * f
    lab = _lab(bgr)
    hair, fg, models = hair_labels(bgr, p, lab)
    cls, scores = classify_hair(hair, fg, p)
    W = float(np.linalg.norm(p[16] - p[0]))
    brow_y, chin_y = float(p[17:27, 1].min()), float(p[8, 1])
    # the hair's colour: labelled hair above the chin within 0.9 W of the face centre
    cx = 0.5 * float(p[0, 0] + p[16, 0])
    region = np.zeros_like(hair)
    y1 = int(max(0, brow_y if cls != "long" else chin_y))
    region[:y1, int(max(0, cx - 0.9 * W)):int(cx + 0.9 * W)] = True
    colour = _rgb(bgr[hair & region]) if cls != "bald" else None
    scores = {**scores, "hair_pixels": int((hair & region).sum())}
    return HairMeasurement(cls, colour, eyebrow_rgb(bgr, p, lab), iris_rgb(full, p_full, pupils), {**scores, **{
        "skin_lab": [round(x, 1) for x in models["skin_lab"]],
        "background_lab": [[round(x, 1) for x in c] for c in models["background_lab"]],
        "crown_minus_skin": models.get("crown_minus_skin"), "crown_lab": models.get("crown_lab")}})


#: FaceTexture's hair fields when nothing was measured (the exporter then uses its defaults)
NO_HAIR = {"hair_class": "", "hair_rgb": [], "eyebrow_rgb": [], "iris_rgb": []}


def photo_hair(lm, timings: dict | None = None) -> dict:
    """FaceTexture's hair fields from a FaceLandmarks message (its crop, crop points and the best
    camera's pupils): {"hair_class", "hair_rgb", "eyebrow_rgb", "iris_rgb"}; empty values when
    the crop cannot be measured (the exporter then uses its defaults)."""
    import time

    t0 = time.perf_counter()
    pupils = None
    if getattr(lm, "pupils", None) is not None:
        pts = (lm.pupils.points_2d or {}).get(str(lm.best_camera))
        if pts is not None and len(pts) == 2:
            pupils = lm.photo_to_crop(pts)
    try:
        m = measure_hair(np.asarray(lm.crop), np.asarray(lm.crop_points), pupils)
    except ValueError:
        return dict(NO_HAIR)
    finally:
        if timings is not None:
            timings["hair"] = (time.perf_counter() - t0) * 1e3
    return {"hair_class": m.hair_class, "hair_rgb": [float(x) for x in m.hair_rgb or []],
            "eyebrow_rgb": [float(x) for x in m.eyebrow_rgb or []],
            "iris_rgb": [float(x) for x in m.iris_rgb or []]}
