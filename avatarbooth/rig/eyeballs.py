"""The rig's eyeballs (paper §4.2, §4.3): spheres fitted to MakeHuman's helper eyes of F0, which
follow every identity shape (the helper eye where MakeHuman moves it, else the eyelid ring)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .shapes import eyeball_from_helper, uv_sphere
from .spec import EYE_L_HELPER, EYE_R_HELPER

SIDES = ("right", "left")


@dataclass
class Eyeballs:
    """helper: side → hm08 helper-eye vertices; info: side → {"centre" (3,) m, "radius" m,
    "ring": hm08 eyelid-ring vertices}; verts / tris: side → the sphere's (Ne, 3) m vertices and
    triangles; f0_m (N, 3): every hm08 vertex of F0 in metres."""
    helper: dict
    info: dict
    verts: dict
    tris: dict
    f0_m: np.ndarray

    def delta(self, side: str, delta_all_m: np.ndarray) -> np.ndarray:
        """(Ne, 3) eyeball delta for a target given as a dense (N, 3) metre delta."""
        c0, r0 = self.info[side]["centre"], self.info[side]["radius"]
        hv = self.helper[side]
        if np.abs(delta_all_m[hv]).max() > 1e-9:   # MakeHuman moves the helper eye itself
            c1, r1 = eyeball_from_helper(self.f0_m[hv] + delta_all_m[hv])
        else:                                       # follow the eyelid ring
            c1, r1 = c0 + delta_all_m[self.info[side]["ring"]].mean(0), r0
        ev = self.verts[side]
        return c1 + (r1 / r0) * (ev - c0) - ev


def fit_eyeballs(f0_m_all: np.ndarray, body_idx: np.ndarray) -> Eyeballs:
    """Eyeball spheres of F0 (``f0_m_all`` (N, 3) m, every hm08 vertex) and their eyelid rings:
    the body vertices (``body_idx``) within 1.45 radii of the centre, in front of it."""
    helper = {"left": np.arange(EYE_L_HELPER[0], EYE_L_HELPER[1] + 1),
              "right": np.arange(EYE_R_HELPER[0], EYE_R_HELPER[1] + 1)}
    info, verts, tris = {}, {}, {}
    for side in SIDES:
        c, r = eyeball_from_helper(f0_m_all[helper[side]])
        verts[side], tris[side] = uv_sphere(c, r)
        info[side] = {"centre": c, "radius": r}
    for side in SIDES:
        c, r = info[side]["centre"], info[side]["radius"]
        dist = np.linalg.norm(f0_m_all[body_idx] - c, axis=1)
        info[side]["ring"] = body_idx[(dist < r * 1.45) & (f0_m_all[body_idx, 2] > c[2])]
    return Eyeballs(helper, info, verts, tris, f0_m_all)
