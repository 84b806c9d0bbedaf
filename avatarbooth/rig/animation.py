"""The rig's 67 animation shapes (paper §4.3): the 52 ARKit units of the Face Units pack on the
vertex table, the eyeballs rotated about their own centres for the gaze units, and the 15
visemes mixed from the units."""
from __future__ import annotations

import numpy as np

from avatarbooth.progress import track

from .shapes import kabsch
from .skeleton import lbs_linear
from .spec import ARKIT_NAMES, DM, VISEME_NAMES, VISEME_RECIPES

EYE_PARTS = (("right", "eye_right"), ("left", "eye_left"))


def animation_deltas(b, table, eyes, neutral: np.ndarray, face_deltas: np.ndarray
                     ) -> tuple[list, np.ndarray, dict]:
    """(names (67,), deltas (67, V, 3) m, gaze degrees per unit and eye) for B0 ``b`` on the
    vertex ``table``; ``neutral`` (V, 3) m and ``face_deltas`` (15, V, 3) m give the w = 0.5
    eyeballs. A gaze delta is (R − I)(v − c) on the w = 0.5 eyeball: it depends only on v − c,
    so it rotates the eyeball of any identity about its own centre."""
    W, sl, src_all = b.weights, table.sl, table.src_all
    units = {n: b.wheel.faceunit(n) for n in ARKIT_NAMES}
    anim_names = [f"viseme_{v}" for v in VISEME_NAMES] + list(ARKIT_NAMES)
    anim = np.zeros((len(anim_names), table.n, 3))
    unit_deltas = {}
    gaze_deg = {}
    for n in track(ARKIT_NAMES, "rig build: animation units"):
        d = np.zeros((table.n, 3))
        u = units[n]
        d[:sl["tongue"].stop] = lbs_linear(W[src_all], b.R, u[src_all]) * DM
        for side, pn in EYE_PARTS:
            hv = eyes.helper[side]
            if np.abs(u[hv]).max() > 1e-9:
                Rr = kabsch(eyes.f0_m[hv], eyes.f0_m[hv] + u[hv] * DM)
                ang = np.degrees(np.arccos(np.clip((np.trace(Rr) - 1) / 2, -1, 1)))
                gaze_deg[f"{n}:{side}"] = round(float(ang), 2)
                ev = neutral[sl[pn]] + 0.5 * face_deltas[:, sl[pn]].sum(0)
                d[sl[pn]] = (ev - ev.mean(0)) @ (Rr - np.eye(3)).T
        unit_deltas[n] = d
    for i, v in enumerate(VISEME_NAMES):
        for unit, w in VISEME_RECIPES[v].items():
            names = [unit[:-1] + "Left", unit[:-1] + "Right"] if unit.endswith("*") else [unit]
            for un in names:
                anim[i] += w * unit_deltas[un]
    for j, n in enumerate(ARKIT_NAMES):
        anim[len(VISEME_NAMES) + j] = unit_deltas[n]
    return anim_names, anim, gaze_deg
