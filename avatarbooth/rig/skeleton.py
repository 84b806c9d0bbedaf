"""The CMU skeleton of the rig (paper §4.3): bones from MakeHuman's cmu_mb rig, skin weights, the
T-pose by linear blend skinning, and the joint regressor that places the joints for any
identity.
"""
from __future__ import annotations

from dataclasses import dataclass
import numpy as np
from .makehuman import BaseMesh, Wheel
from .spec import JOINT_NAMES, MPFB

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
