"""A small stand-in rig with the attributes of ``avatarbooth.rig`` (CONTRACTS.md, "The rig API").

A box-man of 2.00 m in a T-pose (+Y up, facing +Z) with the 31 CMU joints, the parts `body`,
`head`, `teeth`, `tongue`, `eye_left`, `eye_right`, `helmet`, 15 face identity shapes (one is
`head_size`, a uniform scale of the head about the neck), 4 body shapes and the 67 animation
morphs. It exists so the exporter can be built and tested without the real template rig; it is
not an avatar anyone should wear.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from avatarbooth.render import vertex_normals

from .names import ANIM_NAMES, BODY_NAMES, CMU_JOINTS, CMU_PARENTS, FACE_NAMES


@dataclass(frozen=True)
class Part:
    name: str
    vertices: slice
    triangles: np.ndarray
    material: str


#: neutral joint heads (metres) of the 2.00 m base, subject's left = +x
_JOINTS = {
    "Hips": (0.0, 1.00, 0.0), "LHipJoint": (0.05, 0.98, 0.0), "LeftUpLeg": (0.11, 0.95, 0.0),
    "LeftLeg": (0.11, 0.52, 0.0), "LeftFoot": (0.11, 0.09, -0.02), "LeftToeBase": (0.11, 0.03, 0.12),
    "RHipJoint": (-0.05, 0.98, 0.0), "RightUpLeg": (-0.11, 0.95, 0.0), "RightLeg": (-0.11, 0.52, 0.0),
    "RightFoot": (-0.11, 0.09, -0.02), "RightToeBase": (-0.11, 0.03, 0.12),
    "LowerBack": (0.0, 1.06, 0.0), "Spine": (0.0, 1.22, 0.0), "Spine1": (0.0, 1.38, 0.0),
    "Neck": (0.0, 1.62, 0.0), "Neck1": (0.0, 1.66, 0.0), "Head": (0.0, 1.70, 0.0),
    "LeftShoulder": (0.04, 1.56, 0.0), "LeftArm": (0.20, 1.56, 0.0), "LeftForeArm": (0.50, 1.56, 0.0),
    "LeftHand": (0.78, 1.56, 0.0), "LeftFingerBase": (0.86, 1.56, 0.0),
    "LeftHandIndex1": (0.90, 1.56, 0.0), "LThumb": (0.80, 1.56, 0.04),
    "RightShoulder": (-0.04, 1.56, 0.0), "RightArm": (-0.20, 1.56, 0.0),
    "RightForeArm": (-0.50, 1.56, 0.0), "RightHand": (-0.78, 1.56, 0.0),
    "RightFingerBase": (-0.86, 1.56, 0.0), "RightHandIndex1": (-0.90, 1.56, 0.0),
    "RThumb": (-0.80, 1.56, 0.04),
}
#: (joint, end point, half width, half depth) of the box of each bone
_SEGMENTS = [
    ("Hips", (0.0, 1.06, 0.0), 0.15, 0.10), ("LHipJoint", (0.11, 0.95, 0.0), 0.05, 0.05),
    ("LeftUpLeg", "LeftLeg", 0.07, 0.07), ("LeftLeg", "LeftFoot", 0.055, 0.055),
    ("LeftFoot", "LeftToeBase", 0.045, 0.05), ("LeftToeBase", (0.11, 0.03, 0.18), 0.045, 0.025),
    ("RHipJoint", (-0.11, 0.95, 0.0), 0.05, 0.05), ("RightUpLeg", "RightLeg", 0.07, 0.07),
    ("RightLeg", "RightFoot", 0.055, 0.055), ("RightFoot", "RightToeBase", 0.045, 0.05),
    ("RightToeBase", (-0.11, 0.03, 0.18), 0.045, 0.025),
    ("LowerBack", "Spine", 0.15, 0.10), ("Spine", "Spine1", 0.16, 0.10), ("Spine1", (0.0, 1.60, 0.0), 0.18, 0.11),
    ("Neck", "Neck1", 0.05, 0.05), ("Neck1", "Head", 0.05, 0.05), ("Head", (0.0, 1.74, 0.0), 0.04, 0.04),
    ("LeftShoulder", "LeftArm", 0.05, 0.05), ("LeftArm", "LeftForeArm", 0.05, 0.05),
    ("LeftForeArm", "LeftHand", 0.04, 0.04), ("LeftHand", "LeftFingerBase", 0.04, 0.02),
    ("LeftFingerBase", "LeftHandIndex1", 0.035, 0.015), ("LeftHandIndex1", (0.96, 1.56, 0.0), 0.03, 0.012),
    ("LThumb", (0.83, 1.56, 0.08), 0.012, 0.012),
    ("RightShoulder", "RightArm", 0.05, 0.05), ("RightArm", "RightForeArm", 0.05, 0.05),
    ("RightForeArm", "RightHand", 0.04, 0.04), ("RightHand", "RightFingerBase", 0.04, 0.02),
    ("RightFingerBase", "RightHandIndex1", 0.035, 0.015), ("RightHandIndex1", (-0.96, 1.56, 0.0), 0.03, 0.012),
    ("RThumb", (-0.83, 1.56, 0.08), 0.012, 0.012),
]
_HEAD_C = np.array([0.0, 1.82, 0.01])
_HEAD_R = np.array([0.095, 0.18, 0.11])
_NECK_PIVOT = np.array([0.0, 1.64, 0.0])


def _box(a, b, hw, hd, rings=4):
    """Vertices (rings*4, 3) and triangles of a box from point a to b."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    axis = (b - a) / np.linalg.norm(b - a)
    if abs(axis[1]) > 0.7:
        u, w = np.array([1.0, 0, 0]), np.array([0, 0, 1.0])
    elif abs(axis[0]) > 0.7:
        u, w = np.array([0, 1.0, 0]), np.array([0, 0, 1.0])
    else:
        u, w = np.array([1.0, 0, 0]), np.array([0, 1.0, 0])
    corners = np.array([-hw * u - hd * w, hw * u - hd * w, hw * u + hd * w, -hw * u + hd * w])
    t = np.linspace(0, 1, rings)
    verts = (a + t[:, None, None] * (b - a) + corners[None]).reshape(-1, 3)
    tris = []
    for r in range(rings - 1):
        for k in range(4):
            i0, i1 = r * 4 + k, r * 4 + (k + 1) % 4
            j0, j1 = i0 + 4, i1 + 4
            tris += [(i0, i1, j1), (i0, j1, j0)]
    tris += [(0, 2, 1), (0, 3, 2)]
    e = (rings - 1) * 4
    tris += [(e, e + 1, e + 2), (e, e + 2, e + 3)]
    return verts, np.array(tris), t.repeat(4)


def _sphere(center, radii, n_lat=14, n_lon=20):
    """A lat-long ellipsoid: vertices, triangles (outward)."""
    lat = np.linspace(0, np.pi, n_lat)
    lon = np.linspace(0, 2 * np.pi, n_lon, endpoint=False)
    la, lo = np.meshgrid(lat, lon, indexing="ij")
    d = np.stack([np.sin(la) * np.sin(lo), np.cos(la), np.sin(la) * np.cos(lo)], -1).reshape(-1, 3)
    verts = center + d * radii
    tris = []
    for i in range(n_lat - 1):
        for j in range(n_lon):
            a, b = i * n_lon + j, i * n_lon + (j + 1) % n_lon
            c, e = a + n_lon, b + n_lon
            tris += [(a, c, b), (b, c, e)]
    return verts, np.array(tris)


class StandInRig:
    """Attributes and methods of the real rig (CONTRACTS.md) on a box-man."""

    height_m = 2.0
    anim_head_scale = 1.0      # the animation deltas are authored on the modelled head (w_hs = 0.5)
    face_texture_size = 1024
    body_texture_size = 2048

    def __init__(self, seed: int = 7):
        rng = np.random.default_rng(seed)
        self.joint_names = list(CMU_JOINTS)
        self.joint_parents = np.array(CMU_PARENTS)
        verts, tris, uvs, joints, weights = [], [], [], [], []
        regress = {}
        parts = {}

        def add(name, v, t, uv, jw, material):
            start = sum(len(x) for x in verts)
            verts.append(np.asarray(v, float))
            tris.append(np.asarray(t) + start)
            uvs.append(np.asarray(uv, float))
            joints.append(jw[0])
            weights.append(jw[1])
            if name in parts:  # extend (parts are contiguous)
                p = parts[name]
                parts[name] = (p[0], start + len(v), p[2] + [tris[-1]], material)
            else:
                parts[name] = (start, start + len(v), [tris[-1]], material)
            return start

        ji = {n: i for i, n in enumerate(self.joint_names)}
        # body boxes
        for joint, end, hw, hd in _SEGMENTS:
            a = np.array(_JOINTS[joint])
            b = np.array(_JOINTS[end]) if isinstance(end, str) else np.array(end)
            v, t, tt = _box(a, b, hw, hd)
            j = ji[joint]
            p = max(self.joint_parents[j], 0)
            wp = np.clip(0.5 * (1 - tt / 0.3), 0, 0.5) if self.joint_parents[j] >= 0 else np.zeros_like(tt)
            jw = (np.stack([np.full(len(v), j), np.full(len(v), p), np.zeros(len(v)), np.zeros(len(v))], 1),
                  np.stack([1 - wp, wp, np.zeros(len(v)), np.zeros(len(v))], 1))
            uv = (np.stack([np.linspace(0.05, 0.95, len(v)), np.full(len(v), 0.1 + 0.8 * j / 31)], 1))
            start = add("body", v, t, uv, jw, "body")
            regress[j] = np.arange(start, start + 4)  # ring 0 is centred on the joint head
        head_j = ji["Head"]

        def rigid(n):
            return (np.stack([np.full(n, head_j), np.zeros(n), np.zeros(n), np.zeros(n)], 1),
                    np.stack([np.ones(n), np.zeros(n), np.zeros(n), np.zeros(n)], 1))

        # head: ellipsoid, front hemisphere textured by orthographic projection (§4.1)
        hv, ht = _sphere(_HEAD_C, _HEAD_R)
        hu = np.stack([0.5 + (hv[:, 0] - _HEAD_C[0]) / (2.4 * _HEAD_R[0]),
                       0.5 - (hv[:, 1] - _HEAD_C[1]) / (2.4 * _HEAD_R[1])], 1)
        hu[hv[:, 2] < _HEAD_C[2]] = [0.02, 0.02]
        add("head", hv, ht, hu, rigid(len(hv)), "face")
        # teeth and tongue: small boxes inside the mouth
        tv, tt, _ = _box((0, 1.73, 0.07), (0, 1.73, 0.10), 0.03, 0.008, rings=2)
        add("teeth", tv, tt, np.full((len(tv), 2), 0.5), rigid(len(tv)), "face")
        gv, gt, _ = _box((0, 1.72, 0.04), (0, 1.72, 0.08), 0.02, 0.006, rings=2)
        add("tongue", gv, gt, np.full((len(gv), 2), 0.5), rigid(len(gv)), "face")
        eye_c = {"right": np.array([-0.032, 1.84, 0.095]), "left": np.array([0.032, 1.84, 0.095])}
        self.eye_vertices = {}
        for side in ("right", "left"):
            ev, et = _sphere(eye_c[side], np.full(3, 0.012), 8, 10)
            euv = np.stack([0.5 + (ev[:, 0] - _HEAD_C[0]) / (2.4 * _HEAD_R[0]),
                            0.5 - (ev[:, 1] - _HEAD_C[1]) / (2.4 * _HEAD_R[1])], 1)
            s = add(f"eye_{side}", ev, et, euv, rigid(len(ev)), "eye")
            self.eye_vertices[side] = np.arange(s, s + len(ev))
        # helmet: an open-face shell taller than the head
        mv, mt = _sphere(_HEAD_C + [0, 0.02, -0.01], _HEAD_R + [0.03, 0.04, 0.03], 12, 16)
        keep_face = ~((mv[:, 2] > _HEAD_C[2] + 0.05) & (np.abs(mv[:, 1] - 1.80) < 0.12))
        mt = mt[keep_face[mt].all(1)]
        add("helmet", mv, mt, np.full((len(mv), 2), 0.5), rigid(len(mv)), "helmet")

        V = np.concatenate(verts).astype(np.float32)
        self.neutral = V
        self.uv = np.concatenate(uvs).astype(np.float32)
        self.skin_joints = np.concatenate(joints).astype(np.uint16)
        self.skin_weights = np.concatenate(weights).astype(np.float32)
        self.parts = {n: Part(n, slice(a, b), np.concatenate(t).astype(np.int32), m)
                      for n, (a, b, t, m) in parts.items()}
        nv = len(V)
        R = np.zeros((31, nv), np.float32)
        for j, idx in regress.items():
            R[j, idx] = 1.0 / len(idx)
        self._regressor = R
        self.normals = vertex_normals(V, np.concatenate([p.triangles for p in self.parts.values()])).astype(np.float32)

        head_like = np.zeros(nv, bool)
        for n in ("head", "teeth", "tongue", "eye_left", "eye_right", "helmet"):
            head_like[self.parts[n].vertices] = True
        self.face_names = list(FACE_NAMES)
        fd = np.zeros((15, nv, 3), np.float32)
        hidx = np.flatnonzero(head_like)
        for k, name in enumerate(self.face_names):
            if name == "head_size":
                # scale(w) = 0.6 + 0.8 w about the neck pivot (w = 0.5: the modelled head)
                fd[k, hidx] = 0.8 * (V[hidx] - _NECK_PIVOT)
            else:
                ax = rng.normal(size=3) * 0.02
                rel = (V[hidx] - _HEAD_C) / _HEAD_R
                fd[k, hidx] = rel * ax * 0.5 * np.clip(rel[:, 2:3] + 1, 0, 2)
        # make the neutral head the w = 0 extreme of head_size (scale 0.6)
        self.neutral = (V - 0.5 * fd[self.face_names.index("head_size")]).astype(np.float32)
        self.face_deltas = fd
        self.body_names = list(BODY_NAMES)
        bd = np.zeros((4, nv, 3), np.float32)
        body = np.zeros(nv, bool)
        body[self.parts["body"].vertices] = True
        y = self.neutral[:, 1]
        torso = body & (np.abs(self.neutral[:, 0]) < 0.2) & (y > 0.95) & (y < 1.62)
        for m, (lo, hi) in enumerate([(1.40, 1.62), (1.20, 1.40), (0.95, 1.20)]):
            sel = torso & (y >= lo) & (y < hi)
            bd[m, sel, 0] = 0.25 * self.neutral[sel, 0]
            bd[m, sel, 2] = 0.15 * self.neutral[sel, 2]
        sel = torso & (y < 1.2)
        bd[3, sel, 0] = 0.15 * self.neutral[sel, 0]
        self.body_deltas = bd
        # animation: visemes open the mouth / move the lips; ARKit units move pieces of the face
        self.anim_names = list(ANIM_NAMES)
        ad = np.zeros((67, nv, 3), np.float32)
        hv0 = self.neutral
        head = np.zeros(nv, bool)
        head[self.parts["head"].vertices] = True
        front = head & (hv0[:, 2] > _HEAD_C[2] + 0.04)
        lower_lip = front & (hv0[:, 1] < 1.735) & (hv0[:, 1] > 1.66)
        upper_lip = front & (hv0[:, 1] >= 1.735) & (hv0[:, 1] < 1.78)
        jaw = lower_lip.copy()
        jaw[self.parts["teeth"].vertices] = False
        jaw[self.parts["tongue"].vertices] = True
        for k, name in enumerate(self.anim_names):
            if name.startswith("viseme_"):
                amt = 0.004 + 0.012 * rng.random()
                ad[k, jaw, 1] = -amt
                ad[k, upper_lip, 1] = amt * 0.2
                ad[k, lower_lip | upper_lip, 0] = hv0[lower_lip | upper_lip, 0] * (rng.random() - 0.5) * 0.4
            elif name.startswith("eyeLook"):
                side = "left" if name.endswith("Left") else "right"
                idx = self.eye_vertices[side]
                d = {"Up": (0, 1), "Down": (0, -1), "In": (-1 if side == "left" else 1, 0),
                     "Out": (1 if side == "left" else -1, 0)}[name[7:-4] if side == "left" else name[7:-5]]
                ad[k, idx, 0] = 0.004 * d[0]
                ad[k, idx, 1] = 0.004 * d[1]
            elif name.startswith("eyeBlink"):
                x_sign = 1 if name.endswith("Left") else -1
                sel = front & (np.abs(hv0[:, 1] - 1.86) < 0.03) & (hv0[:, 0] * x_sign > 0.01)
                ad[k, sel, 1] = -0.01
            elif name == "jawOpen":
                ad[k, jaw, 1] = -0.02
            else:
                region = front & (rng.random(nv) < 0.3)
                ad[k, region] = rng.normal(size=3) * 0.003
        self.anim_deltas = ad
        self.landmark_vertices = np.flatnonzero(front)[np.linspace(0, front.sum() - 1, 68).astype(int)]
        self.landmark_inner = np.ones(68, bool)
        self.landmark_inner[:17] = False
        self.landmark_basis = self.face_deltas[:, self.landmark_vertices]
        self.p_ref = (self.uv[self.landmark_vertices] * 1024 - 0.5).astype(np.float64)
        h = hashlib.sha1(self.neutral.tobytes()).hexdigest()[:8]
        self.version = f"0.0.0-testrig+{h}"
        self.asset_dir = None

    # --- evaluation (same semantics as the real rig) ---
    def face_mesh(self, w):
        return self.neutral + np.tensordot(np.asarray(w, np.float32), self.face_deltas, 1)

    def face_landmarks(self, w):
        return self.face_mesh(w)[self.landmark_vertices]

    def head_size_scale(self, weight):
        """Uniform head scale factor (relative to the 2.00 m base) of a `head_size` weight."""
        return float(0.6 + 0.8 * np.asarray(weight, float))

    def head_size_weight(self, scale):
        """Inverse of `head_size_scale`."""
        return float((np.asarray(scale, float) - 0.6) / 0.8)

    def body_mesh(self, w, v, height_m=None):
        m = self.face_mesh(w) + np.tensordot(np.asarray(v, np.float32), self.body_deltas, 1)
        if height_m is not None:
            body = np.r_[self.parts["body"].vertices, self.parts["head"].vertices]
            m = m * (height_m / m[body, 1].max())
        return m

    def joint_positions(self, verts):
        return self._regressor @ np.asarray(verts, np.float32)

    def eye_centers(self, verts):
        return np.stack([verts[self.eye_vertices["right"]].mean(0), verts[self.eye_vertices["left"]].mean(0)])

    def skin(self, verts, joints, rotations):
        """Linear blend skinning; rotations (31, 3, 3) local to each joint, rest = identity."""
        J = np.asarray(joints, float)
        R = np.asarray(rotations, float)
        G = np.zeros((31, 4, 4))
        for j in range(31):
            L = np.eye(4)
            L[:3, :3] = R[j]
            p = self.joint_parents[j]
            L[:3, 3] = J[j] - (J[p] if p >= 0 else 0)
            G[j] = L if p < 0 else G[p] @ L
        A = G.copy()
        A[:, :3, 3] -= np.einsum("jab,jb->ja", G[:, :3, :3], J)
        M = np.einsum("vk,vkab->vab", self.skin_weights, A[self.skin_joints])
        return np.einsum("vab,vb->va", M[:, :3, :3], verts) + M[:, :3, 3]

    def reference_texture(self):
        img = np.zeros((1024, 1024, 3), np.uint8)
        img[:] = (120, 150, 200)
        return img

    def face_mask(self):
        yy, xx = np.mgrid[0:1024, 0:1024]
        r = np.hypot((xx - 512) / 380.0, (yy - 512) / 470.0)
        return np.clip((1.0 - r) / 0.1, 0, 1).astype(np.float32)

    def body_texture_png(self):
        return _body_texture_png()


@lru_cache(maxsize=1)
def _body_texture_png() -> bytes:
    import cv2

    yy, xx = np.mgrid[0:2048, 0:2048]
    img = np.stack([90 + 40 * ((xx // 128 + yy // 128) % 2), 100 + 0 * xx, 110 + 30 * np.sin(yy / 90.0)], -1)
    ok, buf = cv2.imencode(".png", img.astype(np.uint8))
    return buf.tobytes()


@lru_cache(maxsize=1)
def load_test_rig() -> "StandInRig":
    return StandInRig()
