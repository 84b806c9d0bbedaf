"""Loose clothing on a synthetic subject, for the depth sensor (paper §5.3.1 fits the silhouette).

The booth asks for fitted clothes, but people come in loose shirts. :func:`loose_shirt` turns the
subject's trunk into a garment's outer surface as the depth sensor sees it:

- an ease ``ease_m`` (the garment's distance from the skin) along each trunk vertex's normal,
  from the shoulders down to the hem;
- below the chest the fabric hangs from the chest instead of following the body in: each
  vertex's distance from the trunk's centre line, sideways and to the front, is raised toward
  the chest's (plus the ease) by ``drape`` (0 = tight, 1 = straight down from the chest),
  reached 10 cm below the chest line;
- a hem at ``hem_frac`` of the height, below which the body shows as it is.

The arms (vertices weighted to the arm joints) and the head keep their skin. Only the depth map
sees the garment: the face photos and the truth (height, and the torso widths of
:mod:`avatarbooth.synth.body_truth`, measured on the body under the garment) do not change.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: joints whose skin weights make a vertex part of the trunk the shirt covers
SHIRT_JOINTS = ("Hips", "LowerBack", "Spine", "Spine1", "Neck", "LeftShoulder", "RightShoulder")
#: joints of the arms (a vertex weighted to them keeps its skin)
ARM_JOINTS = tuple(f"{s}{j}" for s in ("Left", "Right") for j in ("Arm", "ForeArm", "Hand"))
CLOTHING = ("none", "loose")


@dataclass(frozen=True)
class Garment:
    """A loose shirt's shape (see the module docstring); heights are fractions of the subject's height."""

    ease_m: float = 0.02
    drape: float = 0.9
    chest_frac: float = 0.72
    hem_frac: float = 0.46

    def to_json(self) -> dict:
        return {"ease_m": round(self.ease_m, 4), "drape": round(self.drape, 3),
                "chest_frac": self.chest_frac, "hem_frac": round(self.hem_frac, 3)}


def draw_garment(rng: np.random.Generator) -> Garment:
    """A random loose shirt: 1–3 cm of ease, drape 0.7–1.0, hem at 44–50 % of the height."""
    return Garment(ease_m=float(rng.uniform(0.01, 0.03)), drape=float(rng.uniform(0.7, 1.0)),
                   hem_frac=float(rng.uniform(0.44, 0.50)))


def _joint_share(rig, names) -> np.ndarray:
    idx = [i for i, n in enumerate(rig.joint_names) if n in names]
    return np.sum(rig.skin_weights * np.isin(rig.skin_joints, idx), axis=1)


def loose_shirt(rig, verts: np.ndarray, normals: np.ndarray, height_m: float, garment: Garment) -> np.ndarray:
    """(V, 3) the subject's vertices with the trunk replaced by the shirt's outer surface.

    Args:
        verts: (V, 3) station metres (+y up, +z toward the depth sensor, feet at y = 0);
            normals: (V, 3) unit vertex normals; height_m: the subject's height.
    """
    X = np.asarray(verts, np.float64)
    N = np.asarray(normals, np.float64)
    y = X[:, 1] / height_m
    body = np.zeros(len(X), bool)
    body[rig.parts["body"].vertices] = True
    shirt = body & (_joint_share(rig, SHIRT_JOINTS) > 0.5) & (_joint_share(rig, ARM_JOINTS) < 0.2) \
        & (y > garment.hem_frac) & (y < 0.84)
    if not shirt.any():
        return X.copy()
    out = X.copy()
    out[shirt] += garment.ease_m * N[shirt]
    S = out[shirt]
    mid_x = float(np.median(S[:, 0]))
    mid_z = float(np.median(S[:, 2]))
    chest = np.abs(y[shirt] - garment.chest_frac) < 0.02
    if chest.sum() < 10:
        return out
    half_w = {s: float(np.max(s * (S[chest, 0] - mid_x))) for s in (-1.0, 1.0)}
    front = float(np.max(S[chest, 2] - mid_z))
    # the hang: 0 at the chest line, the full drape 10 cm (as a fraction of the height) below it
    ramp = np.clip((garment.chest_frac - y[shirt]) / (0.10 / height_m * 1.0), 0.0, 1.0) * garment.drape
    side = np.where(S[:, 0] >= mid_x, 1.0, -1.0)
    hw = side * (S[:, 0] - mid_x)
    target = np.where(side > 0, half_w[1.0], half_w[-1.0])
    # the side-facing skin (|n_x| → 1, the silhouette's edge) hangs fully, the front-facing not
    Ns = N[shirt]
    S[:, 0] = mid_x + side * (hw + ramp * np.maximum(target - hw, 0.0) * np.abs(Ns[:, 0]))
    fz = S[:, 2] - mid_z
    S[:, 2] = mid_z + fz + ramp * np.maximum(front - fz, 0.0) * np.clip(Ns[:, 2], 0.0, 1.0)
    out[shirt] = S
    return out
