"""Face shape beyond the rig's 15 identity shapes (§4.2): offsets of the 68 landmarks, frontal
(x, y), spread smoothly over the head. Synthetic subjects get the photographed person's exact
proportions this way, and an avatar the part of the measured landmarks its weights cannot fit."""
from __future__ import annotations

import numpy as np


def spread_landmark_offsets(rig, mesh: np.ndarray, offsets_xy: np.ndarray, reach_m: float = 0.045,
                            pin_eyes: bool = False):
    """Vertex offsets (V, 3) metres of ``mesh`` (V, 3, the rig's frame, unposed) that move its 68
    landmark vertices by ``offsets_xy`` (68, 2) across the face (z = 0).

    A thin-plate radial basis interpolation in 3D through the landmark vertices, pinned to zero on
    the head's vertices farther than ``reach_m`` from every landmark (the skull, the backs of the
    ears, the neck), faded out over 3 cm beyond that and down the neck; each eyeball moves rigidly
    with the offset at its centre — or, ``pin_eyes``, stays put with its lids (the field is pinned
    to zero at the eyeball centres and the eye landmarks 36–47: an avatar keeps the eyes, and so
    the IPD, its fit measured).
    Returns (offsets (V, 3), the interpolant: (N, 3) points -> (N, 3)).
    """
    from scipy.spatial import cKDTree

    M = np.asarray(mesh, np.float64)
    r = np.array(offsets_xy, np.float64).reshape(68, 2)
    if pin_eyes:
        r[36:48] = 0.0
    P = M[rig.landmark_vertices]
    head = np.zeros(len(M), bool)
    for name in ("body", "head", "teeth", "tongue"):
        if name in rig.parts:
            head[rig.parts[name].vertices] = True
    chin_y = P[8, 1]
    near_head = head & (M[:, 1] > chin_y - 0.06)
    dist, _ = cKDTree(P).query(M)
    far = np.nonzero(near_head & (dist > reach_m) & (M[:, 1] > chin_y - 0.03))[0]
    anchors = M[far[:: max(1, len(far) // 200)]]
    if pin_eyes:
        anchors = np.concatenate([anchors, rig.eye_centers(M)])
    centres = np.concatenate([P, anchors])
    values = np.concatenate([np.c_[r, np.zeros(len(r))], np.zeros((len(anchors), 3))])
    field = thin_plate_field(centres, values)
    out = np.zeros_like(M)
    idx = np.nonzero(near_head & (dist < reach_m + 0.03))[0]
    fade = np.clip((M[idx, 1] - (chin_y - 0.05)) / 0.03, 0.0, 1.0)[:, None]
    fade = fade * np.clip((reach_m + 0.03 - dist[idx]) / 0.03, 0.0, 1.0)[:, None]
    out[idx] = field(M[idx]) * fade
    out[:, 2] = 0.0
    for side in ("left", "right"):
        ev = rig.eye_vertices[side]
        out[ev] = 0.0 if pin_eyes else np.r_[field(M[ev].mean(0)[None])[0, :2], 0.0]
    return out, field


def _tps_kernel(d: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(d > 0, d * d * np.log(np.maximum(d, 1e-300)), 0.0)


def thin_plate_field(centres: np.ndarray, values: np.ndarray, smoothing: float = 1e-9):
    """The thin-plate spline (kernel r² log r, plus an affine part) through ``values`` (N, C) at
    ``centres`` (N, 3); returns the function (M, 3) points -> (M, C)."""
    from scipy.spatial.distance import cdist

    c = np.asarray(centres, np.float64)
    n = len(c)
    K = _tps_kernel(cdist(c, c)) + smoothing * np.eye(n)
    Pm = np.c_[np.ones(n), c]
    A = np.block([[K, Pm], [Pm.T, np.zeros((4, 4))]])
    coef = np.linalg.solve(A, np.concatenate([np.asarray(values, np.float64), np.zeros((4, values.shape[1]))]))
    wts, aff = coef[:n], coef[n:]

    def field(x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, np.float64)
        d = cdist(x, c)
        return _tps_kernel(d) @ wts + np.c_[np.ones(len(x)), x] @ aff

    return field
