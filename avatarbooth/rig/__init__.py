"""The template rig (paper §4): `load_rig()` returns the built rig from `assets/rig/`.

The rig is an instance of MakeHuman's hm08 body (CC0) turned into the paper's customisable
avatar: B0 a slim 2.00 m male in a T-pose, 15 face identity blendshapes (§4.2, Eq. M(w)),
4 body identity blendshapes (§4.4), 67 animation shapes (15 visemes + 52 ARKit units, §4.3),
eyeballs and an astronaut helmet that follow the face identity, a 31-bone CMU skeleton with
4-influence skin weights, the 1024² face texture layout with I_ref, I_mask and p_ref (§4.1)
and a 2048² body texture. See docs/CONTRACTS.md "The rig API".

Arrays are float32 metres (+Y up, faces +Z, +X = subject's left, soles at y = 0).

Notes for the other stages:
- `neutral` is w = 0 (F0 = B0 + Σ decr targets, head_size w = 0 i.e. head scale 0.5): an
  extreme face, as §4.2 says. MakeHuman's own head is w = 0.5 for every shape; B0 with it is
  2.00 m tall in the T-pose (`height_m`).
- head_size: s(w) = 1 + (w − 0.5), a uniform scale of head-weighted vertices (eyes, teeth,
  tongue, helmet fully) about `face_pivot`; `head_scale(w)` / `head_size_weight(s)` map it.
  Exact when the other face weights are 0; their deltas are not rescaled.
- Eyeballs (material "eye") and teeth/tongue (material "face") sample the face texture; the
  helmet's UVs point into a plain white patch of the body texture (or use a plain material).
- eyeLook* units rotate the eyeballs about their own centres (Face Units' 10–16° at weight 1);
  a delta is (R − I)(v − c), so it works on any identity.
"""
from __future__ import annotations

import functools
import json
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["load_rig", "Rig", "Part", "RigError", "default_asset_dir"]


class RigError(RuntimeError):
    """The rig assets are missing or inconsistent."""


@dataclass(frozen=True)
class Part:
    """One glTF primitive of the rig: a contiguous vertex slice and its triangles (global
    vertex indices)."""
    name: str
    vertices: slice
    triangles: np.ndarray
    material: str


def default_asset_dir() -> Path:
    """`assets/rig/` of this checkout (or of the installed `avatarbooth.assets` package)."""
    here = Path(__file__).resolve().parents[2] / "assets" / "rig"
    if (here / "rig.json").is_file():
        return here
    try:
        from importlib.resources import files
        p = Path(str(files("avatarbooth.assets") / "rig"))
        if (p / "rig.json").is_file():
            return p
    except (ModuleNotFoundError, TypeError):
        pass
    return here


def _densify(npz, prefix: str, count: int, n_vertices: int) -> np.ndarray:
    out = np.zeros((count, n_vertices, 3), np.float32)
    for k in range(count):
        idx = npz[f"{prefix}_{k:02d}_idx"]
        out[k, idx] = npz[f"{prefix}_{k:02d}_val"]
    return out


class Rig:
    """The template rig. Build with `load_rig()`; attributes as in CONTRACTS.md."""

    def __init__(self, asset_dir: str | Path):
        self.asset_dir = Path(asset_dir)
        meta_path = self.asset_dir / "rig.json"
        npz_path = self.asset_dir / "rig.npz"
        if not meta_path.is_file() or not npz_path.is_file():
            raise RigError(f"{self.asset_dir}: rig.json/rig.npz missing — build the rig with "
                           "`avatarbooth rig build` (needs the anny wheel)")
        self.meta = meta = json.loads(meta_path.read_text())
        try:
            npz = np.load(npz_path, allow_pickle=False)
        except (OSError, ValueError, zipfile.BadZipFile) as exc:
            raise RigError(f"{npz_path}: unreadable ({exc}) — rebuild with `avatarbooth rig build`") from exc
        self.version: str = meta["version"]
        self.height_m: float = float(meta["height_m"])
        self.neutral: np.ndarray = npz["neutral"]
        V = len(self.neutral)
        self.uv: np.ndarray = npz["uv"]
        self.normals: np.ndarray = npz["normals"]
        #: (V,) hm08 vertex each rig vertex came from (−1 for eyeballs and helmet)
        self.source_index: np.ndarray = npz["source_index"]
        self.parts: dict[str, Part] = {
            name: Part(name, slice(p["start"], p["stop"]), npz[f"tris_{name}"], p["material"])
            for name, p in sorted(meta["parts"].items(), key=lambda kv: kv[1]["start"])}
        self.face_names: list[str] = list(meta["face_names"])
        self.body_names: list[str] = list(meta["body_names"])
        self.anim_names: list[str] = list(meta["anim_names"])
        self.face_deltas = _densify(npz, "face", len(self.face_names), V)
        self.body_deltas = _densify(npz, "body", len(self.body_names), V)
        self.anim_deltas = _densify(npz, "anim", len(self.anim_names), V)
        self.landmark_vertices: np.ndarray = npz["landmark_vertices"].astype(np.int64)
        self.landmark_inner: np.ndarray = np.array(meta["landmark_inner"], bool)
        self.landmark_basis: np.ndarray = self.face_deltas[:, self.landmark_vertices]
        self.eye_vertices: dict[str, np.ndarray] = {
            "left": np.arange(self.parts["eye_left"].vertices.start, self.parts["eye_left"].vertices.stop),
            "right": np.arange(self.parts["eye_right"].vertices.start, self.parts["eye_right"].vertices.stop)}
        self.eye_radius_m: float = float(meta["eyes"]["left"]["radius_m"])
        self.joint_names: list[str] = list(meta["joint_names"])
        self.joint_parents: np.ndarray = npz["joint_parents"].astype(np.int64)
        self._reg_idx = npz["joint_regressor_index"].astype(np.int64)
        self._reg_w = npz["joint_regressor_weight"].astype(np.float64)
        self.skin_joints: np.ndarray = npz["skin_joints"]
        self.skin_weights: np.ndarray = npz["skin_weights"]
        self.face_texture_size: int = int(meta["face_texture"][0])
        self.body_texture_size: int = int(meta["body_texture"][0])
        self.p_ref: np.ndarray = npz["p_ref"].astype(np.float64)
        #: (3,) pivot of head_size (top of the neck), metres; (V,) per-vertex head weight
        self.face_pivot: np.ndarray = npz["face_pivot"]
        self.head_weight: np.ndarray = npz["head_weight"]
        hs = meta["head_scale"]
        self._hs_mid, self._hs_span = float(hs["mid"]), float(hs["span"])
        self.head_size_index: int = self.face_names.index("head_size")
        for name, value in vars(self).items():  # shared by every caller of load_rig()
            if isinstance(value, np.ndarray):
                value.flags.writeable = False

    # --- identity -------------------------------------------------------------------
    def face_mesh(self, w) -> np.ndarray:
        """M(w) = F0 + Σ_k w_k (F_k − F0) (§4.2). w (15,) -> (V, 3) float32."""
        w = np.asarray(w, np.float32).reshape(len(self.face_names))
        return self.neutral + np.tensordot(w, self.face_deltas, 1)

    def face_landmarks(self, w) -> np.ndarray:
        """(68, 3) landmark vertex positions of face_mesh(w)."""
        w = np.asarray(w, np.float64).reshape(len(self.face_names))
        return (self.neutral[self.landmark_vertices].astype(np.float64)
                + np.tensordot(w, self.landmark_basis.astype(np.float64), 1))

    def body_mesh(self, w, v, height_m: float | None = None) -> np.ndarray:
        """Face weights w (15,) and body weights v (4,) -> (V, 3); scaled uniformly about the
        floor origin to `height_m` when given (§4.4: the avatar is scaled to the subject)."""
        v = np.asarray(v, np.float32).reshape(len(self.body_names))
        m = self.face_mesh(w) + np.tensordot(v, self.body_deltas, 1)
        if height_m is not None:
            m = m * np.float32(height_m / self.height_m)
        return m

    def head_scale(self, w_head_size: float) -> float:
        """Uniform head scale factor of the `head_size` weight: s(w) = mid + span (w − 0.5);
        w = 0.5 is MakeHuman's head (s = 1), the [0, 1] range spans 0.5…1.5 (§5.3.1)."""
        return self._hs_mid + self._hs_span * (float(w_head_size) - 0.5)

    def head_size_weight(self, scale: float) -> float:
        """Inverse of head_scale: the head_size weight giving head scale `scale` (unclamped)."""
        return 0.5 + (float(scale) - self._hs_mid) / self._hs_span

    #: aliases of the same mapping (names other parts may probe for)
    def head_size_scale(self, w_head_size: float) -> float:
        """Alias of head_scale."""
        return self.head_scale(w_head_size)

    def head_scale_weight(self, scale: float) -> float:
        """Alias of head_size_weight."""
        return self.head_size_weight(scale)

    def eye_centers(self, verts) -> np.ndarray:
        """(2, 3) eyeball centres [right, left] (subject's right = −x first) of a mesh."""
        verts = np.asarray(verts)
        return np.stack([verts[self.eye_vertices["right"]].mean(0),
                         verts[self.eye_vertices["left"]].mean(0)])

    # --- skeleton -------------------------------------------------------------------
    def joint_positions(self, verts) -> np.ndarray:
        """(31, 3) joint heads of any identity: a fixed sparse affine regressor over nearby
        body vertices (fitted on MakeHuman joint-cube positions of many shapes)."""
        verts = np.asarray(verts, np.float64)
        return np.einsum("jk,jkc->jc", self._reg_w, verts[self._reg_idx])

    def skin(self, verts, joints, rotations) -> np.ndarray:
        """Linear blend skinning (§4.4). verts (V, 3) rest mesh, joints (31, 3) its rest joint
        positions, rotations (31, 3, 3) local rotation of each joint relative to its parent
        (rest = identity). Returns (V, 3)."""
        verts = np.asarray(verts, np.float64)
        joints = np.asarray(joints, np.float64)
        rot = np.asarray(rotations, np.float64)
        n = len(self.joint_names)
        G = np.zeros((n, 3, 3))
        q = np.zeros((n, 3))
        for j in range(n):
            p = self.joint_parents[j]
            if p < 0:
                G[j], q[j] = rot[j], joints[j]
            else:
                G[j] = G[p] @ rot[j]
                q[j] = q[p] + G[p] @ (joints[j] - joints[p])
        # x' = G_j (x − p_j) + q_j
        t = q - np.einsum("jab,jb->ja", G, joints)
        sj = self.skin_joints.astype(np.int64)
        Gv = np.einsum("vk,vkab->vab", self.skin_weights, G[sj])
        tv = np.einsum("vk,vka->va", self.skin_weights, t[sj])
        return np.einsum("vab,vb->va", Gv, verts) + tv

    # --- textures -------------------------------------------------------------------
    def reference_texture(self) -> np.ndarray:
        """I_ref: (1024, 1024, 3) uint8 BGR reference face texture (§4.1)."""
        return self._image("face_reference.png", colour=True).copy()

    def face_mask(self) -> np.ndarray:
        """I_mask: (1024, 1024) float32 in [0, 1], feathered (§4.1)."""
        return (self._image("face_mask.png", colour=False).astype(np.float32) / 255.0)

    def body_texture_png(self) -> bytes:
        """Bytes of the 2048² PNG body texture (§4.4)."""
        return (self.asset_dir / "body.png").read_bytes()

    @functools.lru_cache(maxsize=4)
    def _image(self, name: str, colour: bool) -> np.ndarray:
        import cv2
        path = self.asset_dir / name
        img = cv2.imread(str(path), cv2.IMREAD_COLOR if colour else cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise RigError(f"{path}: missing or unreadable — rebuild with `avatarbooth rig build`")
        return img

    def info(self) -> dict:
        """Summary for `avatarbooth rig info --json`."""
        m = self.meta
        return {
            "version": self.version, "height_m": self.height_m,
            "height_measured_m": m.get("height_measured_m"),
            "vertices": int(len(self.neutral)), "triangles": int(m["triangles"]),
            "parts": {n: {"vertices": p.vertices.stop - p.vertices.start,
                          "triangles": int(len(p.triangles)), "material": p.material}
                      for n, p in self.parts.items()},
            "joints": self.joint_names,
            "face_identity": self.face_names, "body_identity": self.body_names,
            "animation": self.anim_names,
            "landmarks": int(len(self.landmark_vertices)),
            "landmark_vertices": self.landmark_vertices.tolist(),
            "p_ref": np.round(self.p_ref, 2).tolist(),
            "face_texture": [self.face_texture_size, self.face_texture_size],
            "body_texture": [self.body_texture_size, self.body_texture_size],
            "head_scale": m["head_scale"],
            "landmark_condition": m.get("landmark_condition"),
            "joint_regressor_rms_m": m.get("joint_regressor_rms_m"),
            "asset_dir": str(self.asset_dir),
            "files": m.get("files"),
        }


@functools.lru_cache(maxsize=4)
def _load(asset_dir: str) -> Rig:
    return Rig(asset_dir)


def load_rig(asset_dir: str | Path | None = None) -> Rig:
    """The template rig from `assets/rig/` (cached per process; treat arrays as read-only)."""
    return _load(str(Path(asset_dir) if asset_dir else default_asset_dir()))
