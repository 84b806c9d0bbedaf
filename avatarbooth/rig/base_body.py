"""B0, the rig's base body (paper §4.4), straightened into the T-pose and moved into the rig's frame.

MakeHuman's hm08 base mesh with the B0 macro (a slim male) comes in the wheel's A-pose, in
decimetres. The CMU skeleton's linear blend skinning turns it into a T-pose, and one offset moves
the T-posed body so that its soles are at y = 0 and it is centred on x and z; ×0.1 gives metres.
Every other body the builder makes (the body targets, the female macro, the face extremes, the
regressor's training bodies) is posed the same way, by its own skeleton fit.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from avatarbooth.progress import track

from .makehuman import BaseMesh, Wheel, body_height, macro_mesh, read_base_mesh
from .skeleton import Skeleton, apply_lbs, fit_joint_regressor, read_skeleton, tpose_transforms
from .spec import B0_MACRO, BODY, BODY_NAMES, BODY_TARGETS, DM, FACE_PAIRS


@dataclass
class BaseBody:
    """B0 and what the later build steps need of it.

    wheel, base (hm08, N = 19158 vertices), skel (dense skin weights (N, J = 31)); macro: B0's
    macro values; a (N, 3) B0 in the A-pose, dm; t (N, 3) B0 in the T-pose, dm; R (J, 3, 3) and
    tr (J, 3) B0's A→T-pose bone transforms; joints_t (J, 3) B0's T-pose joints, dm; height_a_m and
    height_t_m its heights in the two poses, m; offset (3,) dm, the T-posed body's shift into the
    rig's frame."""
    wheel: Wheel
    base: BaseMesh
    skel: Skeleton
    macro: dict
    a: np.ndarray
    t: np.ndarray
    R: np.ndarray
    tr: np.ndarray
    joints_t: np.ndarray
    height_a_m: float
    height_t_m: float
    offset: np.ndarray

    @property
    def weights(self) -> np.ndarray:
        """(N, J) MakeHuman's skin weights."""
        return self.skel.weights

    @property
    def head_joint(self) -> int:
        return self.skel.names.index("Head")

    @property
    def body_idx(self) -> np.ndarray:
        """hm08 vertices of the body proper (no helper geometry)."""
        return np.arange(BODY[0], BODY[1] + 1)

    def to_m(self, p_dm: np.ndarray) -> np.ndarray:
        """T-posed decimetres (..., 3) → the rig's metres (soles at y = 0, centred)."""
        return (p_dm + self.offset) * DM

    def pose(self, mesh_a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """An A-pose body (N, 3) dm → (its T-pose (N, 3) dm, its T-pose joints (J, 3) dm)."""
        Rm, tm, jm = tpose_transforms(self.skel, self.base, mesh_a)
        return apply_lbs(self.skel.weights, Rm, tm, mesh_a), jm


def solve_b0_height(wheel: Wheel, base: BaseMesh, skel, target_m: float = 2.0) -> dict:
    """B0 macro with the height value that makes the *T-posed* body `target_m` tall.

    The notes' 0.6864 gives 2.000 m in MakeHuman's A-pose; straightening the legs for the
    T-pose adds ~1.5 cm, so the value is re-solved (secant; height is linear in it)."""
    def h(x):
        m = macro_mesh(wheel, base, **{**B0_MACRO, "height": x})
        R, t, _ = tpose_transforms(skel, base, m)
        return body_height(apply_lbs(skel.weights, R, t, m))
    x0, x1 = 0.6, B0_MACRO["height"]
    h0, h1 = h(x0), h(x1)
    x2 = x1 + (target_m - h1) * (x1 - x0) / (h1 - h0)
    return {**B0_MACRO, "height": round(float(x2), 5)}


def base_body(wheel_path, log=print) -> BaseBody:
    """B0 (§4.4: a 2.00 m T-posed male) from the wheel at ``wheel_path``."""
    wheel = Wheel(wheel_path)
    base = read_base_mesh(wheel)
    skel = read_skeleton(wheel, len(base.verts), base.verts)
    macro = solve_b0_height(wheel, base, skel, 2.0)
    b0_a = macro_mesh(wheel, base, **macro)
    height_a = body_height(b0_a)
    R, t, joints_t = tpose_transforms(skel, base, b0_a)
    b0_t = apply_lbs(skel.weights, R, t, b0_a)
    height_t = body_height(b0_t)
    log(f"B0 macro height {macro['height']:.4f}: {height_a:.4f} m (A-pose) {height_t:.4f} m (T-pose)")
    body_t = b0_t[np.arange(BODY[0], BODY[1] + 1)]
    offset = np.array([-(body_t[:, 0].max() + body_t[:, 0].min()) / 2, -body_t[:, 1].min(),
                       -(body_t[:, 2].max() + body_t[:, 2].min()) / 2])
    return BaseBody(wheel, base, skel, macro, b0_a, b0_t, R, t, joints_t, height_a, height_t, offset)


def joint_regressor(b: BaseBody, face_d: np.ndarray, f0_a: np.ndarray, src_all: np.ndarray,
                    body_rows: np.ndarray):
    """The sparse joint regressor (§4.4) of the vertex table, trained on B0, nine macro variants,
    the three torso targets, the 14 face extremes and F0, each T-posed with MakeHuman's own joints.

    face_d (14, N, 3) and f0_a (N, 3): the face targets and F0 in the A-pose, dm; src_all (Vm,)
    the hm08 vertex of each mesh row; body_rows: the rows the regressor may use. Returns
    (idx (J, k), weights (J, k), rms error m, per-joint rms (J,) m)."""
    train = [(b.t, b.joints_t)]
    variants = [dict(gender=0.0), dict(weight=0.5), dict(weight=1.0), dict(muscle=0.0),
                dict(muscle=1.0), dict(height=0.3), dict(height=1.0), dict(age=0.9),
                dict(gender=0.5, weight=0.7)]
    for var in track(variants, "rig build: regressor poses"):
        ma = macro_mesh(b.wheel, b.base, **{**b.macro, **var})
        train.append(b.pose(ma))
    for name in BODY_NAMES[:3]:
        train.append(b.pose(b.a + b.wheel.target(BODY_TARGETS[name])))
    for k in range(len(FACE_PAIRS)):
        train.append(b.pose(f0_a + face_d[k]))
    train.append(b.pose(f0_a))
    return fit_joint_regressor([b.to_m(m)[src_all] for m, _ in train], [b.to_m(j) for _, j in train],
                               body_rows=body_rows)
