"""Interpupillary distance estimates (paper §5.2, last paragraph); docs/FACE_FIT.md compares them.
"""
from __future__ import annotations

import numpy as np

from .eq2 import LEFT_EYE, RIGHT_EYE


def ipd_from_landmarks_mm(q: np.ndarray) -> float:
    """The paper's IPD (§5.2): distance between the mean 3-D landmarks of the two eyes, mm."""
    return 1000.0 * float(np.linalg.norm(q[RIGHT_EYE].mean(0) - q[LEFT_EYE].mean(0)))


def eye_centers_of_weights(rig, w: np.ndarray) -> np.ndarray:
    """(2, 3) eyeball centres [right, left] of the rig at weights w (rig frame), blending only the
    eyeball vertices when the rig exposes them."""
    w = np.asarray(w, np.float32)
    idx = getattr(rig, "eye_vertices", None)
    if isinstance(idx, dict) and "left" in idx and "right" in idx:
        sel = np.concatenate([np.asarray(idx["right"]), np.asarray(idx["left"])])
        verts = np.array(rig.neutral, np.float32, copy=True)
        verts[sel] += np.tensordot(w, rig.face_deltas[:, sel], 1)
        return np.asarray(rig.eye_centers(verts), np.float64)
    return np.asarray(rig.eye_centers(rig.face_mesh(w)), np.float64)


def ipd_from_eyeballs_mm(rig, w: np.ndarray) -> float:
    """IPD as the distance between the fitted rig's eyeball centres, mm."""
    c = eye_centers_of_weights(rig, w)
    return 1000.0 * float(np.linalg.norm(c[0] - c[1]))


