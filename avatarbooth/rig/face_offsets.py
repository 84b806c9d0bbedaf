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
        self.chin_y, self.reach_m, self._landmark_tree = chin_y, reach_m, cKDTree(P)
        # the fade folded into the evaluation matrix: offsets = E @ coefficients
        self.evaluation = self.faded_evaluation(M[self.idx], dist[self.idx]).astype(np.float32)
        self.n_vertices = len(M)
        self.eyes = {side: rig.eye_vertices[side] for side in ("left", "right")}
        self.eye_centres = {side: M[v].mean(0) for side, v in self.eyes.items()}
        self.pin_eyes = pin_eyes
        self.n_landmarks = len(P)


    def faded_evaluation(self, X: np.ndarray, dist: np.ndarray | None = None) -> np.ndarray:
        """(n, centres + 4): the spline's basis at points ``X`` (n, 3) rig frame, metres, faded
        out down the neck and beyond the landmarks' reach (``dist`` (n,): to the nearest
        landmark vertex, computed when None)."""
        from scipy.spatial.distance import cdist

        X = np.asarray(X, np.float64)
        if dist is None:
            dist, _ = self._landmark_tree.query(X)
        fade = np.clip((X[:, 1] - (self.chin_y - 0.05)) / 0.03, 0.0, 1.0)
        fade = fade * np.clip((self.reach_m + 0.03 - dist) / 0.03, 0.0, 1.0)
        return np.c_[_tps_kernel(cdist(X, self.centres, "sqeuclidean")), np.ones(len(X)), X] * fade[:, None]


def _plan(rig, reach_m: float, pin_eyes: bool) -> _SpreadPlan:
    key = (round(float(reach_m), 6), bool(pin_eyes))
    try:
        per_rig = _PLANS.setdefault(rig, {})
    except TypeError:
        return _SpreadPlan(rig, reach_m, pin_eyes)
    if key not in per_rig:
        per_rig[key] = _SpreadPlan(rig, reach_m, pin_eyes)
    return per_rig[key]


def landmark_offset_conditioning(pin_eyes: bool) -> np.ndarray:
    """(68, 68): the offsets the spline takes from the measured ones, r' = A r. The closed
    mouth's inner lips coincide in pairs, and its inner corners sit on the outer ones: they move
    together, or the lips fold over; ``pin_eyes``: the eyes' landmarks 36–47 stay put."""
    A = np.eye(68)
    for a, b in ((61, 67), (62, 66), (63, 65)):
        A[a] = A[b] = 0.0
        A[a, a] = A[a, b] = A[b, a] = A[b, b] = 0.5
    A[60], A[64] = A[48], A[54]
    if pin_eyes:
        A[36:48] = 0.0
    return A


def landmark_offset_operator(rig, points: np.ndarray, reach_m: float = 0.045, pin_eyes: bool = True) -> np.ndarray:
    """(n, 68): the linear map from the 68 frontal landmark offsets (68, 2) to the offsets
    :func:`spread_landmark_offsets` gives at any ``points`` (n, 3) of the mid head, rig frame,
    metres (the same spline and fade; x and y alike, z = 0): ``operator @ offsets`` (n, 2). Built
    once per rig for a fixed set of points (the texture layout's grid), it costs a product a
    capture. The eyeballs' own rule (rigid, or pinned) is not applied: ``points`` are skin."""
    plan = _plan(rig, reach_m, pin_eyes)
    to_coefficients = plan.system_inv[:, : plan.n_landmarks] @ landmark_offset_conditioning(pin_eyes)
    return plan.faded_evaluation(points) @ to_coefficients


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
    r = landmark_offset_conditioning(pin_eyes) @ np.asarray(offsets_xy, np.float64).reshape(68, 2)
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
