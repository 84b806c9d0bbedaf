"""The closed mouth's lip seam, shut (paper §4.1: the neutral face is the closed mouth).

MakeHuman's base mesh leaves a slit between the upper and the lower lip, up to ~0.6 mm high over
half the mouth's width on the mid identity (0.8 mm on fitted faces): seen from the front the
teeth show through it as bright dashes along the closed lips. The lips' vertices near the seam
are drawn onto it: with the seam line y_s(x) through the inner-lip landmarks (60, 61/67, 62/66,
63/65, 64) of the avatar itself and dy = y − y_s(x), each lip vertex within ``band`` of it moves to

    dy' = dy · (|dy| / band)²,

monotonic in dy (nothing folds over) and the identity at the band's edge, so the slit's sides
(|dy| ≈ 0.3 mm) meet within a few µm while the lips' outer shape stays. The landmarks lie on the
upper lip's edge: the line is lowered to the slit's middle as measured on the mid identity
(:func:`slit_below_seam`, 0.15–0.6 mm, most near the corners). The vertices are chosen
once per rig (:func:`lip_seam_rows`, on the mid identity): skin of the head and of the body under
it, between the mouth corners, in front of the teeth. The expressions' morph targets are deltas,
so an open mouth opens from the closed one.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: how far from the seam (metres, vertically) the lips are drawn onto it
BAND_M = 0.0015


#: the front view's pixel pitch (metres) when the slit is looked for, and its bins across the mouth
PITCH_M = 1e-4
BINS = 24


@dataclass(frozen=True)
class LipSeam:
    """rows (k,): the lip vertices near the seam (rig rows); below (BINS,) m: how far the slit's
    middle lies below the landmarks' seam line, in bins from corner 48 to corner 54 (the
    landmarks sit on the upper lip's edge, and the slit sags toward the corners); band: metres."""
    rows: np.ndarray
    below: np.ndarray
    band: float = BAND_M


def seam_height(landmarks: np.ndarray, x: np.ndarray) -> np.ndarray:
    """y_s(x) (k,) of the closed mouth's seam: piecewise linear through the inner-lip landmarks
    (60, mean(61, 67), mean(62, 66), mean(63, 65), 64) of ``landmarks`` (68, 3) m, held flat
    beyond the corners."""
    L = np.asarray(landmarks, np.float64)
    pts = np.array([L[60], 0.5 * (L[61] + L[67]), 0.5 * (L[62] + L[66]), 0.5 * (L[63] + L[65]), L[64]])
    order = np.argsort(pts[:, 0])
    return np.interp(np.asarray(x, np.float64), pts[order, 0], pts[order, 1])


def front_slit(rig, M: np.ndarray, pitch_m: float = PITCH_M) -> tuple[np.ndarray, np.ndarray]:
    """Where the teeth or the tongue show between the lips in an orthographic front view of
    ``M`` (V, 3) m, the rig's vertices (the skin of the head and body, teeth, tongue drawn with
    a z-buffer over the mouth at ``pitch_m`` per pixel): (X (n,), Y (n,)) m of those pixels."""
    from .raster import rasterize

    L = M[rig.landmark_vertices]
    names = [n for n in ("body", "head", "teeth", "tongue") if n in rig.parts]
    tris = np.concatenate([np.asarray(rig.parts[n].triangles, np.int64) for n in names])
    inside = np.concatenate([np.full(len(rig.parts[n].triangles), n in ("teeth", "tongue")) for n in names])
    centre = 0.5 * (L[48] + L[54])
    half_w = 0.55 * float(np.linalg.norm(L[54] - L[48]))
    top = centre[1] + 0.006
    W, H = int(2 * half_w / pitch_m), int(0.012 / pitch_m)
    keep = ((np.abs(M[:, 0] - centre[0]) < half_w + 0.002) & (np.abs(M[:, 1] - centre[1]) < 0.01))[tris].all(1)
    px = np.c_[(M[:, 0] - (centre[0] - half_w)) / pitch_m, (top - M[:, 1]) / pitch_m]
    tid, _ = rasterize(px, M[:, 2], tris[keep], (H, W))
    ys, xs = np.nonzero((tid >= 0) & inside[keep][np.maximum(tid, 0)])
    return centre[0] - half_w + (xs + 0.5) * pitch_m, top - (ys + 0.5) * pitch_m


def slit_below_seam(rig, M: np.ndarray, pitch_m: float = PITCH_M) -> np.ndarray:
    """(BINS,) m: the middle of the slit (:func:`front_slit` of ``M`` (V, 3)) below the
    landmarks' seam line, per bin across the mouth (bins without a slit interpolated; 0
    without any)."""
    L = M[rig.landmark_vertices]
    X, Y = front_slit(rig, M, pitch_m)
    if not len(X):
        return np.zeros(BINS)
    rel = np.clip((X - L[48, 0]) / (L[54, 0] - L[48, 0]), 0.0, 1.0 - 1e-9)
    b = (rel * BINS).astype(int)
    below = seam_height(L, X) - Y
    out = np.full(BINS, np.nan)
    for k in np.unique(b):
        out[k] = np.median(below[b == k])
    ok = np.isfinite(out)
    return np.interp(np.arange(BINS), np.flatnonzero(ok), out[ok])


def lip_seam_rows(rig, band_m: float = BAND_M) -> LipSeam:
    """The rig's lip vertices near the seam on its mid identity (see the module docstring)."""
    M = np.asarray(rig.face_mesh(np.full(len(rig.face_names), 0.5)), np.float64)
    L = M[rig.landmark_vertices]
    below = slit_below_seam(rig, M)
    skin = np.zeros(len(M), bool)
    for n in ("body", "head"):
        if n in rig.parts:
            skin[rig.parts[n].vertices] = True
    teeth = np.concatenate([np.arange(rig.parts[n].vertices.start, rig.parts[n].vertices.stop)
                            for n in ("teeth",) if n in rig.parts])
    x0, x1 = sorted((L[48, 0], L[54, 0]))
    dy = M[:, 1] - _seam_line(L, M[:, 0], below)
    front = M[teeth, 2].max() if len(teeth) else -np.inf
    rows = np.flatnonzero(skin & (M[:, 0] > x0 - 0.001) & (M[:, 0] < x1 + 0.001) & (np.abs(dy) < band_m)
                          & (M[:, 2] > front))
    return LipSeam(rows, below, float(band_m))


def _seam_line(L: np.ndarray, x: np.ndarray, below: np.ndarray) -> np.ndarray:
    """The slit's middle: the landmarks' seam line less ``below`` across the mouth."""
    rel = (np.asarray(x, np.float64) - L[48, 0]) / (L[54, 0] - L[48, 0])
    return seam_height(L, x) - np.interp(rel, (np.arange(len(below)) + 0.5) / len(below), below)


_SEAMS: dict = {}


def lip_seam(rig) -> LipSeam:
    """:func:`lip_seam_rows` of a rig, found once per rig object."""
    hit = _SEAMS.get(id(rig))
    if hit is None or hit[0] is not rig:
        hit = _SEAMS[id(rig)] = (rig, lip_seam_rows(rig))
    return hit[1]


def close_lip_seam(verts: np.ndarray, landmarks: np.ndarray, seam: LipSeam) -> np.ndarray:
    """(V, 3) a copy of ``verts`` (V, 3) m with the seam's lip vertices drawn onto the seam line
    of ``landmarks`` (68, 3) m, the avatar's own landmark vertices (module docstring)."""
    v = np.array(verts, copy=True)
    if not len(seam.rows):
        return v
    x = np.asarray(v[seam.rows], np.float64)
    ys = _seam_line(np.asarray(landmarks, np.float64), x[:, 0], seam.below)
    dy = x[:, 1] - ys
    t = np.clip(np.abs(dy) / seam.band, 0.0, 1.0)
    v[seam.rows, 1] = (ys + dy * t * t).astype(v.dtype)
    return v
