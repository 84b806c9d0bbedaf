"""Face shape beyond the rig's 15 identity shapes (§4.2): offsets of the 68 landmarks, frontal
(x, y), spread smoothly over the head. Synthetic subjects get the photographed person's exact
proportions this way, and an avatar the part of the measured landmarks its weights cannot fit.

The spreading is a thin-plate spline through the landmark vertices of the mid identity (every
face weight 0.5), pinned to zero on the head beyond the face: its kernel matrices depend on the
rig only and are built once per rig, so one capture costs a small solve and a matrix product."""
from __future__ import annotations

import weakref

import numpy as np

_PLANS: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def _tps_kernel(d2: np.ndarray) -> np.ndarray:
    """The 3-D thin-plate kernel r² log r from squared distances (0 at r = 0)."""
    d2 = np.maximum(d2, 1e-30)
    return 0.5 * d2 * np.log(d2)


class _SpreadPlan:
    """The rig-only part of :func:`spread_landmark_offsets` for one (reach, pin_eyes)."""

    def __init__(self, rig, reach_m: float, pin_eyes: bool):
        from scipy.spatial import cKDTree
        from scipy.spatial.distance import cdist

        M = np.asarray(rig.face_mesh(np.full(len(rig.face_names), 0.5)), np.float64)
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
        self.centres = np.concatenate([P, anchors])
        n = len(self.centres)
        K = _tps_kernel(cdist(self.centres, self.centres, "sqeuclidean")) + 1e-9 * np.eye(n)
        Pm = np.c_[np.ones(n), self.centres]
        self.system_inv = np.linalg.inv(np.block([[K, Pm], [Pm.T, np.zeros((4, 4))]]))
        self.idx = np.nonzero(near_head & (dist < reach_m + 0.03))[0]
        X = M[self.idx]
        fade = np.clip((X[:, 1] - (chin_y - 0.05)) / 0.03, 0.0, 1.0)
        fade = fade * np.clip((reach_m + 0.03 - dist[self.idx]) / 0.03, 0.0, 1.0)
        # the fade folded into the evaluation matrix: offsets = E @ coefficients
        self.evaluation = (np.c_[_tps_kernel(cdist(X, self.centres, "sqeuclidean")), np.ones(len(X)), X]
                           * fade[:, None]).astype(np.float32)
        self.n_vertices = len(M)
        self.eyes = {side: rig.eye_vertices[side] for side in ("left", "right")}
        self.eye_centres = {side: M[v].mean(0) for side, v in self.eyes.items()}
        self.pin_eyes = pin_eyes
        self.n_landmarks = len(P)


def _plan(rig, reach_m: float, pin_eyes: bool) -> _SpreadPlan:
    key = (round(float(reach_m), 6), bool(pin_eyes))
    try:
        per_rig = _PLANS.setdefault(rig, {})
    except TypeError:
        return _SpreadPlan(rig, reach_m, pin_eyes)
    if key not in per_rig:
        per_rig[key] = _SpreadPlan(rig, reach_m, pin_eyes)
    return per_rig[key]


def spread_landmark_offsets(rig, offsets_xy: np.ndarray, reach_m: float = 0.045, pin_eyes: bool = False):
    """Vertex offsets (V, 3) metres (the rig's frame, unposed) that move the 68 landmark vertices
    by ``offsets_xy`` (68, 2) across the face (z = 0).

    A thin-plate spline in 3D through the landmark vertices, pinned to zero on the head's vertices
    farther than ``reach_m`` from every landmark (the skull, the backs of the ears, the neck),
    faded out over 3 cm beyond that and down the neck; each eyeball moves rigidly with the offset
    at its centre — or, ``pin_eyes``, stays put with its lids (the field is pinned to zero at the
    eyeball centres and the eye landmarks 36–47: an avatar keeps the eyes, and so the IPD, its fit
    measured). Returns (offsets (V, 3), the field: (N, 3) points -> (N, 3) offsets, unfaded).
    """
    from scipy.spatial.distance import cdist

    plan = _plan(rig, reach_m, pin_eyes)
    r = np.array(offsets_xy, np.float64).reshape(68, 2)
    # the closed mouth's inner lips coincide in pairs, and its inner corners sit on the outer
    # ones: they move together, or the lips fold over
    for a, b in ((61, 67), (62, 66), (63, 65)):
        r[a] = r[b] = 0.5 * (r[a] + r[b])
    r[60], r[64] = r[48], r[54]
    if pin_eyes:
        r[36:48] = 0.0
    rhs = np.zeros((len(plan.centres) + 4, 3))
    rhs[: plan.n_landmarks, :2] = r
    coef = plan.system_inv @ rhs
    out = np.zeros((plan.n_vertices, 3))
    out[plan.idx] = plan.evaluation @ coef.astype(np.float32)
    out[:, 2] = 0.0

    def field(x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, np.float64).reshape(-1, 3)
        return np.c_[_tps_kernel(cdist(x, plan.centres, "sqeuclidean")), np.ones(len(x)), x] @ coef

    for side, ev in plan.eyes.items():
        out[ev] = 0.0 if pin_eyes else np.r_[field(plan.eye_centres[side])[0, :2], 0.0]
    return out, field
