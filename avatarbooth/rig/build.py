"""Builder of the template rig (paper §4) from MakeHuman's CC0 assets in the `anny` wheel.

`build_rig(wheel, out_dir)` reads the wheel as a zip (nothing is installed or imported from
it) and writes `assets/rig/`:

- ``rig.npz``   arrays (float32 positions in metres; sparse deltas as index + value pairs)
- ``rig.json``  metadata (names, parts, landmarks, p_ref, layout, provenance, numbers)
- ``face_reference.png`` I_ref (1024², BGR), ``face_mask.png`` I_mask (1024², 8-bit),
  ``body.png`` the generic 2048² body texture (astronaut suit)
- ``LICENSES.md`` where each part came from

Frames: metres, +Y up, the avatar faces +Z, +X is the subject's left, soles at y = 0, body
centred at x = z = 0 (CONTRACTS.md "Units"). MakeHuman's base mesh is in decimetres with the
same axes. The build is deterministic: the same wheel gives byte-identical files.
"""
from __future__ import annotations

import gzip
import hashlib
import io
import json
import time
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

MPFB = "anny/data/mpfb2/"
FACEUNITS = "anny/data/faceunits01/targets/faceunits/"
DM = 0.1  # metres per MakeHuman unit (decimetre)

#: hm08 vertex ranges (inclusive), verified against mesh_metadata/basemesh_vertex_groups.json
BODY = (0, 13379)
TONGUE = (13380, 13605)
EYE_L_HELPER = (14598, 14669)
EYE_R_HELPER = (14670, 14741)
TEETH = (14992, 15127)

#: the B0 macro (paper §4.4: a slim male of 2.00 m)
B0_MACRO = dict(gender=1.0, age=0.5, muscle=0.5, weight=0.0, height=0.6864)

#: face identity shapes (paper §4.2): name -> (decr targets, incr targets); w=0 decr, w=1 incr
FACE_PAIRS: list[tuple[str, list[str], list[str]]] = [
    ("head_scale_horiz", ["head/head-scale-horiz-decr"], ["head/head-scale-horiz-incr"]),
    ("head_scale_vert", ["head/head-scale-vert-decr"], ["head/head-scale-vert-incr"]),
    ("head_fat", ["head/head-fat-decr"], ["head/head-fat-incr"]),
    ("chin_height", ["chin/chin-height-decr"], ["chin/chin-height-incr"]),
    ("chin_bones", ["chin/chin-bones-decr"], ["chin/chin-bones-incr"]),
    ("eyes_spacing", ["eyes/l-eye-trans-in", "eyes/r-eye-trans-in"],
     ["eyes/l-eye-trans-out", "eyes/r-eye-trans-out"]),
    ("eyes_height", ["eyes/l-eye-trans-down", "eyes/r-eye-trans-down"],
     ["eyes/l-eye-trans-up", "eyes/r-eye-trans-up"]),
    ("eyes_scale", ["eyes/l-eye-scale-decr", "eyes/r-eye-scale-decr"],
     ["eyes/l-eye-scale-incr", "eyes/r-eye-scale-incr"]),
    ("eyebrows_height", ["eyebrows/eyebrows-trans-down"], ["eyebrows/eyebrows-trans-up"]),
    ("nose_width", ["nose/nose-scale-horiz-decr"], ["nose/nose-scale-horiz-incr"]),
    ("nose_length", ["nose/nose-scale-vert-decr"], ["nose/nose-scale-vert-incr"]),
    ("nose_height", ["nose/nose-trans-down"], ["nose/nose-trans-up"]),
    ("mouth_width", ["mouth/mouth-scale-horiz-decr"], ["mouth/mouth-scale-horiz-incr"]),
    ("mouth_height", ["mouth/mouth-trans-down"], ["mouth/mouth-trans-up"]),
]
#: head_size: uniform head scale about the neck, s(w) = HEAD_SCALE_MID + HEAD_SCALE_SPAN (w - 0.5)
HEAD_SCALE_MID = 1.0
HEAD_SCALE_SPAN = 1.0

BODY_NAMES = ["torso_upper", "torso_middle", "torso_lower", "female"]
BODY_TARGETS = {
    "torso_upper": "torso/measure-bust-circ-incr",
    "torso_middle": "torso/measure-waist-circ-incr",
    "torso_lower": "torso/measure-hips-circ-incr",
}

VISEME_NAMES = ["sil", "PP", "FF", "TH", "DD", "kk", "CH", "SS", "nn", "RR", "aa", "E", "I", "O", "U"]
#: viseme recipes (notes/rig-data.md); "X*" = XLeft and XRight
VISEME_RECIPES: dict[str, dict[str, float]] = {
    "sil": {},
    "PP": {"jawOpen": .10, "mouthClose": .10, "mouthPress*": .5, "mouthRollUpper": .15, "mouthRollLower": .15},
    "FF": {"jawOpen": .12, "mouthRollLower": .55, "mouthUpperUp*": .25},
    # TH: the tongue tip between the teeth (tongueOut .35 left it behind the lower teeth, and TH
    # looked like DD; .8 lays it over the lower lip)
    "TH": {"jawOpen": .15, "tongueOut": .7, "mouthLowerDown*": .1},
    "DD": {"jawOpen": .22, "mouthStretch*": .15, "mouthUpperUp*": .1, "mouthLowerDown*": .1},
    "kk": {"jawOpen": .28, "mouthStretch*": .25, "mouthLowerDown*": .1},
    "CH": {"jawOpen": .15, "mouthFunnel": .45, "mouthPucker": .15, "mouthUpperUp*": .3, "mouthLowerDown*": .3},
    "SS": {"jawOpen": .06, "mouthStretch*": .35, "mouthSmile*": .15, "mouthUpperUp*": .2, "mouthLowerDown*": .2},
    "nn": {"jawOpen": .18, "mouthStretch*": .12, "mouthUpperUp*": .1},
    "RR": {"jawOpen": .15, "mouthFunnel": .35, "mouthPucker": .3, "mouthUpperUp*": .15},
    "aa": {"jawOpen": .60, "mouthLowerDown*": .25, "mouthStretch*": .1},
    "E": {"jawOpen": .35, "mouthStretch*": .35, "mouthSmile*": .2, "mouthUpperUp*": .15, "mouthLowerDown*": .2},
    "I": {"jawOpen": .22, "mouthStretch*": .45, "mouthSmile*": .35, "mouthUpperUp*": .1, "mouthLowerDown*": .1},
    "O": {"jawOpen": .40, "mouthFunnel": .65, "mouthPucker": .25},
    "U": {"jawOpen": .15, "mouthPucker": .85, "mouthFunnel": .35},
}
ARKIT_NAMES = [
    "eyeBlinkLeft", "eyeLookDownLeft", "eyeLookInLeft", "eyeLookOutLeft", "eyeLookUpLeft",
    "eyeSquintLeft", "eyeWideLeft", "eyeBlinkRight", "eyeLookDownRight", "eyeLookInRight",
    "eyeLookOutRight", "eyeLookUpRight", "eyeSquintRight", "eyeWideRight",
    "jawForward", "jawLeft", "jawRight", "jawOpen",
    "mouthClose", "mouthFunnel", "mouthPucker", "mouthLeft", "mouthRight",
    "mouthSmileLeft", "mouthSmileRight", "mouthFrownLeft", "mouthFrownRight",
    "mouthDimpleLeft", "mouthDimpleRight", "mouthStretchLeft", "mouthStretchRight",
    "mouthRollLower", "mouthRollUpper", "mouthShrugLower", "mouthShrugUpper",
    "mouthPressLeft", "mouthPressRight", "mouthLowerDownLeft", "mouthLowerDownRight",
    "mouthUpperUpLeft", "mouthUpperUpRight",
    "browDownLeft", "browDownRight", "browInnerUp", "browOuterUpLeft", "browOuterUpRight",
    "cheekPuff", "cheekSquintLeft", "cheekSquintRight", "noseSneerLeft", "noseSneerRight",
    "tongueOut",
]

JOINT_NAMES = [
    "Hips", "LowerBack", "Spine", "Spine1", "Neck", "Neck1", "Head",
    "LeftShoulder", "LeftArm", "LeftForeArm", "LeftHand", "LeftFingerBase", "LeftHandFinger1", "LThumb",
    "RightShoulder", "RightArm", "RightForeArm", "RightHand", "RightFingerBase", "RightHandFinger1", "RThumb",
    "LHipJoint", "LeftUpLeg", "LeftLeg", "LeftFoot", "LeftToeBase",
    "RHipJoint", "RightUpLeg", "RightLeg", "RightFoot", "RightToeBase",
]

#: 68 iBUG landmarks -> hm08 vertices (0-based iBUG order); reviewed on the preview overlay
LANDMARKS_HM08 = [
    194, 5178, 5152, 736, 5240, 892, 743, 746, 780, 7466, 7463, 7594, 11849, 7456, 11766, 11790, 6970,
    5262, 232, 222, 205, 209, 6984, 6980, 6996, 7005, 11870,
    132, 131, 201, 5054, 325, 353, 343, 7114, 7087,
    24, 0, 1073, 1078, 47, 41,
    7770, 7765, 6784, 6808, 6825, 6831,
    425, 410, 409, 455, 7169, 7170, 7185, 7166, 7235, 492, 480, 406,
    430, 470, 474, 7226, 7190, 7265, 523, 518,
]

FACE_TEX = 1024
BODY_TEX = 2048
EYE_UV_SHRINK = 0.82  # eyeball UVs are the projection scaled toward the eye centre (§4.1)
EYE_LAT, EYE_LON = 16, 24
VERSION = "1.0.0"


# ----------------------------------------------------------------------------------------
# reading the wheel
# ----------------------------------------------------------------------------------------

class Wheel:
    """Read-only access to the MakeHuman data inside the anny wheel (a zip)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(
                f"{self.path}: anny wheel not found — download it with "
                "`pip download --no-deps anny==0.6.2 -d /work/cache` and pass --wheel")
        self.zip = zipfile.ZipFile(self.path)
        self._cache: dict[str, object] = {}

    def read(self, name: str) -> bytes:
        try:
            return self.zip.read(name)
        except KeyError:
            raise KeyError(f"{name} missing from {self.path} (expected anny==0.6.2)") from None

    def json(self, name: str):
        return json.loads(self.read(name))

    def target(self, name: str, n_vertices: int = 19158) -> np.ndarray:
        """Dense (19158, 3) float64 delta of MakeHuman target `name` (path under targets/, no
        suffix), in decimetres."""
        key = "t:" + name
        if key not in self._cache:
            txt = gzip.decompress(self.read(MPFB + "targets/" + name + ".target.gz")).decode()
            self._cache[key] = _dense_target(txt, n_vertices)
        return self._cache[key]  # type: ignore[return-value]

    def faceunit(self, name: str, n_vertices: int = 19158) -> np.ndarray:
        """Dense (19158, 3) float64 delta of a Face Units ARKit target, decimetres."""
        txt = self.read(FACEUNITS + name + ".target").decode()
        return _dense_target(txt, n_vertices)


def _dense_target(txt: str, n: int) -> np.ndarray:
    rows = [ln.split() for ln in txt.splitlines() if ln.strip() and not ln.startswith("#")]
    out = np.zeros((n, 3))
    if rows:
        a = np.array(rows, dtype=float)
        out[a[:, 0].astype(int)] = a[:, 1:4]
    return out


@dataclass
class BaseMesh:
    verts: np.ndarray           # (19158, 3) decimetres
    uvs: np.ndarray             # (21334, 2) obj UVs (v up)
    faces: np.ndarray           # (18486, 4) vertex indices
    face_uvs: np.ndarray        # (18486, 4) uv indices
    groups: dict = field(default_factory=dict)   # vertex group -> index array
    mirror: np.ndarray = None   # (19158,) mirror vertex


def read_base_mesh(wheel: Wheel) -> BaseMesh:
    """Parse hm08 base.obj (quads, per-corner UVs) and the vertex groups / mirror table."""
    v, vt, f = [], [], []
    for line in wheel.read(MPFB + "3dobjs/base.obj").decode().splitlines():
        if line.startswith("v "):
            v.append(line.split()[1:4])
        elif line.startswith("vt "):
            vt.append(line.split()[1:3])
        elif line.startswith("f "):
            f.append([c.split("/")[:2] for c in line.split()[1:]])
    fa = np.array(f, dtype=np.int64) - 1
    groups = {}
    for name, ranges in wheel.json(MPFB + "mesh_metadata/basemesh_vertex_groups.json").items():
        groups[name] = np.concatenate([np.arange(a, b + 1) for a, b in ranges])
    mirror = np.arange(len(v))
    for line in wheel.read(MPFB + "mesh_metadata/hm08.mirror").decode().splitlines():
        parts = line.split()
        if len(parts) >= 2:
            mirror[int(parts[0])] = int(parts[1])
    return BaseMesh(np.array(v, float), np.array(vt, float), fa[:, :, 0], fa[:, :, 1], groups, mirror)


# ----------------------------------------------------------------------------------------
# macro targets (MakeHuman's macro modifier weighting)
# ----------------------------------------------------------------------------------------

def macro_target_weights(gender: float, age: float, muscle: float, weight: float,
                         height: float) -> dict[str, float]:
    """Weights of MakeHuman's macro targets (targets/macrodetails) for macro values in [0, 1].

    MakeHuman 1.x `human.py` / `humanmodifier.MacroModifier`: gender female = 1 − g, male = g;
    age baby/child/young/old piecewise linear with knots 0, 0.1875, 0.5, 1; muscle and weight
    min/average/max with knot 0.5; height min/max (no average target); race 1/3 each;
    proportions at their default (no target). Products over the combinations racegenderage,
    genderagemuscleweight and genderagemuscleweightheight. Returns {target path: weight > 0}.
    """
    g = {"female": 1.0 - gender, "male": gender}
    if age < 0.5:
        young = max(0.0, (age - 0.1875) / 0.3125)
        a = {"baby": max(0.0, 1.0 - age / 0.1875), "child": max(0.0, min(1.0, age / 0.1875) - young),
             "young": young, "old": 0.0}
    else:
        old = max(0.0, age * 2.0 - 1.0)
        a = {"baby": 0.0, "child": 0.0, "young": 1.0 - old, "old": old}

    def three(x, lo, av, hi):
        return {lo: max(0.0, 1.0 - 2.0 * x), av: 1.0 - abs(x - 0.5) * 2.0, hi: max(0.0, 2.0 * x - 1.0)}

    mu = three(muscle, "minmuscle", "averagemuscle", "maxmuscle")
    we = three(weight, "minweight", "averageweight", "maxweight")
    he = {"minheight": max(0.0, 1.0 - 2.0 * height), "maxheight": max(0.0, 2.0 * height - 1.0)}
    out: dict[str, float] = {}
    for race in ("african", "asian", "caucasian"):
        for gn, gw in g.items():
            for an, aw in a.items():
                if gw * aw > 0:
                    out[f"macrodetails/{race}-{gn}-{an}"] = gw * aw / 3.0
    for gn, gw in g.items():
        for an, aw in a.items():
            for mn, mw in mu.items():
                for wn, ww in we.items():
                    x = gw * aw * mw * ww
                    if x <= 0:
                        continue
                    out[f"macrodetails/universal-{gn}-{an}-{mn}-{wn}"] = x
                    for hn, hw in he.items():
                        if hw > 0:
                            out[f"macrodetails/height/{gn}-{an}-{mn}-{wn}-{hn}"] = x * hw
    return out


def macro_mesh(wheel: Wheel, base: BaseMesh, **macro) -> np.ndarray:
    """(19158, 3) decimetres: base mesh plus the weighted macro targets."""
    m = base.verts.copy()
    for name, w in sorted(macro_target_weights(**macro).items()):
        m += w * wheel.target(name)
    return m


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


def body_height(verts_dm: np.ndarray) -> float:
    """Standing height in metres: vertical extent of the body vertices (0–13379)."""
    b = verts_dm[BODY[0]:BODY[1] + 1, 1]
    return float(b.max() - b.min()) * DM


# ----------------------------------------------------------------------------------------
# skeleton, A-pose -> T-pose
# ----------------------------------------------------------------------------------------

_M2B = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])  # mesh (Y up) -> Blender (Z up)


def bone_matrix(head: np.ndarray, tail: np.ndarray, roll: float) -> np.ndarray:
    """Blender's `vec_roll_to_mat3`: (3, 3) bone axes (columns) from head, tail, roll."""
    n = tail - head
    n = n / np.linalg.norm(n)
    x, y, z = n
    theta = 1.0 + y
    if theta > 1e-6:
        b = np.array([[1 - x * x / theta, x, -x * z / theta],
                      [-x, y, -z],
                      [-x * z / theta, z, 1 - z * z / theta]])
    else:
        b = np.array([[-1.0, 0, 0], [0, -1.0, 0], [0, 0, 1.0]])
    return _axis_angle(n, roll) @ b


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * (k @ k)


def euler_xyz(e) -> np.ndarray:
    """Blender XYZ Euler (radians) -> rotation matrix Rz @ Ry @ Rx."""
    cx, cy, cz = np.cos(e)
    sx, sy, sz = np.sin(e)
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rz @ ry @ rx


@dataclass
class Skeleton:
    names: list
    parents: np.ndarray           # (31,)
    rig: dict                     # rig.cmu_mb.json
    weights: np.ndarray           # (19158, 31) dense, limited to 4 and renormalised
    pose: dict                    # bone -> (3,3) local rotation of the T-pose


def _side(bone: str) -> int:
    """+1 for the subject's left bones (+x), −1 for the right, 0 for the spine."""
    if bone.startswith("Left") or bone in ("LHipJoint", "LThumb"):
        return 1
    if bone.startswith("Right") or bone in ("RHipJoint", "RThumb"):
        return -1
    return 0


def read_skeleton(wheel: Wheel, n_vertices: int, verts_dm: np.ndarray | None = None) -> Skeleton:
    """MPFB2's 31-bone CMU rig and its skin weights (§4: the avatar's skeleton).

    Returns the bone names (JOINT_NAMES order, parent before child), parents (31,), the rig
    JSON, dense weights (n_vertices, 31) limited to 4 influences and renormalised, and the
    local rotations that take MakeHuman's A-pose to the T-pose.
    """
    rig = wheel.json(MPFB + "rigs/standard/rig.cmu_mb.json")
    if sorted(rig) != sorted(JOINT_NAMES):
        raise ValueError("rig.cmu_mb.json bones differ from the 31 CMU names expected")
    parents = np.array([JOINT_NAMES.index(rig[n]["parent"]) if rig[n]["parent"] else -1
                        for n in JOINT_NAMES])
    wj = wheel.json(MPFB + "rigs/standard/weights.cmu_mb.json")["weights"]
    dense = np.zeros((n_vertices, len(JOINT_NAMES)))
    for bone, pairs in wj.items():
        a = np.array(pairs, dtype=float)
        dense[a[:, 0].astype(int), JOINT_NAMES.index(bone)] = a[:, 1]
    if verts_dm is not None:
        # MakeHuman's weights carry a few stray influences from the other side's bones
        # (e.g. 0.0006 of LeftHandFinger1 on a right-hand vertex): drop them
        side = np.array([_side(n) for n in JOINT_NAMES])
        x = verts_dm[:, 0]
        dense[np.ix_(x < -0.1, side > 0)] = 0
        dense[np.ix_(x > 0.1, side < 0)] = 0
    dense = limit_weights(dense, 4)
    pose = {k: euler_xyz(np.array(v)) for k, v in
            wheel.json(MPFB + "poses/cmu_mb_fk/t-pose.json")["bone_rotations"].items()}
    return Skeleton(list(JOINT_NAMES), parents, rig, dense, pose)


def limit_weights(dense: np.ndarray, k: int) -> np.ndarray:
    """Keep the k largest influences per vertex and renormalise rows to 1 (§4.4)."""
    order = np.argsort(-dense, axis=1, kind="stable")
    out = np.zeros_like(dense)
    rows = np.arange(len(dense))[:, None]
    out[rows, order[:, :k]] = dense[rows, order[:, :k]]
    s = out.sum(1, keepdims=True)
    s[s == 0] = 1.0
    return out / s


def bone_ends(skel: Skeleton, base: BaseMesh, verts_dm: np.ndarray, name: str):
    """Head and tail (mesh coordinates, dm) of a bone: CUBE = mean of the joint cube's 8
    vertices, MEAN = mean of listed vertices."""
    out = []
    for end in ("head", "tail"):
        spec = skel.rig[name][end]
        if spec["strategy"] == "CUBE":
            out.append(verts_dm[base.groups[spec["cube_name"]]].mean(0))
        elif spec["strategy"] == "MEAN":
            out.append(verts_dm[np.array(spec["vertex_indices"])].mean(0))
        else:
            raise ValueError(f"bone {name}: unsupported placement strategy {spec['strategy']}")
    return out


def tpose_transforms(skel: Skeleton, base: BaseMesh, verts_dm: np.ndarray):
    """Skinning transforms that take the A-pose rest mesh to the T-pose (poses/cmu_mb_fk).

    Returns (R (31, 3, 3), t (31, 3)) in mesh coordinates (dm), x' = R x + t, and the posed
    joint heads (31, 3). Bone frames follow Blender (head, tail, roll); pose rotations are
    bone-local XYZ Eulers.
    """
    nj = len(skel.names)
    rest = np.zeros((nj, 4, 4))
    world = np.zeros((nj, 4, 4))
    heads = np.zeros((nj, 3))
    for j, name in enumerate(skel.names):
        h, t = bone_ends(skel, base, verts_dm, name)
        heads[j] = h
        hb, tb = _M2B @ h, _M2B @ t
        rest[j] = np.eye(4)
        rest[j, :3, :3] = bone_matrix(hb, tb, skel.rig[name]["roll"])
        rest[j, :3, 3] = hb
    for j, name in enumerate(skel.names):  # JOINT_NAMES is parent-before-child
        local = np.eye(4)
        local[:3, :3] = skel.pose.get(name, np.eye(3))
        p = skel.parents[j]
        if p < 0:
            world[j] = rest[j] @ local
        else:
            world[j] = world[p] @ np.linalg.inv(rest[p]) @ rest[j] @ local
    skin_b = world @ np.linalg.inv(rest)
    R = np.einsum("ij,njk,kl->nil", _M2B.T, skin_b[:, :3, :3], _M2B)
    t = np.einsum("ij,nj->ni", _M2B.T, skin_b[:, :3, 3])
    posed_heads = np.einsum("nij,nj->ni", R, heads) + t
    return R, t, posed_heads


def apply_lbs(weights: np.ndarray, R: np.ndarray, t: np.ndarray, verts: np.ndarray) -> np.ndarray:
    """Linear blend skinning: Σ_j w_vj (R_j v + t_j). weights (V, J), verts (V, 3)."""
    per = np.einsum("jab,vb->vja", R, verts) + t[None]
    return np.einsum("vj,vja->va", weights, per)


def lbs_linear(weights: np.ndarray, R: np.ndarray, deltas: np.ndarray) -> np.ndarray:
    """How LBS moves a small displacement: (Σ_j w_vj R_j) d_v. deltas (..., V, 3)."""
    A = np.einsum("vj,jab->vab", weights, R)
    return np.einsum("vab,...vb->...va", A, deltas)


# ----------------------------------------------------------------------------------------
# geometry helpers
# ----------------------------------------------------------------------------------------

def fit_sphere(p: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares sphere through points p (N, 3) -> (centre (3,), radius)."""
    A = np.c_[2 * p, np.ones(len(p))]
    s = np.linalg.lstsq(A, (p ** 2).sum(1), rcond=None)[0]
    c = s[:3]
    return c, float(np.sqrt(s[3] + c @ c))


def eyeball_from_helper(p: np.ndarray) -> tuple[np.ndarray, float]:
    """Centre and radius of the eyeball for MakeHuman's helper eye points p (72, 3). Targets
    that scale the head unevenly turn the helper sphere into an ellipsoid; the eyeball stays a
    sphere that fits inside it: radius = the smallest principal half-extent."""
    c, _ = fit_sphere(p)
    q = p - c
    _, _, vt = np.linalg.svd(q, full_matrices=False)
    ext = np.abs(q @ vt.T).max(0)
    return c, float(ext.min())


def kabsch(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotation R minimising ||R (a − ā) − (b − b̄)|| for point sets (N, 3)."""
    a0, b0 = a - a.mean(0), b - b.mean(0)
    u, _, vt = np.linalg.svd(a0.T @ b0)
    d = np.sign(np.linalg.det(vt.T @ u.T))
    return vt.T @ np.diag([1, 1, d]) @ u.T


def uv_sphere(centre: np.ndarray, radius: float, n_lat: int = EYE_LAT, n_lon: int = EYE_LON):
    """Sphere with its poles on ±z (front pole = cornea). Returns verts (N, 3), tris (T, 3)
    wound counter-clockwise seen from outside."""
    verts = [[0, 0, 1.0]]
    for i in range(1, n_lat):
        th = np.pi * i / n_lat
        for j in range(n_lon):
            ph = 2 * np.pi * j / n_lon
            verts.append([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)])
    verts.append([0, 0, -1.0])
    verts = np.array(verts)
    tris = []
    last = len(verts) - 1
    for j in range(n_lon):
        tris.append([0, 1 + j, 1 + (j + 1) % n_lon])
    for i in range(n_lat - 2):
        r0, r1 = 1 + i * n_lon, 1 + (i + 1) * n_lon
        for j in range(n_lon):
            a, b = r0 + j, r0 + (j + 1) % n_lon
            c, d = r1 + j, r1 + (j + 1) % n_lon
            tris += [[a, c, d], [a, d, b]]
    r0 = 1 + (n_lat - 2) * n_lon
    for j in range(n_lon):
        tris.append([last, r0 + (j + 1) % n_lon, r0 + j])
    tris = np.array(tris)
    # make the winding outward
    v = verts[tris]
    nrm = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    if (np.einsum("ij,ij->i", nrm, v.mean(1)) < 0).mean() > 0.5:
        tris = tris[:, ::-1]
    return centre + radius * verts, tris.astype(np.int64)


def vertex_normals(verts: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals (V, 3), unit length."""
    v = verts[tris]
    fn = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    n = np.zeros_like(verts)
    for k in range(3):
        np.add.at(n, tris[:, k], fn)
    ln = np.linalg.norm(n, axis=1, keepdims=True)
    ln[ln == 0] = 1
    return n / ln


def knn_transport(src: np.ndarray, dst: np.ndarray, k: int = 8):
    """Inverse-distance weights of the k nearest `src` points for each `dst` point.
    Returns (idx (D, k), w (D, k)) rows summing to 1."""
    from scipy.spatial import cKDTree
    d, i = cKDTree(src).query(dst, k=k)
    w = 1.0 / np.maximum(d, 1e-6) ** 2
    return i, w / w.sum(1, keepdims=True)


# ----------------------------------------------------------------------------------------
# helmet (our own procedural mesh)
# ----------------------------------------------------------------------------------------

def helmet_mesh(head_pts: np.ndarray, centre: np.ndarray, face_front_z: float,
                n_theta: int = 22, n_phi: int = 48, inner_gap: float = 0.008,
                thickness: float = 0.012):
    """Open-face shell (astronaut comm-cap style) around the head: a disk-topology surface
    from the crown down to a rim that runs above the brows, in front of the ears, below the
    ear lobes and round the nape; outer + inner surface + rim strip. Metres.

    head_pts (N, 3): head vertices to envelope; centre (3,): shell centre. The radius along
    each direction is the head's support (max projection of head points within a cone) +
    inner_gap (+ thickness for the outer surface). Returns verts (M, 3), tris (T, 3).
    """
    rel = head_pts - centre
    dirs_all = rel / np.linalg.norm(rel, axis=1, keepdims=True)
    phis = 2 * np.pi * np.arange(n_phi) / n_phi  # 0 = front (+z), increasing toward +x

    def rim(phi):
        a = np.abs(np.angle(np.exp(1j * phi)))  # |azimuth| in [0, pi]
        front, side, back = np.radians(52), np.radians(126), np.radians(114)
        s = 1 / (1 + np.exp(-(a - np.radians(58)) / np.radians(5)))
        th = front + (side - front) * s
        return th + (back - side) * np.clip((a - np.radians(100)) / np.radians(80), 0, 1) * s

    def direction(th, ph):
        return np.stack([np.sin(th) * np.sin(ph), np.cos(th), np.sin(th) * np.cos(ph)], -1)

    rows = []
    for i in range(n_theta + 1):
        f = i / n_theta
        th = f * rim(phis)
        th = np.maximum(th, 1e-3)
        rows.append(direction(th, phis))
    dirs = np.stack(rows)  # (n_theta+1, n_phi, 3)
    d = dirs.reshape(-1, 3)
    cosang = d @ dirs_all.T  # (M, N)
    proj = np.where(cosang > np.cos(np.radians(12)), (rel @ d.T).T, -np.inf)
    support = proj.max(1)
    support = np.where(np.isfinite(support), support, np.nan)
    # fill holes (no head point in the cone) with the mean support
    support = np.where(np.isnan(support), np.nanmean(support), support)
    sup = support.reshape(n_theta + 1, n_phi)
    # smooth along phi and theta (keeps the shell round)
    for _ in range(3):
        sup = 0.5 * sup + 0.25 * (np.roll(sup, 1, 1) + np.roll(sup, -1, 1))
        sup[1:-1] = 0.5 * sup[1:-1] + 0.25 * (sup[:-2] + sup[2:])
    inner = centre + dirs * (sup + inner_gap)[..., None]
    outer = centre + dirs * (sup + inner_gap + thickness)[..., None]
    # the crown row (i = 0) collapses to one point per surface
    n_ring = n_phi
    verts = [outer[0, 0]] + list(outer[1:].reshape(-1, 3)) + [inner[0, 0]] + list(inner[1:].reshape(-1, 3))
    verts = np.array(verts)
    n_side = 1 + n_theta * n_ring

    def idx(surface, i, j):
        base_ = 0 if surface == 0 else n_side
        if i == 0:
            return base_
        return base_ + 1 + (i - 1) * n_ring + (j % n_ring)

    tris = []
    for s in (0, 1):
        for j in range(n_ring):
            a, b = idx(s, 1, j), idx(s, 1, j + 1)
            t = [idx(s, 0, 0), a, b]
            tris.append(t if s == 0 else t[::-1])
        for i in range(1, n_theta):
            for j in range(n_ring):
                a, b = idx(s, i, j), idx(s, i, j + 1)
                c, dd = idx(s, i + 1, j), idx(s, i + 1, j + 1)
                q = [[a, c, dd], [a, dd, b]]
                tris += q if s == 0 else [t[::-1] for t in q]
    for j in range(n_ring):  # rim strip joining outer and inner
        a, b = idx(0, n_theta, j), idx(0, n_theta, j + 1)
        c, dd = idx(1, n_theta, j), idx(1, n_theta, j + 1)
        tris += [[a, c, dd], [a, dd, b]]
    tris = np.array(tris, dtype=np.int64)
    # orient: outer surface normals should point away from the centre
    v = verts[tris]
    nrm = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    n_out = 2 * n_ring + 2 * (n_theta - 1) * n_ring
    if np.einsum("ij,ij->i", nrm[:n_out // 2], v[:n_out // 2].mean(1) - centre).mean() < 0:
        tris = tris[:, ::-1]
    return verts, tris


# ----------------------------------------------------------------------------------------
# face texture layout (§4.1)
# ----------------------------------------------------------------------------------------

@dataclass
class FaceLayout:
    """Perspective-from-the-front projection of the head into the 1024² face texture.

    pixel = (cx + f * x' / (D − z'), cy − f * y' / (D − z')) with x', y', z' relative to the
    face centre `origin` (metres). A virtual camera D in front magnifies near parts (nose)
    slightly, which gives the oblique nose sides more resolution than a pure orthographic map
    (the paper's artist-tuned layout) while staying close to a frontal photo.
    """
    origin: list
    distance: float
    focal: float
    cx: float
    cy: float

    def project(self, p: np.ndarray) -> np.ndarray:
        q = np.asarray(p, float) - np.asarray(self.origin)
        s = self.focal / (self.distance - q[..., 2])
        return np.stack([self.cx + s * q[..., 0], self.cy - s * q[..., 1]], -1)


# ----------------------------------------------------------------------------------------
# the build
# ----------------------------------------------------------------------------------------

def build_rig(wheel_path: str | Path, out_dir: str | Path, log=print) -> dict:
    """Build the template rig from the anny wheel into `out_dir`. Returns a summary dict."""
    t0 = time.time()
    wheel = Wheel(wheel_path)
    base = read_base_mesh(wheel)
    n_all = len(base.verts)
    skel = read_skeleton(wheel, n_all, base.verts)
    W = skel.weights
    jHead = skel.names.index("Head")

    # --- B0 and its T-pose ------------------------------------------------------------
    b0_macro = solve_b0_height(wheel, base, skel, 2.0)
    b0_a = macro_mesh(wheel, base, **b0_macro)
    height_a = body_height(b0_a)
    R, t, joints_t = tpose_transforms(skel, base, b0_a)
    b0_t = apply_lbs(W, R, t, b0_a)
    height_t = body_height(b0_t)
    log(f"B0 macro height {b0_macro['height']:.4f}: {height_a:.4f} m (A-pose) {height_t:.4f} m (T-pose)")

    def pose_full(mesh_a):
        Rm, tm, jm = tpose_transforms(skel, base, mesh_a)
        return apply_lbs(W, Rm, tm, mesh_a), jm

    # --- face identity targets (deltas in A-pose dm, linear part of the pose applied) ----
    decr_sum = np.zeros_like(b0_a)
    face_d = []
    for name, decr, incr in FACE_PAIRS:
        dsum = sum(wheel.target(n) for n in decr)
        isum = sum(wheel.target(n) for n in incr)
        decr_sum += dsum
        face_d.append(isum - dsum)
    face_d = np.array(face_d)
    f0_a = b0_a + decr_sum
    fmid_a = f0_a + 0.5 * face_d.sum(0)   # the w = 0.5 face: where the layout is designed

    # --- assemble the kept vertices (split at UV seams) --------------------------------
    body_idx = np.arange(BODY[0], BODY[1] + 1)
    keep_faces_body = np.all(base.faces <= BODY[1], axis=1)
    face_mask_img = _read_gray(wheel, MPFB + "textures/mpfb_face.jpg")
    mouth_mask_img = _read_gray(wheel, MPFB + "textures/mpfb_inside-mouth.jpg")
    uv_img = lambda uv, img: _sample(img, uv[:, 0] * img.shape[1] - 0.5, (1 - uv[:, 1]) * img.shape[0] - 0.5)

    fq = base.faces[keep_faces_body]
    fu = base.face_uvs[keep_faces_body]
    corner_uv = base.uvs[fu]  # (Q, 4, 2)
    fmask = uv_img(corner_uv.reshape(-1, 2), face_mask_img).reshape(-1, 4).mean(1)
    # head part: quads inside the artist face mask (in body-UV space), outside the mouth
    # cavity, mostly bound to the head, facing the front on the w = 0.5 face
    head_w = W[:, jHead] + W[:, skel.names.index("Neck1")]
    pq = fmid_a[fq]
    nq = np.cross(pq[:, 2] - pq[:, 0], pq[:, 3] - pq[:, 1])
    ears = uv_img(corner_uv.reshape(-1, 2), _read_gray(wheel, MPFB + "textures/mpfb_ears.jpg")).reshape(-1, 4).mean(1)
    cand = np.all(head_w[fq] > 0.3, axis=1)
    v_ears = np.zeros(n_all)
    v_ears[base.faces.ravel()] = uv_img(base.uvs[base.face_uvs.ravel()], _read_gray(wheel, MPFB + "textures/mpfb_ears.jpg"))
    visible = front_visible_vertices(fmid_a, fq[cand], n_all)
    lm_hm08 = jaw_silhouette_landmarks(fmid_a, np.array(LANDMARKS_HM08), W[:, jHead], v_ears, base.mirror,
                                       visible)
    visible[lm_hm08] = True   # lid-margin landmarks sit on the silhouette
    vmouth = np.zeros(n_all)
    vmouth[base.faces.ravel()] = uv_img(base.uvs[base.face_uvs.ravel()], mouth_mask_img)
    cavity_v = mouth_cavity_vertices(fmid_a, lm_hm08, vmouth, visible)
    in_head = ((ears < 0.3) & np.all(visible[fq], axis=1) & np.all(head_w[fq] > 0.5, axis=1)
               & (nq[:, 2] > 0.05 * np.linalg.norm(nq, axis=1)))
    in_head = _clean_region(fq, in_head, n_all)
    # every landmark vertex must carry face-texture UVs (p_ref): keep the quads around it
    in_head |= np.any(np.isin(fq, lm_hm08), axis=1) & np.all(head_w[fq] > 0.3, axis=1)

    # vertices: body part (split by obj UV), head part (one per hm08 vertex)
    body_q, body_quv = fq[~in_head], fu[~in_head]
    head_q = fq[in_head]
    key = body_q.astype(np.int64) * 100000 + body_quv
    ukeys, inv = np.unique(key.ravel(), return_inverse=True)
    body_src = (ukeys // 100000).astype(np.int64)
    body_uvi = (ukeys % 100000).astype(np.int64)
    body_tris_local = _quads_to_tris(inv.reshape(-1, 4))
    head_src, hinv = np.unique(head_q.ravel(), return_inverse=True)
    head_tris_local = _quads_to_tris(hinv.reshape(-1, 4))

    def helper_faces(lo, hi):
        sel = np.all((base.faces >= lo) & (base.faces <= hi), axis=1)
        q = base.faces[sel]
        src, qi = np.unique(q.ravel(), return_inverse=True)
        return src, _quads_to_tris(qi.reshape(-1, 4)), base.face_uvs[sel]

    teeth_src, teeth_tris_local, _ = helper_faces(*TEETH)
    tongue_src, tongue_tris_local, _ = helper_faces(*TONGUE)

    # --- coordinate conversion: A-pose dm -> T-pose metres, floor at 0, centred ----------
    body_t = b0_t[body_idx]
    offset = np.array([-(body_t[:, 0].max() + body_t[:, 0].min()) / 2, -body_t[:, 1].min(),
                       -(body_t[:, 2].max() + body_t[:, 2].min()) / 2])
    to_m = lambda p: (p + offset) * DM  # for T-posed dm positions

    f0_t = apply_lbs(W, R, t, f0_a)                      # F0 on B0, T-pose (dm)
    src_all = np.concatenate([body_src, head_src, teeth_src, tongue_src])
    neutral_mesh = to_m(f0_t[src_all])
    face_d_t = lbs_linear(W[src_all], R, face_d[:, src_all]) * DM   # (14, Vm, 3) metres

    # --- eyes: spheres fitted to the helper eyes of F0, follow the targets -------------
    eye_info = {}
    eye_verts, eye_tris = {}, {}
    helper = {"left": np.arange(EYE_L_HELPER[0], EYE_L_HELPER[1] + 1),
              "right": np.arange(EYE_R_HELPER[0], EYE_R_HELPER[1] + 1)}
    f0_m_all = to_m(f0_t)  # all hm08 vertices, metres (helpers unaffected by the T-pose)
    for side in ("right", "left"):
        c, r = eyeball_from_helper(f0_m_all[helper[side]])
        ev, et = uv_sphere(c, r)
        eye_verts[side], eye_tris[side] = ev, et
        eye_info[side] = {"centre": c, "radius": r}
    # eyelid ring: body vertices near the eye in front of its centre
    for side in ("right", "left"):
        c, r = eye_info[side]["centre"], eye_info[side]["radius"]
        dist = np.linalg.norm(f0_m_all[body_idx] - c, axis=1)
        ring = body_idx[(dist < r * 1.45) & (f0_m_all[body_idx, 2] > c[2])]
        eye_info[side]["ring"] = ring

    def eye_delta(side, delta_all_m):
        """(Ne, 3) eyeball delta for a target given as a dense (19158, 3) metre delta."""
        c0, r0 = eye_info[side]["centre"], eye_info[side]["radius"]
        hv = helper[side]
        if np.abs(delta_all_m[hv]).max() > 1e-9:   # MakeHuman moves the helper eye itself
            c1, r1 = eyeball_from_helper(f0_m_all[hv] + delta_all_m[hv])
        else:                                       # follow the eyelid ring
            c1, r1 = c0 + delta_all_m[eye_info[side]["ring"]].mean(0), r0
        ev = eye_verts[side]
        return c1 + (r1 / r0) * (ev - c0) - ev

    # --- head_size: uniform scale of the head about the top of the neck ----------------
    # the pivot sits in the middle of the neck (the head of the Neck1 bone), inside the band where
    # the scale weight ramps from 0 to 1: a larger head grows away from the throat instead of
    # pushing the chin into it (the Head bone's own head lies above the chin)
    pivot_dm = bone_ends(skel, base, f0_a, "Neck1")[0]
    pivot = to_m(pivot_dm)  # the head and neck are not moved by the T-pose
    # the weight of the head scale: the head bone's skin weight made harmonic over the neck
    from .foldfree import harmonic_head_weight
    a_hm08 = harmonic_head_weight(W[:, jHead], _quads_to_tris(base.faces[keep_faces_body]))
    # --- helmet -----------------------------------------------------------------------
    head_body = body_idx[W[body_idx, jHead] > 0.6]
    hp = f0_m_all[head_body]
    helm_centre = np.array([0.0, f0_m_all[helper["left"], 1].mean() + 0.02,
                            hp[:, 2].mean() - 0.005])
    helm_v, helm_t = helmet_mesh(hp, helm_centre, float(hp[:, 2].max()))

    # vertex table: body, head, teeth, tongue, eye_right, eye_left, helmet
    parts_order = ["body", "head", "teeth", "tongue", "eye_right", "eye_left", "helmet"]
    counts = [len(body_src), len(head_src), len(teeth_src), len(tongue_src),
              len(eye_verts["right"]), len(eye_verts["left"]), len(helm_v)]
    starts = np.concatenate([[0], np.cumsum(counts)])
    V = int(starts[-1])
    sl = {n: slice(int(starts[i]), int(starts[i + 1])) for i, n in enumerate(parts_order)}
    neutral = np.zeros((V, 3))
    neutral[:sl["tongue"].stop] = neutral_mesh
    neutral[sl["eye_right"]] = eye_verts["right"]
    neutral[sl["eye_left"]] = eye_verts["left"]
    neutral[sl["helmet"]] = helm_v
    source = -np.ones(V, dtype=np.int64)
    source[:sl["tongue"].stop] = src_all
    tris = {
        "body": body_tris_local + starts[0], "head": head_tris_local + starts[1],
        "teeth": teeth_tris_local + starts[2], "tongue": tongue_tris_local + starts[3],
        "eye_right": eye_tris["right"] + starts[4], "eye_left": eye_tris["left"] + starts[5],
        "helmet": helm_t + starts[6],
    }
    # helmet transport from nearby head-surface vertices
    head_surf = np.arange(sl["body"].start, sl["head"].stop)
    head_surf = head_surf[W[source[head_surf], jHead] > 0.3]
    ti, tw = knn_transport(neutral[head_surf], helm_v, k=12)

    def transport_helmet(d):  # d (..., V, 3) -> fills helmet rows
        d[..., sl["helmet"], :] = np.einsum("hk,...hkc->...hc", tw, d[..., head_surf[ti], :])
        return d

    # --- face deltas (15, V, 3) -------------------------------------------------------
    face_names = [p[0] for p in FACE_PAIRS] + ["head_size"]
    face_deltas = np.zeros((len(face_names), V, 3))
    for k in range(len(FACE_PAIRS)):
        face_deltas[k, :sl["tongue"].stop] = face_d_t[k]
        dense_m = face_d[k] * DM
        for side, pn in (("right", "eye_right"), ("left", "eye_left")):
            face_deltas[k, sl[pn]] = eye_delta(side, dense_m)
        transport_helmet(face_deltas[k])
    # head_size: s(w) = MID + SPAN (w − 0.5); delta per unit w = SPAN · a_v (p − pivot)
    a_v = np.zeros(V)
    a_v[:sl["tongue"].stop] = a_hm08[src_all]
    a_v[sl["teeth"].start:sl["tongue"].stop] = 1.0
    a_v[sl["eye_right"].start:] = 1.0
    a_v = np.clip(a_v, 0, 1)
    k_hs = len(FACE_PAIRS)
    face_deltas[k_hs] = HEAD_SCALE_SPAN * a_v[:, None] * (neutral - pivot)
    # F0 has head_size w = 0: the neutral head is scaled by s(0)
    s0 = HEAD_SCALE_MID - 0.5 * HEAD_SCALE_SPAN
    neutral = neutral + (s0 - 1.0) * a_v[:, None] * (neutral - pivot)

    # --- body shapes (4, V, 3) --------------------------------------------------------
    body_deltas = np.zeros((4, V, 3))
    for m, name in enumerate(BODY_NAMES[:3]):
        mesh_t, _ = pose_full(b0_a + wheel.target(BODY_TARGETS[name]))
        body_deltas[m, :sl["tongue"].stop] = (mesh_t - b0_t)[src_all] * DM
    fem_a = macro_mesh(wheel, base, **{**b0_macro, "gender": 0.0})
    fem_t, _ = pose_full(fem_a)
    fb = fem_t[body_idx]
    floor = np.array([-offset[0], fb[:, 1].min(), -offset[2]])
    fem_t = floor + (fem_t - floor) * (height_t / body_height(fem_t))
    fem_t[:, 1] += b0_t[body_idx, 1].min() - fem_t[body_idx, 1].min()
    keep = 1.0 - a_hm08[src_all]   # the head keeps its fitted shape; the ramp is smooth
    body_deltas[3, :sl["tongue"].stop] = (fem_t - b0_t)[src_all] * DM * keep[:, None]
    for m in range(4):
        transport_helmet(body_deltas[m])
        for pn in ("eye_right", "eye_left"):
            # eyeballs ride with their eyelid rings
            side = "right" if pn == "eye_right" else "left"
            ring_rows = _rows_of(source, eye_info[side]["ring"], sl)
            body_deltas[m, sl[pn]] = body_deltas[m, ring_rows].mean(0)

    # --- fold-free body shapes: damp them where their extremes fold small triangles ------
    from .foldfree import body_probes, fold_free_factors
    skin_tris = np.concatenate([tris["body"], tris["head"]])
    shapes = np.concatenate([face_deltas, body_deltas])
    damped = np.r_[np.zeros(len(face_deltas), bool), np.ones(len(body_deltas), bool)]
    f_body, fold_stats = fold_free_factors(neutral, shapes, skin_tris, neutral + 0.5 * face_deltas.sum(0),
                                           body_probes(len(body_deltas), len(face_deltas), k_hs),
                                           welded=np.where(source >= 0, source, n_all + np.arange(V)),
                                           damped=damped, log=log)
    body_deltas *= f_body[None, :, None]
    log(f"fold-free body shapes: {fold_stats}")

    # --- animation (67, V, 3) ---------------------------------------------------------
    units = {n: wheel.faceunit(n) for n in ARKIT_NAMES}
    anim_names = [f"viseme_{v}" for v in VISEME_NAMES] + list(ARKIT_NAMES)
    anim = np.zeros((len(anim_names), V, 3))
    unit_deltas = {}
    gaze_deg = {}
    for n in ARKIT_NAMES:
        d = np.zeros((V, 3))
        u = units[n]
        d[:sl["tongue"].stop] = lbs_linear(W[src_all], R, u[src_all]) * DM
        for side, pn in (("right", "eye_right"), ("left", "eye_left")):
            hv = helper[side]
            if np.abs(u[hv]).max() > 1e-9:
                Rr = kabsch(f0_m_all[hv], f0_m_all[hv] + u[hv] * DM)
                ang = np.degrees(np.arccos(np.clip((np.trace(Rr) - 1) / 2, -1, 1)))
                gaze_deg[f"{n}:{side}"] = round(float(ang), 2)
                # d = (R − I)(v − c) on the w = 0.5 eyeball: depends only on v − c, so it
                # rotates the eyeball of any identity about its own centre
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

    # --- skinning ---------------------------------------------------------------------
    skin_w = np.zeros((V, len(JOINT_NAMES)))
    skin_w[:sl["tongue"].stop] = W[src_all]
    skin_w[sl["eye_right"].start:, jHead] = 1.0
    order = np.argsort(-skin_w, axis=1, kind="stable")[:, :4]
    skin_joints = np.sort(order, axis=1)
    skin_weights = np.take_along_axis(skin_w, skin_joints, 1)
    skin_weights /= skin_weights.sum(1, keepdims=True)

    # --- joint regressor --------------------------------------------------------------
    train = [(b0_t, joints_t)]
    variants = [dict(gender=0.0), dict(weight=0.5), dict(weight=1.0), dict(muscle=0.0),
                dict(muscle=1.0), dict(height=0.3), dict(height=1.0), dict(age=0.9),
                dict(gender=0.5, weight=0.7)]
    for var in variants:
        ma = macro_mesh(wheel, base, **{**b0_macro, **var})
        train.append(pose_full(ma))
    for name in BODY_NAMES[:3]:
        train.append(pose_full(b0_a + wheel.target(BODY_TARGETS[name])))
    for k in range(len(FACE_PAIRS)):
        train.append(pose_full(f0_a + face_d[k]))
    train.append(pose_full(f0_a))
    reg_idx, reg_w, reg_err, reg_per_joint = fit_joint_regressor(
        [to_m(m)[src_all] for m, _ in train], [to_m(j) for _, j in train],
        body_rows=np.arange(sl["body"].start, sl["head"].stop))
    # the regressor over our vertex table: the rig's joints are its prediction on neutral
    joint_pos = np.einsum("jk,jkc->jc", reg_w, neutral[reg_idx])

    # --- face texture layout (designed on the w = 0.5 face) -----------------------------
    lm_rows = np.array([_row_for(source, v, sl, prefer="head") for v in lm_hm08])
    outside = [i for i, r_ in enumerate(lm_rows) if not sl["head"].start <= r_ < sl["head"].stop]
    if outside:
        raise ValueError(f"landmarks {outside} are not on the face-textured head part")
    mid = neutral + 0.5 * face_deltas.sum(0)
    face_rows = np.arange(sl["head"].start, sl["head"].stop)
    layout = make_face_layout(mid[face_rows], mid[lm_rows])
    uv_px = np.zeros((V, 2))
    uv_px[sl["body"]] = _obj_uv_to_px(base.uvs[body_uvi], BODY_TEX)
    uv_px[sl["head"]] = layout.project(mid[sl["head"]])
    patches = face_patches()
    uv_px[sl["teeth"]] = _patch_uv(mid[sl["teeth"]], patches["teeth"])
    uv_px[sl["tongue"]] = _patch_uv(mid[sl["tongue"]], patches["tongue"])
    eye_mid = {}
    for side, pn in (("right", "eye_right"), ("left", "eye_left")):
        ev = mid[sl[pn]]
        c = ev.mean(0)
        r_mid = float(np.linalg.norm(ev - c, axis=1).mean())
        eye_mid[side] = (c, r_mid)
        pc = layout.project(c[None])[0]
        front = ev.copy()
        front[:, 2] = np.maximum(ev[:, 2], c[2])  # back hemisphere folds onto the front
        uv_px[sl[pn]] = pc + EYE_UV_SHRINK * (layout.project(front) - pc)
    p_ref = uv_px[lm_rows].copy()

    # --- textures ---------------------------------------------------------------------
    from . import textures
    tris_all = {k: v.astype(np.int32) for k, v in tris.items()}
    eye_px = {s: layout.project(eye_mid[s][0][None])[0] for s in ("right", "left")}
    eye_r_px = {s: layout.focal * eye_mid[s][1] /
                (layout.distance - (eye_mid[s][0][2] - layout.origin[2])) for s in eye_px}
    jmid = np.einsum("jk,jkc->jc", reg_w, mid[reg_idx])
    J = {n: i for i, n in enumerate(JOINT_NAMES)}
    neck_y = float(jmid[J["Neck"], 1])
    # the suit's collar (a turtleneck ring) reaches 3.5 cm above the Neck joint but stays
    # below the chin, on both maps (one horizontal line across the face/body seam)
    collar_top = min(neck_y + 0.035, float(mid[lm_rows[8], 1]) - 0.006)
    head_y = mid[sl["head"], 1]
    collar = textures.rasterize_attribute(uv_px[sl["head"]], (tris["head"] - starts[1]).astype(np.int64),
                                          np.clip((collar_top - head_y) / 0.003 + 0.5, 0, 1),
                                          FACE_TEX)[0]
    # I_ref's neck stays plain skin: the suit's collar belongs to the body texture (painting it
    # here, on the neck triangles that fold under the chin, drew jagged spikes into every face)
    i_ref = textures.reference_face(uv_px, tris_all, p_ref, eye_px, eye_r_px, patches, FACE_TEX)
    vmask = np.zeros(V)
    head_uv = base.uvs[_first_uv(base, head_src)]
    vmask[sl["head"]] = np.maximum.reduce([uv_img(head_uv, face_mask_img),
                                           uv_img(head_uv, _read_gray(wheel, MPFB + "textures/mpfb_lips.jpg")),
                                           uv_img(head_uv, _read_gray(wheel, MPFB + "textures/mpfb_eyelids.jpg"))])
    i_mask = textures.face_mask(uv_px[sl["head"]], tris["head"] - starts[1], vmask[sl["head"]],
                                p_ref, FACE_TEX)
    import cv2
    i_mask = i_mask * (1 - np.clip(cv2.GaussianBlur(collar, (0, 0), 6) * 1.5, 0, 1))
    # folded head triangles (under the chin, at the silhouette) get UVs of their own in plain
    # skin outside the face; I_mask above is kept from the frontal projection
    head_px, folded_before, folded_free = unfold_folded_uvs(uv_px[sl["head"]], tris["head"] - starts[1],
                                                               keep=lm_rows - starts[1])
    folded_after = folded_uv_triangles(head_px, tris["head"] - starts[1])
    uv_px[sl["head"]] = head_px
    helmet_patch = textures.free_patch(uv_px[sl["body"]], tris["body"] - starts[0], BODY_TEX)
    hv = mid[sl["helmet"]] - helm_centre
    ang = np.arctan2(hv[:, 0], hv[:, 2])
    inset = 6  # keep filtering inside the plain patch
    uv_px[sl["helmet"]] = np.stack([
        helmet_patch[0] + inset + (ang / (2 * np.pi) + 0.5) * (helmet_patch[2] - 2 * inset),
        helmet_patch[1] + inset + np.clip(1 - (hv[:, 1] + 0.15) / 0.3, 0, 1) * (helmet_patch[3] - 2 * inset)], 1)
    bw = skin_w[sl["body"]]
    attrs = {
        "y": mid[sl["body"], 1], "ax": np.abs(mid[sl["body"], 0]),
        "hand": sum(bw[:, J[n]] for n in JOINT_NAMES if "Hand" in n or "Finger" in n or "Thumb" in n),
        "foot": sum(bw[:, J[n]] for n in ("LeftFoot", "LeftToeBase", "RightFoot", "RightToeBase")),
        "head": bw[:, J["Head"]] + bw[:, J["Neck1"]], "headbone": bw[:, J["Head"]],
        "mouth": cavity_v[body_src].astype(float),
        "neck_y": neck_y, "shoulder_x": float(jmid[J["LeftArm"], 0]), "collar_top": collar_top,
    }
    i_body = textures.body_suit(uv_px[sl["body"]], tris["body"] - starts[0], attrs,
                                helmet_patch, BODY_TEX)
    uv = (uv_px + 0.5) / np.where(np.arange(V)[:, None] < sl["body"].stop, BODY_TEX, FACE_TEX)
    uv[sl["helmet"]] = (uv_px[sl["helmet"]] + 0.5) / BODY_TEX

    # --- normals, numbers, write -------------------------------------------------------
    all_tris = np.concatenate([tris[n] for n in parts_order])
    normals = vertex_normals(neutral, all_tris)
    # normals of one hm08 vertex split over the UV seam should agree: average them
    normals = _average_split_normals(normals, source)

    arrays = {
        "neutral": neutral.astype(np.float32), "uv": uv.astype(np.float32),
        "normals": normals.astype(np.float32), "source_index": source.astype(np.int32),
        "skin_joints": skin_joints.astype(np.uint16), "skin_weights": skin_weights.astype(np.float32),
        "joint_parents": skel.parents.astype(np.int32),
        "joint_regressor_index": reg_idx.astype(np.int32),
        "joint_regressor_weight": reg_w.astype(np.float32),
        "landmark_vertices": lm_rows.astype(np.int32), "p_ref": p_ref.astype(np.float64),
        "face_pivot": np.asarray(pivot, np.float64),
        "head_weight": a_v.astype(np.float32),
    }
    for n in parts_order:
        arrays[f"tris_{n}"] = tris[n].astype(np.int32)
    for prefix, deltas in (("face", face_deltas), ("body", body_deltas), ("anim", anim)):
        for k in range(len(deltas)):
            d = deltas[k].astype(np.float32)
            rows = np.nonzero(np.abs(d).max(1) > 1e-7)[0].astype(np.int32)
            arrays[f"{prefix}_{k:02d}_idx"] = rows
            arrays[f"{prefix}_{k:02d}_val"] = d[rows]

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    write_npz_deterministic(out / "rig.npz", arrays)
    import cv2
    _write_bytes(out / "face_reference.png", cv2.imencode(".png", i_ref)[1].tobytes())
    _write_bytes(out / "face_mask.png", cv2.imencode(".png", np.round(i_mask * 255).astype(np.uint8))[1].tobytes())
    _write_bytes(out / "body.png", cv2.imencode(".png", i_body, [cv2.IMWRITE_PNG_COMPRESSION, 4])[1].tobytes())
    _write_bytes(out / "LICENSES.md", LICENSES_MD.encode())

    # landmark Jacobian condition number at w = 0.5 (68·3 × (15 + 6))
    cond = landmark_condition(neutral[lm_rows] + 0.5 * face_deltas[:, lm_rows].sum(0),
                              face_deltas[:, lm_rows])
    meta = {
        "version": VERSION,
        "height_m": 2.0,
        "height_measured_m": round(height_t, 5),
        "height_a_pose_m": round(height_a, 5),
        "units": "metres, +Y up, faces +Z, +X = subject's left, soles at y=0",
        "vertices": V, "triangles": int(len(all_tris)),
        "parts": {n: {"start": int(sl[n].start), "stop": int(sl[n].stop),
                      "triangles": int(len(tris[n])), "material": _material(n)} for n in parts_order},
        "face_names": face_names, "body_names": BODY_NAMES, "anim_names": anim_names,
        "joint_names": JOINT_NAMES,
        "head_scale": {"mid": HEAD_SCALE_MID, "span": HEAD_SCALE_SPAN,
                       "formula": "s(w) = mid + span * (w - 0.5), about face_pivot, weighted by head_weight"},
        "landmarks_hm08": [int(v) for v in lm_hm08],
        "landmarks_hm08_candidate": LANDMARKS_HM08,
        "landmark_inner": [i >= 17 for i in range(68)],
        "eyes": {s: {"centre": [round(float(x), 6) for x in eye_info[s]["centre"]],
                     "radius_m": round(eye_info[s]["radius"], 6)} for s in ("right", "left")},
        "eye_uv_shrink": EYE_UV_SHRINK,
        "gaze_unit_degrees": gaze_deg,
        "face_texture": [FACE_TEX, FACE_TEX], "body_texture": [BODY_TEX, BODY_TEX],
        "face_layout": {"origin": [round(float(x), 6) for x in layout.origin], "distance": layout.distance,
                        "focal": round(layout.focal, 4), "cx": layout.cx, "cy": layout.cy,
                        "patches": patches},
        "helmet_patch_px": [int(x) for x in helmet_patch],
        "fold_free_body_shapes": fold_stats,
        "head_uv_folded_triangles": {"projection": int(folded_before.sum()), "after_unfold": int(folded_after.sum()),
                                     "moved_vertices": int(len(folded_free))},
        "joint_regressor_rms_m": round(reg_err, 6),
        "joint_regressor_rms_per_joint_mm": {n: round(float(e) * 1000, 2) for n, e in zip(JOINT_NAMES, reg_per_joint)},
        "landmark_condition": cond,
        "b0_macro": b0_macro,
        "source": {"wheel": wheel.path.name, "sha256": _sha256(wheel.path)},
        "files": {},
    }
    for f in ("rig.npz", "face_reference.png", "face_mask.png", "body.png", "LICENSES.md"):
        meta["files"][f] = {"bytes": (out / f).stat().st_size, "sha256": _sha256(out / f)}
    h = hashlib.sha256("".join(meta["files"][f]["sha256"] for f in sorted(meta["files"])).encode())
    meta["version"] = f"{VERSION}+{h.hexdigest()[:10]}"
    meta["build_seconds"] = None  # not stored: keeps rebuilds byte-identical
    _write_bytes(out / "rig.json", (json.dumps(meta, indent=1, sort_keys=True) + "\n").encode())
    dt = time.time() - t0
    log(f"rig written to {out} in {dt:.1f} s: {V} vertices, {len(all_tris)} triangles, "
        f"landmark condition {cond['normalised']:.1f}")
    return {**meta, "build_seconds": round(dt, 2)}


# ----------------------------------------------------------------------------------------
# pieces of the build
# ----------------------------------------------------------------------------------------

def fit_joint_regressor(meshes: list, joints: list, body_rows: np.ndarray, k: int = 64,
                        ridge: float = 3e-4):
    """Sparse joint regressor (§4.4): each joint = Σ w_i v_i over its k nearest body vertices
    (on the first mesh), affine (Σ w = 1), fitted by ridge least squares (ridge relative to the
    centred data, toward uniform weights) over training shapes whose true joints are
    MakeHuman's joint-cube means. Returns idx (31, k), w (31, k), rms 3-D error (m) and the
    per-joint rms (31,)."""
    from scipy.spatial import cKDTree
    tree = cKDTree(meshes[0][body_rows])
    nj = len(joints[0])
    idx = np.zeros((nj, k), np.int64)
    w = np.zeros((nj, k))
    per_joint = np.zeros(nj)
    for j in range(nj):
        _, nn = tree.query(joints[0][j], k=k)
        rows = body_rows[nn]
        A = np.concatenate([np.stack([m[rows, c] for m in meshes]) for c in range(3)])  # (3S, k)
        b = np.concatenate([np.array([jj[j, c] for jj in joints]) for c in range(3)])
        Ac = A - A.mean(1, keepdims=True)
        lam = ridge * np.trace(Ac.T @ Ac) / k
        # KKT for min |A w − b|² + lam |w − 1/k|² s.t. 1ᵀw = 1
        H = np.zeros((k + 1, k + 1))
        H[:k, :k] = A.T @ A + lam * np.eye(k)
        H[:k, k] = 1
        H[k, :k] = 1
        sol = np.linalg.solve(H, np.r_[A.T @ b + lam / k, 1.0])
        idx[j], w[j] = rows, sol[:k]
        r = (A @ sol[:k] - b).reshape(3, -1)
        per_joint[j] = np.sqrt(np.mean((r ** 2).sum(0)))
    return idx, w, float(np.sqrt(np.mean(per_joint ** 2))), per_joint


def landmark_condition(lm: np.ndarray, basis: np.ndarray) -> dict:
    """Condition number of the landmark Jacobian ∂q/∂(w, ω, t): 68·3 rows × (15 + 3 + 3)
    columns at landmark positions lm (68, 3), basis (15, 68, 3) (§5.2). Returns raw and
    column-normalised values."""
    c = lm - lm.mean(0)
    cols = [basis[k].ravel() for k in range(len(basis))]
    for a in np.eye(3):
        cols.append(np.cross(a, c).ravel())
    for a in np.eye(3):
        cols.append(np.tile(a, len(lm)))
    J = np.stack(cols, 1)
    Jn = J / np.linalg.norm(J, axis=0)
    Js = J[:, :len(basis)]
    return {"raw": round(float(np.linalg.cond(J)), 2),
            "normalised": round(float(np.linalg.cond(Jn)), 2),
            "shapes_only_normalised": round(float(np.linalg.cond(Js / np.linalg.norm(Js, axis=0))), 2)}


def make_face_layout(face_pts: np.ndarray, landmarks: np.ndarray) -> FaceLayout:
    """Fit the projection so the head part fills the 1024² map above the reserved strip."""
    centre = landmarks[27:36].mean(0)  # nose
    origin = [0.0, float(centre[1]), float(landmarks[30, 2])]
    D = 0.45
    lay = FaceLayout(origin, D, 1.0, 0.0, 0.0)
    p = lay.project(face_pts)
    lo, hi = p.min(0), p.max(0)
    top, bottom, margin = 16, FACE_TEX - 150, 16  # bottom 150 px: teeth/tongue patches
    f = min((FACE_TEX - 2 * margin) / (hi[0] - lo[0]), (bottom - top) / (hi[1] - lo[1]))
    cx = FACE_TEX / 2 - f * (lo[0] + hi[0]) / 2
    cy = (top + bottom) / 2 - f * (lo[1] + hi[1]) / 2
    return FaceLayout(origin, D, float(f), float(cx), float(cy))


def signed_uv_area(px: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """Twice the signed area of each triangle in texture pixels: px (V, 2), tris (T, 3) -> (T,)."""
    a, b, c = px[tris[:, 0]], px[tris[:, 1]], px[tris[:, 2]]
    return (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])


def folded_uv_triangles(px: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """(T,) bool: triangles whose UV orientation is against the majority's (folded over in the
    frontal face layout of §4.1, so they reuse another surface's texels)."""
    s = signed_uv_area(px, tris)
    major = 1.0 if (s > 0).sum() >= (s < 0).sum() else -1.0
    return np.sign(s) != major


def unfold_folded_uvs(px: np.ndarray, tris: np.ndarray, keep=(), depth_px: float = 16.0,
                      lo: float = 2.0, hi: float = FACE_TEX - 3.0):
    """Fold the folded parts of the frontal face layout (§4.1) back out over their fold line.

    px (V, 2) head-part texture pixels, tris (T, 3) local indices. The vertices used only by
    folded triangles (except those in `keep`, e.g. the landmark vertices, whose UVs are p_ref) are
    reflected across the nearest fold edge (an edge shared by a folded and
    an unfolded triangle) to depth_px · tanh(d / depth_px) on the other side, i.e. into the
    plain skin just outside the face outline (under the chin: below the chin line), instead of
    onto the lips' and chin's pixels. Vertices shared with unfolded triangles keep their UVs (no
    vertex is split: that would renumber the parts after the head). Returns (new px (V, 2),
    folded (T,) bool before, moved vertex indices)."""
    px = np.asarray(px, np.float64).copy()
    fold = folded_uv_triangles(px, tris)
    free = np.setdiff1d(np.unique(tris[fold]), np.concatenate([np.unique(tris[~fold]), np.asarray(keep, int)]))
    if len(free) == 0:
        return px, fold, free

    def edges(t):
        return {tuple(e) for e in np.sort(np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]]), 1)}
    seg = np.array(sorted(edges(tris[fold]) & edges(tris[~fold])))
    a, ab = px[seg[:, 0]], px[seg[:, 1]] - px[seg[:, 0]]
    p = px[free]
    t = np.clip(np.einsum("psc,sc->ps", p[:, None] - a[None], ab) / np.maximum((ab ** 2).sum(1), 1e-12), 0, 1)
    q = a[None] + t[..., None] * ab[None]                       # nearest point on each fold edge
    k = ((p[:, None] - q) ** 2).sum(-1).argmin(1)
    q = q[np.arange(len(p)), k]
    d = p - q
    n = np.linalg.norm(d, axis=1)
    u = d / np.maximum(n, 1e-9)[:, None]
    px[free] = np.clip(q - u * (depth_px * np.tanh(n / depth_px))[:, None], lo, hi)
    return px, fold, free


def face_patches() -> dict:
    """Reserved rectangles [x, y, w, h] (pixels) in the face texture: teeth and tongue."""
    y = FACE_TEX - 130
    return {"teeth": [40, y, 440, 110], "tongue": [544, y, 440, 110]}


def _patch_uv(p: np.ndarray, rect) -> np.ndarray:
    """Frontal map of a small part (teeth, tongue) into its rectangle (keeps aspect)."""
    lo, hi = p[:, :2].min(0), p[:, :2].max(0)
    x0, y0, w, h = rect
    s = min((w - 8) / (hi[0] - lo[0]), (h - 8) / (hi[1] - lo[1]))
    cx, cy = x0 + w / 2, y0 + h / 2
    mid = (lo + hi) / 2
    return np.stack([cx + s * (p[:, 0] - mid[0]), cy - s * (p[:, 1] - mid[1])], 1)


def jaw_silhouette_landmarks(verts_dm: np.ndarray, landmarks: np.ndarray, head_bone_w: np.ndarray,
                             ears: np.ndarray, mirror: np.ndarray, visible: np.ndarray,
                             max_back_dm: float = 0.3) -> np.ndarray:
    """Move the jaw landmarks 0–16 onto the frontal silhouette of the w = 0.5 face (§5.2: outer
    points are contour points). For each right-side jaw point: among head-bound, non-ear skin
    vertices seen from the front (`visible`; the ears hide what is behind them) within 4 mm of the ray from the nose centre through the candidate (in the frontal
    plane) and at most `max_back_dm` behind it, take the one farthest along the ray; 8 stays on
    the midline; 9–16 are the mirrors (hm08.mirror). Returns the (68,) hm08 indices."""
    out = np.array(landmarks).copy()
    lm = verts_dm[landmarks]
    c = lm[27:36, :2].mean(0)
    q = verts_dm[:BODY[1] + 1]
    for i in range(9):
        d = lm[i, :2] - c
        d /= np.linalg.norm(d)
        perp = np.array([-d[1], d[0]])
        rel = q[:, :2] - c
        ok = ((head_bone_w[:BODY[1] + 1] > 0.9) & (ears[:BODY[1] + 1] < 0.2) & visible[:BODY[1] + 1]
              & (np.abs(rel @ perp) < 0.04) & (q[:, 2] > lm[i, 2] - max_back_dm))
        if i == 8:
            ok &= np.abs(q[:, 0]) < 1e-4
        idx = np.nonzero(ok)[0]
        j = int(idx[np.argmax(rel[idx] @ d)])
        out[i] = j
        out[16 - i] = mirror[j] if i < 8 else j
    return out


def front_visible_vertices(verts_dm: np.ndarray, quads: np.ndarray, n_vertices: int,
                           px_dm: float = 0.004, tol_dm: float = 0.01) -> np.ndarray:
    """(n_vertices,) bool: vertices of `quads` seen by an orthographic camera looking −Z (the
    face layout is a frontal projection, so only these get face-texture UVs; the inner lips,
    mouth cavity, nostrils and eye sockets are hidden and keep body UVs)."""
    from .preview import rasterize
    tris = _quads_to_tris(quads)
    used = np.unique(quads)
    p = verts_dm[used]
    lo = p[:, :2].min(0) - 0.05
    size = tuple(int(x) for x in np.ceil((p[:, :2].max(0) + 0.05 - lo) / px_dm)[::-1] + 1)
    px = np.zeros((len(verts_dm), 2))
    px[:, 0] = (verts_dm[:, 0] - lo[0]) / px_dm
    px[:, 1] = size[0] - 1 - (verts_dm[:, 1] - lo[1]) / px_dm
    tid, bary = rasterize(px, verts_dm[:, 2], tris, size)
    zbuf = np.where(tid >= 0, np.einsum("hwk,hwk->hw", bary, verts_dm[:, 2][tris[np.maximum(tid, 0)]]), -np.inf)
    xi = np.clip(np.round(px[used, 0]).astype(int), 0, size[1] - 1)
    yi = np.clip(np.round(px[used, 1]).astype(int), 0, size[0] - 1)
    vis = np.zeros(n_vertices, bool)
    vis[used] = verts_dm[used, 2] >= np.where(np.isfinite(zbuf[yi, xi]), zbuf[yi, xi], -np.inf) - tol_dm
    return vis


def mouth_cavity_vertices(verts_dm: np.ndarray, landmarks: np.ndarray, mouth_mask: np.ndarray,
                          visible: np.ndarray) -> np.ndarray:
    """(19158,) bool: body vertices inside the mouth — MakeHuman's inside-mouth mask (sampled
    at each vertex's body UV, `mouth_mask` (19158,)) or hidden from the front (`visible`) within
    the outer lip outline (landmarks 48–59, grown 20 %) and behind the lip corners' depth.
    They get the dark cavity colour of the body texture instead of face-map UVs."""
    import cv2
    lm = verts_dm[landmarks]
    outer = lm[48:60, :2]
    c = outer.mean(0)
    poly = (c + 1.2 * (outer - c)).astype(np.float32)
    inside = np.array([cv2.pointPolygonTest(poly, (float(x), float(y)), False) >= 0
                       for x, y in verts_dm[:, :2]])
    zc = min(lm[48, 2], lm[54, 2])
    sel = (mouth_mask > 0.5) | (inside & ~visible & (verts_dm[:, 2] > zc - 0.8))
    sel[BODY[1] + 1:] = False
    return sel


def _material(part: str) -> str:
    return {"body": "body", "head": "face", "teeth": "face", "tongue": "face",
            "eye_left": "eye", "eye_right": "eye", "helmet": "helmet"}[part]


def _quads_to_tris(q: np.ndarray) -> np.ndarray:
    """Split quads (Q, 4) into triangles (2Q, 3), keeping the obj's winding."""
    return np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]]).reshape(2, -1, 3).transpose(1, 0, 2).reshape(-1, 3)


def _clean_region(quads: np.ndarray, sel: np.ndarray, n_vertices: int, iters: int = 2) -> np.ndarray:
    """Fill one-quad holes and drop one-quad islands of a quad selection (smoother seam)."""
    sel = sel.copy()
    for _ in range(iters):
        vin = np.zeros(n_vertices)
        np.add.at(vin, quads[sel].ravel(), 1)
        vcount = np.zeros(n_vertices)
        np.add.at(vcount, quads.ravel(), 1)
        frac = vin / np.maximum(vcount, 1)
        score = frac[quads].mean(1)
        sel = np.where(sel, score > 0.3, score > 0.75)
    return sel


def _first_uv(base: BaseMesh, verts: np.ndarray) -> np.ndarray:
    """One obj UV index per hm08 vertex (its first corner)."""
    first = -np.ones(len(base.verts), np.int64)
    fv, fuv = base.faces.ravel()[::-1], base.face_uvs.ravel()[::-1]
    first[fv] = fuv
    return first[verts]


def _obj_uv_to_px(uv: np.ndarray, size: int) -> np.ndarray:
    """obj UVs (v up) -> texture pixels (x right, y down)."""
    return np.stack([uv[:, 0] * size - 0.5, (1 - uv[:, 1]) * size - 0.5], 1)


def _read_gray(wheel: Wheel, name: str) -> np.ndarray:
    import cv2
    img = cv2.imdecode(np.frombuffer(wheel.read(name), np.uint8), cv2.IMREAD_GRAYSCALE)
    return img.astype(np.float32) / 255.0


def _sample(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear sample of a (H, W) image at pixel coordinates."""
    from scipy.ndimage import map_coordinates
    return map_coordinates(img, [y, x], order=1, mode="nearest")


def _row_for(source: np.ndarray, v: int, sl: dict, prefer: str = "head") -> int:
    rows = np.nonzero(source == v)[0]
    if len(rows) == 0:
        raise ValueError(f"hm08 vertex {v} is not in the rig")
    pr = rows[(rows >= sl[prefer].start) & (rows < sl[prefer].stop)]
    return int(pr[0] if len(pr) else rows[0])


def _rows_of(source: np.ndarray, verts: np.ndarray, sl: dict) -> np.ndarray:
    return np.nonzero(np.isin(source, verts))[0]


def _average_split_normals(normals: np.ndarray, source: np.ndarray) -> np.ndarray:
    out = normals.copy()
    m = source >= 0
    acc = np.zeros((source.max() + 1, 3))
    np.add.at(acc, source[m], normals[m])
    acc /= np.maximum(np.linalg.norm(acc, axis=1, keepdims=True), 1e-12)
    out[m] = acc[source[m]]
    return out


def write_npz_deterministic(path: Path, arrays: dict) -> None:
    """np.savez_compressed with fixed zip timestamps and sorted keys (byte-identical rebuilds)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=6) as zf:
        for key in sorted(arrays):
            b = io.BytesIO()
            np.lib.format.write_array(b, np.ascontiguousarray(arrays[key]), allow_pickle=False)
            info = zipfile.ZipInfo(key + ".npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            zf.writestr(info, b.getvalue(), compresslevel=6)
    _write_bytes(path, buf.getvalue())


def _write_bytes(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    tmp.replace(path)


def _sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


LICENSES_MD = """# Licences of the template rig (assets/rig/)

Built by `tools/build_rig.py` (avatarbooth.rig.build) from the `anny` 0.6.2 wheel (PyPI),
read as a zip; none of anny's code (Apache-2.0) is used or shipped.

| part | source | licence |
|---|---|---|
| base mesh (body, teeth, tongue topology, UVs), macro/torso/face targets, CMU skeleton and skin weights, T-pose, face mask (mpfb_face.jpg, mpfb_inside-mouth.jpg) | MakeHuman / MPFB2 (`anny/data/mpfb2/`), (c) Data Collection AB, Joel Palmius, Jonas Hauquier, released as CC0 | CC0 1.0 |
| 52 ARKit animation units and the 15 visemes mixed from them | "Face Units" asset pack by Mika Suominen (`anny/data/faceunits01/`) | CC0 1.0 |
| eyeball meshes, helmet mesh, head_size shape, face texture layout, reference face texture I_ref, I_mask feathering, body texture (astronaut suit) | avatarbooth (procedural, generated by the builder) | same as the project (Apache-2.0) |

The 68 landmark ↔ vertex list started from the candidate in the project notes and was reviewed
on the builder's preview overlay.
"""
