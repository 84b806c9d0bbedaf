"""Synthetic subjects made from the template rig, with variety its shapes cannot express exactly.

A subject starts as the rig (paper §4) with random face identity weights w ∈ [0, 1]^15 and body
weights v (three torso widths and the female stylisation, the latter following the face photo's
gender), then gets what the rig's four body shapes cannot express:

- smooth per-region girth changes (chest, waist, hips, thighs) about each vertex's bone axis,
- leg-to-torso proportion and arm-length changes of a few per cent,
- a T-pose with a few degrees of random deviation of the arms, forearms, legs (stance) and head
  (rig.skin, linear blend skinning),
- a height from 1.50 to 2.00 m: the body is scaled about the floor while the head keeps its
  metric size (the height compensation of paper §5.3.1; here exactly: the head and neck, by their
  skin weights, are translated instead of scaled), so the face is exactly ``face_mesh(w)`` moved
  rigidly and ``w`` is the truth the face fitter should recover.

The face weights are uniform in [0, 1] except that the head size (weight ``head_size``) is set
so that the head height (chin to crown) is realistic — N(23.2, 1.0) cm for men, N(22.0, 1.0) cm
for women — and draws whose IPD falls outside 54–74 mm (adult 1st–99th percentiles) are redrawn.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from avatarbooth.synth.station import rotation_about

#: joints whose skin weights make a vertex "torso or leg" (girth changes apply there)
TRUNK_JOINTS = ("Hips", "LowerBack", "Spine", "Spine1", "LHipJoint", "RHipJoint", "LeftUpLeg", "RightUpLeg",
                "LeftLeg", "RightLeg")
#: parts of the rig that a synthetic subject shows (the helmet is an avatar accessory)
#: teeth and tongue are left out: the mouth is closed, and for some identities (low head_scale_vert)
#: the rig's teeth poke through the chin skin
SUBJECT_PARTS = ("body", "head", "eye_left", "eye_right")
HEAD_HEIGHT_CM = {"male": (23.2, 1.0), "female": (22.0, 1.0)}
IPD_RANGE_MM = (54.0, 74.0)


@dataclass
class Subject:
    """A synthetic subject's final mesh and its ground truth.

    Attributes:
        verts: (V, 3) float64 station metres (all rig vertices, helmet included but not shown).
        triangles: dict part name -> (T, 3) int32 global indices, only the shown parts.
        gender: "female" | "male".
        face_weights: (15,) the face identity weights of the head as shown (metric).
        body_weights: (4,) rig body weights used before the extra deformations.
        height_m: top of the head over the floor of the shown mesh.
        pupils: (2, 3) eyeball centres [right, left] (the rendered pupils, which the photo's irises
            place, are computed in capture.py: truth.json `pupils_3d`).
        params: the random parameters beyond the rig's weights (for truth.json "extras").
        face_offsets: (V, 3) unposed offsets added to ``face_mesh(face_weights)`` (shape the rig's
            weights cannot express), or None.
    """

    verts: np.ndarray
    triangles: dict
    gender: str
    face_weights: np.ndarray
    body_weights: np.ndarray
    height_m: float
    pupils: np.ndarray
    params: dict = field(default_factory=dict)
    face_offsets: np.ndarray | None = None

    def face_mesh(self, rig) -> np.ndarray:
        """(V, 3) the subject's unposed face: ``rig.face_mesh(face_weights)`` plus the offsets
        beyond the rig's shapes (the photo's exact proportions), if any."""
        m = np.asarray(rig.face_mesh(self.face_weights), np.float64)
        return m if self.face_offsets is None else m + self.face_offsets

    @property
    def ipd_mm(self) -> float:
        return float(np.linalg.norm(self.pupils[1] - self.pupils[0]) * 1000.0)


def joint_weight(rig, joint_weights: dict[str, float]) -> np.ndarray:
    """(V,) Σ_j c_j · (skin weight of joint j) per vertex, for ``joint_weights`` {name: c_j}."""
    idx = {n: i for i, n in enumerate(rig.joint_names)}
    out = np.zeros(len(rig.neutral))
    for name, c in joint_weights.items():
        j = idx.get(name)
        if j is None:
            continue
        out += c * np.sum(rig.skin_weights * (rig.skin_joints == j), axis=1)
    return out


def part_mask(rig, names) -> np.ndarray:
    """(V,) bool: vertices of the named parts."""
    m = np.zeros(len(rig.neutral), bool)
    for n in names:
        if n in rig.parts:
            m[rig.parts[n].vertices] = True
    return m


def head_height_m(rig, verts: np.ndarray) -> float:
    """Chin (landmark 8) to crown (highest head vertex) along +y, metres."""
    head = rig.parts["head"].vertices
    return float(verts[head, 1].max() - verts[rig.landmark_vertices[8], 1])


def choose_head_size(rig, w: np.ndarray, target_m: float) -> float:
    """The ``head_size`` weight in [0, 1] that gives the face mesh ``target_m`` of head height
    (linear in the weight, the other weights of ``w`` fixed)."""
    k = rig.face_names.index("head_size")
    w0, w1 = w.copy(), w.copy()
    w0[k], w1[k] = 0.0, 1.0
    h0 = head_height_m(rig, rig.face_mesh(w0))
    h1 = head_height_m(rig, rig.face_mesh(w1))
    if abs(h1 - h0) < 1e-6:
        return float(w[k])
    return float(np.clip((target_m - h0) / (h1 - h0), 0.0, 1.0))


def girth_deformation(verts: np.ndarray, centres_xz: np.ndarray, trunk: np.ndarray, height: float,
                      bumps: list[tuple[float, float, float]]) -> np.ndarray:
    """Scale x and z about each vertex's bone axis by ``1 + Σ a·exp(−((y/height − μ)/σ)²/2)``.

    Args:
        verts: (V, 3) metres; centres_xz: (V, 2) the axis (x, z) per vertex;
        trunk: (V,) in [0, 1], how much each vertex takes part; bumps: (a, μ, σ) with μ, σ
        fractions of ``height``.
    """
    y = verts[:, 1] / height
    s = np.zeros(len(verts))
    for a, mu, sigma in bumps:
        s += a * np.exp(-0.5 * ((y - mu) / sigma) ** 2)
    s = 1.0 + trunk * s
    out = verts.copy()
    out[:, 0] = centres_xz[:, 0] + s * (verts[:, 0] - centres_xz[:, 0])
    out[:, 2] = centres_xz[:, 1] + s * (verts[:, 2] - centres_xz[:, 1])
    return out


def pose_rotations(rig, rng: np.random.Generator, arm_deg: float = 4.0, leg_deg: float = 2.0
                   ) -> tuple[np.ndarray, dict]:
    """(31, 3, 3) joint rotations: the T-pose with small random deviations of the arms and legs
    (degrees ~ uniform); the head turns rigidly instead (:func:`head_rotation`)."""
    R = np.tile(np.eye(3), (len(rig.joint_names), 1, 1))
    idx = {n: i for i, n in enumerate(rig.joint_names)}
    drawn: dict[str, list[float]] = {}

    def rot(name, axes_deg):
        if name not in idx:
            return
        M = np.eye(3)
        angles = []
        for axis, lim in axes_deg:
            a = float(rng.uniform(-lim, lim))
            angles.append(round(a, 3))
            M = rotation_about(axis, np.radians(a)) @ M
        R[idx[name]] = M
        drawn[name] = angles

    X, Y, Z = np.eye(3)
    for side in ("Left", "Right"):
        rot(f"{side}Arm", [(Z, arm_deg), (Y, arm_deg)])
        rot(f"{side}ForeArm", [(Z, arm_deg * 0.75), (Y, arm_deg * 0.75)])
        rot(f"{side}UpLeg", [(Z, leg_deg), (X, leg_deg * 0.5)])
    return R, drawn


def head_rotation(rng: np.random.Generator, head_deg: float = 2.5,
                  yaw_deg: float | None = None) -> tuple[np.ndarray, list[float]]:
    """(3, 3) small random head rotation (yaw, pitch up to ``head_deg``, roll half of it), and
    its angles [yaw, pitch, roll] in degrees. ``yaw_deg`` fixes the yaw (a head turned that far
    toward the subject's left, negative to the right); the same random numbers are drawn either
    way, so the rest of the subject does not change with it."""
    X, Y, Z = np.eye(3)
    angles = [float(rng.uniform(-head_deg, head_deg)), float(rng.uniform(-head_deg, head_deg)),
              float(rng.uniform(-head_deg / 2, head_deg / 2))]
    if yaw_deg is not None:
        angles[0] = float(yaw_deg)
    M = rotation_about(Z, np.radians(angles[2])) @ rotation_about(X, np.radians(angles[1])) @ rotation_about(
        Y, np.radians(angles[0]))
    return M, [round(a, 3) for a in angles]


def metric_head_weight(rig, verts: np.ndarray, ramp_m: float = 0.05) -> np.ndarray:
    """(V,) how much each vertex keeps metric head scale: 1 above the chin (landmark 8) less
    1 cm, falling linearly to 0 over ``ramp_m`` down the neck; 1 for eyes, teeth, tongue and
    helmet. A function of height only, so head skin and the mouth's inside move together (no
    teeth through the chin) and the head/body seam cannot open."""
    y_b = verts[rig.landmark_vertices[8], 1] - 0.01
    alpha = np.clip((verts[:, 1] - (y_b - ramp_m)) / ramp_m, 0.0, 1.0)
    alpha[~part_mask(rig, ("body", "head"))] = 1.0
    return alpha


def make_subject(rig, rng: np.random.Generator, gender: str, height_m: float | None = None,
                 face_weights: np.ndarray | None = None, face_jitter: float = 0.05,
                 face_residual=None, head_yaw_deg: float | None = None) -> Subject:
    """Draw one synthetic subject (see the module docstring).

    Args:
        rig: the template rig (``avatarbooth.rig.load_rig()``).
        gender: "female" or "male" (the face photo's); drives the female weight and head size.
        height_m: top of head over the floor; drawn from 1.50–2.00 m when None.
        face_weights: (15,) the face's shape (e.g. the photo's, :mod:`.photo_shape`), jittered by
            ``face_jitter``; None draws every weight uniformly.
        face_residual: a function of the drawn weights (15,) giving (V, 3) unposed vertex offsets
            beyond the rig's shapes (:func:`.photo_shape.photo_shape_offsets`), or None.
        head_yaw_deg: the head turned this far (degrees, + toward the subject's left) instead of
            a small random yaw (:func:`head_rotation`).
    """
    if gender not in ("female", "male"):
        gender = "female" if rng.random() < 0.5 else "male"
    if height_m is None:
        height_m = float(rng.uniform(1.50, 2.00))
    n_face = len(rig.face_names)
    mu, sd = HEAD_HEIGHT_CM[gender]
    for _ in range(100):  # rejection: adult faces (IPD 54–74 mm, the 1st–99th percentiles)
        if face_weights is None:
            w = rng.uniform(0.0, 1.0, n_face)
        else:
            w = np.clip(np.asarray(face_weights, np.float64) + rng.normal(0.0, face_jitter, n_face), 0.0, 1.0)
        target_head = float(np.clip(rng.normal(mu, sd), mu - 2.5 * sd, mu + 2.5 * sd)) / 100.0
        w[rig.face_names.index("head_size")] = choose_head_size(rig, w, target_head)
        eyes = rig.eye_centers(rig.face_mesh(w))
        if IPD_RANGE_MM[0] <= np.linalg.norm(eyes[1] - eyes[0]) * 1000.0 <= IPD_RANGE_MM[1]:
            break

    v = np.zeros(len(rig.body_names))
    for i, name in enumerate(rig.body_names):
        if name == "female":
            v[i] = rng.uniform(0.7, 1.0) if gender == "female" else 0.0
        else:
            v[i] = rng.beta(1.3, 2.0)
    U = np.asarray(rig.body_mesh(w, v), np.float64)
    offsets = None
    if face_residual is not None:
        offsets = np.asarray(face_residual(w), np.float64)
        U = U + offsets
    base_h = float(rig.height_m)

    # girth bumps (chest, waist, hips, thighs) about the bone axes of the trunk and legs
    joints = np.asarray(rig.joint_positions(U), np.float64)
    trunk = joint_weight(rig, {j: 1.0 for j in TRUNK_JOINTS})
    centres = np.einsum("vk,vkd->vd", rig.skin_weights.astype(np.float64), joints[rig.skin_joints.astype(int)][:, :, [0, 2]])
    # trunk joints lie on the midline: keep their axis at the body's centre line
    bumps = [(float(rng.uniform(-0.06, 0.08)), 0.70, 0.05), (float(rng.uniform(-0.06, 0.10)), 0.60, 0.05),
             (float(rng.uniform(-0.05, 0.08)), 0.50, 0.05), (float(rng.uniform(-0.05, 0.07)), 0.38, 0.06)]
    U = girth_deformation(U, centres, trunk, base_h, bumps)

    # proportions: leg length (everything above the hips moves rigidly) and arm length
    idx = {n: i for i, n in enumerate(rig.joint_names)}
    leg_scale = float(rng.uniform(0.97, 1.03))
    y_hip = joints[idx["Hips"], 1] if "Hips" in idx else 0.5 * base_h
    below = U[:, 1] < y_hip
    U[below, 1] *= leg_scale
    U[~below, 1] += (leg_scale - 1.0) * y_hip
    arm_scale = float(rng.uniform(0.97, 1.03))
    arm = joint_weight(rig, {f"{s}{j}": 1.0 for s in ("Left", "Right")
                             for j in ("Arm", "ForeArm", "Hand", "FingerBase", "HandFinger1")} | {"LThumb": 1, "RThumb": 1})
    for side, sign in (("Left", 1.0), ("Right", -1.0)):
        if f"{side}Arm" not in idx:
            continue
        sx = joints[idx[f"{side}Arm"], 0]
        sel = (arm > 0.0) & (sign * (U[:, 0] - sx) > 0)
        U[sel, 0] = sx + (1.0 + (arm_scale - 1.0) * arm[sel]) * (U[sel, 0] - sx)

    # T-pose deviations by linear blend skinning
    joints = np.asarray(rig.joint_positions(U), np.float64)
    rotations, pose = pose_rotations(rig, rng)
    U = np.asarray(rig.skin(U, joints, rotations), np.float64)
    # the head turns rigidly about the top of the neck (skinning would blend it with the neck)
    joints = np.asarray(rig.joint_positions(U), np.float64)
    pivot = joints[idx["Neck1"]] if "Neck1" in idx else joints[idx["Head"]]
    R_head, pose["Head"] = head_rotation(rng, yaw_deg=head_yaw_deg)
    a = metric_head_weight(rig, U)[:, None]
    U = U + a * ((U - pivot) @ R_head.T + pivot - U)

    shown = part_mask(rig, SUBJECT_PARTS)
    U[:, 1] -= U[shown, 1].min()  # feet on the floor

    # height: scale the body about the floor, keep the head metric (paper §5.3.1)
    joints = np.asarray(rig.joint_positions(U), np.float64)
    neck = joints[idx["Neck1"]] if "Neck1" in idx else joints[idx["Head"]]
    alpha = metric_head_weight(rig, U)
    top = U[shown, 1].max()
    k = 1.0 - (top - height_m) / neck[1]
    X = k * U + (alpha * (1.0 - k))[:, None] * (U - neck)
    X[:, 1] -= X[shown, 1].min()
    height_true = float(X[shown, 1].max())
    pupils = np.asarray(rig.eye_centers(X), np.float64)
    tris = {n: np.asarray(rig.parts[n].triangles, np.int32) for n in SUBJECT_PARTS if n in rig.parts}
    params = {"body_scale": round(float(k), 5), "leg_scale": round(leg_scale, 4), "arm_scale": round(arm_scale, 4),
              "girth_bumps": [[round(a, 4), m, s] for a, m, s in bumps], "pose_deg": pose,
              "head_height_m": round(target_head, 4)}
    return Subject(X, tris, gender, w, v, height_true, pupils, params, offsets)
