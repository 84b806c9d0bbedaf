"""Glasses and a beard painted onto a synthetic subject's face texture, hard views for the
landmark detector with exact truth (the 68 landmark vertices do not move).

Both are drawn in the face texture's layout (1024² px, the rig's 68 reference points
``rig.p_ref`` place them), so the renderer shades them with the skin and they follow the head's
pose and the face weights. A painted frame has no depth: seen from the DSLRs, 1–4° off the
face's axis, a real frame 12 mm in front of the eye would shift by under 1 mm against the
skin, which the detector does not notice. The eyeballs sample the face texture too, so a tinted
lens tints the eye behind it as a real lens does.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: frame colours (BGR): black acetate, dark tortoiseshell, gunmetal
FRAME_COLOURS = ((28, 28, 30), (30, 52, 84), (88, 84, 80))


@dataclass(frozen=True)
class Glasses:
    """One pair of painted glasses, in units of the eye's width (outer to inner corner)."""

    colour_bgr: tuple[int, int, int]
    half_width: float       # lens half width
    half_height: float      # lens half height
    drop: float             # lens centre below the eye's centre
    rim: float              # frame thickness
    tint: float             # lens transmission (1 = clear)

    def to_json(self) -> dict:
        return {"colour_bgr": list(self.colour_bgr), "half_width": round(self.half_width, 3),
                "half_height": round(self.half_height, 3), "drop": round(self.drop, 3),
                "rim": round(self.rim, 3), "tint": round(self.tint, 3)}


def draw_glasses(rng: np.random.Generator) -> Glasses:
    """A random frame: full-rim, 44–52 mm wide lenses on a 30 mm eye, 30–40 mm tall."""
    return Glasses(colour_bgr=FRAME_COLOURS[int(rng.integers(len(FRAME_COLOURS)))],
                   half_width=float(rng.uniform(0.78, 0.88)), half_height=float(rng.uniform(0.50, 0.66)),
                   drop=float(rng.uniform(0.05, 0.18)), rim=float(rng.uniform(0.06, 0.11)),
                   tint=float(rng.uniform(0.85, 0.97)))


def _lens_mask(shape: tuple[int, int], centre: np.ndarray, a: float, b: float, n: float = 4.0) -> np.ndarray:
    """(H, W) bool superellipse |x/a|^n + |y/b|^n ≤ 1 (a rounded rectangle for n = 4)."""
    yy, xx = np.mgrid[0:shape[0], 0:shape[1]].astype(np.float32)
    return (np.abs((xx - centre[0]) / a) ** n + np.abs((yy - centre[1]) / b) ** n) <= 1.0


def paint_glasses(face_tex: np.ndarray, p_ref: np.ndarray, glasses: Glasses) -> np.ndarray:
    """Face texture (S, S, 3) uint8 BGR with the glasses painted on; ``p_ref`` (68, 2) layout px.

    Per eye a full-rim lens round its six landmarks, a bridge over the nose at the top third of
    the lenses and a temple arm from each lens's outer edge back to the jaw's top contour point.
    """
    import cv2

    tex = face_tex.astype(np.float32)
    p = np.asarray(p_ref, np.float64)
    s = face_tex.shape[:2]
    frame = np.zeros(s, np.uint8)
    lenses = np.zeros(s, bool)
    tops = []
    for eye, outer in ((slice(36, 42), 0), (slice(42, 48), 16)):
        pts = p[eye]
        w = float(np.linalg.norm(pts[3] - pts[0]))
        c = pts.mean(axis=0) + np.array([0.0, glasses.drop * w])
        a, b = glasses.half_width * w, glasses.half_height * w
        rim = max(2.0, glasses.rim * w)
        outer_ring = _lens_mask(s, c, a + rim / 2, b + rim / 2)
        inner_ring = _lens_mask(s, c, a - rim / 2, b - rim / 2)
        frame |= (outer_ring & ~inner_ring).astype(np.uint8)
        lenses |= inner_ring
        side = np.sign(p[outer][0] - c[0])
        arm_start = c + np.array([side * a, -0.45 * b])
        arm_end = np.array([p[outer][0], arm_start[1] - 0.05 * w])
        cv2.line(frame, tuple(np.round(arm_start).astype(int)), tuple(np.round(arm_end).astype(int)), 1,
                 int(round(rim * 0.8)), cv2.LINE_AA)
        tops.append((c, a, b, rim))
    (cr, ar, br, rim), (cl, al, _, _) = tops
    y = 0.5 * (cr[1] + cl[1]) - 0.45 * br
    cv2.line(frame, (int(round(cr[0] + ar)), int(round(y))), (int(round(cl[0] - al)), int(round(y))), 1,
             int(round(rim * 0.8)), cv2.LINE_AA)
    tex[lenses] *= glasses.tint
    # a soft edge: the frame is an object in front of the skin, drawn antialiased
    alpha = cv2.GaussianBlur(frame.astype(np.float32), (0, 0), 0.8)[..., None]
    colour = np.asarray(glasses.colour_bgr, np.float32)
    tex = tex * (1 - alpha) + colour * alpha
    return np.clip(tex + 0.5, 0, 255).astype(np.uint8)


def beard_mask(shape: tuple[int, int], p_ref: np.ndarray) -> np.ndarray:
    """(H, W) float32 in [0, 1]: a full beard and moustache, the jaw from the cheek's contour
    point round the chin, up to the nose's base, the lips left bare; feathered toward the
    cheeks."""
    import cv2

    p = np.asarray(p_ref, np.float64)
    w = float(np.linalg.norm(p[39] - p[36]))
    down = np.array([0.0, 0.3 * w])
    # the cheek line runs from the jaw's contour point level with the nose down toward the nose base
    cheek_r = 0.55 * p[14] + 0.45 * p[35] + down
    cheek_l = 0.55 * p[2] + 0.45 * p[31] + down
    outline = np.concatenate([p[2:15], [cheek_r], p[[35, 33, 31]], [cheek_l]])
    m = np.zeros(shape, np.uint8)
    cv2.fillPoly(m, [np.round(outline).astype(np.int32)], 1)
    lips = np.zeros(shape, np.uint8)
    cv2.fillPoly(lips, [np.round(p[48:60]).astype(np.int32)], 1)
    lips = cv2.dilate(lips, np.ones((5, 5), np.uint8))
    m = (m & ~lips.astype(bool)).astype(np.float32)
    return cv2.GaussianBlur(m, (0, 0), 0.12 * w)


def paint_beard(face_tex: np.ndarray, p_ref: np.ndarray, colour_bgr, density: float,
                rng: np.random.Generator) -> np.ndarray:
    """Face texture (S, S, 3) uint8 BGR with a beard of ``density`` (0–1: stubble to full)
    painted on, in the hair's colour: short strands growing downward over :func:`beard_mask`."""
    import cv2

    s = face_tex.shape[:2]
    mask = beard_mask(s, p_ref)
    strands = np.zeros(s, np.float32)
    ys, xs = np.nonzero(mask > 0.2)
    n = int(len(xs) * 0.12 * density)
    w = float(np.linalg.norm(np.asarray(p_ref)[39] - np.asarray(p_ref)[36]))
    if n:
        pick = rng.integers(len(xs), size=n)
        length = rng.uniform(0.06, 0.18, n) * w
        angle = np.pi / 2 + rng.normal(0, 0.35, n)
        x0, y0 = xs[pick], ys[pick]
        x1 = np.round(x0 + np.cos(angle) * length).astype(int)
        y1 = np.round(y0 + np.sin(angle) * length).astype(int)
        shade = rng.uniform(0.6, 1.0, n)
        for k in range(n):
            cv2.line(strands, (int(x0[k]), int(y0[k])), (int(x1[k]), int(y1[k])), float(shade[k]), 1, cv2.LINE_AA)
    alpha = np.clip(strands * 0.8 + 0.5 * density, 0, 1) * mask * min(1.0, 0.35 + density)
    tex = face_tex.astype(np.float32)
    colour = np.asarray(colour_bgr, np.float32)
    tex = tex * (1 - alpha[..., None]) + colour * alpha[..., None]
    return np.clip(tex + 0.5, 0, 255).astype(np.uint8)


def brow_colour_bgr(face_tex: np.ndarray, p_ref: np.ndarray) -> tuple[int, int, int]:
    """The subject's hair colour as the brows show it: the darkest tenth of the face texture's
    pixels round the ten brow landmarks (BGR), so a painted beard matches the person (a brow's
    hairs are mixed with skin at this resolution: the darkest pixels are the hair)."""
    p = np.asarray(p_ref, np.float64)[17:27]
    w = float(np.linalg.norm(np.asarray(p_ref)[39] - np.asarray(p_ref)[36]))
    r = max(2, int(0.08 * w))
    samples = np.concatenate([face_tex[int(y) - r:int(y) + r + 1, int(x) - r:int(x) + r + 1].reshape(-1, 3)
                              for x, y in p])
    lum = samples.astype(np.float32) @ np.array([0.114, 0.587, 0.299], np.float32)
    dark = samples[lum <= np.percentile(lum, 10)]
    # the brows' darkest pixels still hold some skin: a beard's hair is denser and darker
    return tuple(int(v) for v in 0.8 * np.median(dark, axis=0))
