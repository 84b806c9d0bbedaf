"""The avatar's glTF document: static parts prepared once per rig, per-capture parts per export.

`ExportTemplate(rig)` precomputes everything that does not depend on the captured identity —
the split of the rig into meshes and primitives, index buffers, UVs, skin joints and weights,
the sparse index sets of the 67 animation morphs, the normal-accumulation matrix, the body
texture bytes — so that `build()` for one capture only computes positions, normals, morph
values, joints and inverse bind matrices and writes JSON (DESIGN.md budget: export ≤ 0.15 s).

Layout of a document (glTF 2.0, metres, +Y up, facing +Z, T-pose bind):
  nodes 0..30   the CMU joints (translations only: bind rotations are identity)
  node 31       "Armature", root of the skeleton
  nodes 32..    "Body", "HeadMesh" (head skin, teeth, tongue, eyes) and "Helmet" skinned mesh nodes
                (mesh names never repeat a bone's name: `Head` is the bone)
  skin 0        the 31 joints, inverse bind matrices = translate(−J)
  morph targets the 15 visemes + 52 ARKit units on every mesh they move, names in
                meshes[i].extras.targetNames, POSITION deltas as sparse accessors
materials     PBR metallic-roughness in the .glb; the .vrm adds VRMC_materials_mtoon to each
              (toon shading as VRM consumers expect), and a face thumbnail (meta.thumbnailImage)
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import glb as G
from .identity import head_scale_mapping, skin_vertex_mask, sole_vertex_mask
from .names import ANIM_NAMES, cmu_name

#: mesh groups: node name, materials it takes, VRM firstPerson annotation. The body mesh holds
#: the scalp, ears and neck as well: "auto" lets the consumer cut the triangles skinned to the head
#: bone out of the wearer's view; the face, eyes, mouth and helmet are third-person only.
GROUPS = [
    ("Body", ("body",), "auto"),
    ("HeadMesh", ("face", "eye"), "thirdPersonOnly"),
    ("Helmet", ("helmet",), "thirdPersonOnly"),
]
#: MToon's shaded colour of the skin, as a fraction of its lit colour (a faint warm shade). The
#: face texture keeps the photo's own shading of the nose, eyes and mouth (de-lighting takes out
#: only the low-order light, texture_builder/delight.py), so a deep shade would darken it twice
#: on the side away from the light; 20 London faces in the viewer's light, the seam across the
#: face mask's edge ΔE00 3.09 -> 2.83 (under the chin, where the jaw turns from the light, 4.9–5.7
#: before) with the descriptor distance unchanged (0.521). One shade for the face and the body
#: (scalp, ears, neck), or the two materials would part where the head meets the neck.
SKIN_SHADE = [0.96, 0.93, 0.92]
#: VRMC_materials_mtoon (VRM 1.0 MToon) per material: a soft toon ramp (shadingToonyFactor
#: 0.5, no shift), so the avatar is lit like the rest of a VRM scene
MTOON = {
    "face": {"shadeColorFactor": SKIN_SHADE, "shade_texture": True},
    "eye": {"shadeColorFactor": [0.9, 0.9, 0.9], "shade_texture": True},
    "body": {"shadeColorFactor": SKIN_SHADE, "shade_texture": True},
    "helmet": {"shadeColorFactor": [0.70, 0.71, 0.74], "shade_texture": False},
    # the proxies' grey textures are tinted by baseColorFactor, which MToon's shade does not
    # take: their shade is that tint times the factor here (else the shaded side reads grey)
    "hair": {"shadeColorFactor": [0.62, 0.60, 0.60], "shade_texture": True, "shade_from_base": True},
    "eyebrows": {"shadeColorFactor": [0.75, 0.72, 0.72], "shade_texture": True, "shade_from_base": True},
    "eyelashes": {"shadeColorFactor": [0.8, 0.8, 0.8], "shade_texture": True, "shade_from_base": True},
}


def mtoon_material(material: dict, name: str) -> dict:
    """A copy of one glTF material with its VRMC_materials_mtoon extension (VRM 1.0 MToon:
    base colour = the lit colour, shadeColorFactor × shadeMultiplyTexture = the shaded colour)."""
    spec = MTOON[name]
    shade = list(spec["shadeColorFactor"])
    if spec.get("shade_from_base"):
        base = (material.get("pbrMetallicRoughness") or {}).get("baseColorFactor", [1.0, 1.0, 1.0, 1.0])
        shade = [round(float(b) * s, 5) for b, s in zip(base[:3], shade)]
    ext = {"specVersion": "1.0", "shadeColorFactor": shade,
           "shadingShiftFactor": 0.0, "shadingToonyFactor": 0.5, "giEqualizationFactor": 0.9}
    tex = (material.get("pbrMetallicRoughness") or {}).get("baseColorTexture")
    if spec["shade_texture"] and tex is not None:
        ext["shadeMultiplyTexture"] = {"index": tex["index"]}
    return {**material, "extensions": {"VRMC_materials_mtoon": ext}}


MATERIALS = {
    "face": {"pbrMetallicRoughness": {"baseColorTexture": {"index": 0}, "metallicFactor": 0.0,
                                      "roughnessFactor": 0.65}},
    "eye": {"pbrMetallicRoughness": {"baseColorTexture": {"index": 0}, "metallicFactor": 0.0,
                                     "roughnessFactor": 0.15}},
    "body": {"pbrMetallicRoughness": {"baseColorTexture": {"index": 1}, "metallicFactor": 0.0,
                                      "roughnessFactor": 0.8}},
    "helmet": {"pbrMetallicRoughness": {"baseColorFactor": [0.92, 0.93, 0.95, 1.0], "metallicFactor": 0.3,
                                        "roughnessFactor": 0.3}, "doubleSided": True},
}


@dataclass
class Primitive:
    material: str
    parts: list
    vidx: np.ndarray              # (n,) global vertex indices
    indices: bytes                # triangle indices, local
    index_type: int
    n_indices: int
    uv: bytes | None
    joints: bytes                 # (n, 4) uint8
    weights: bytes                # (n, 4) float32, rows sum to 1
    # animation morphs: per target the local sparse indices; values gathered per export
    sparse_idx_all: bytes = b""                         # local sparse indices, all targets
    sparse_count: list = field(default_factory=list)    # [int]
    gather_rows: np.ndarray | None = None               # (nnz_total,) global vertex index
    gather_targets: np.ndarray | None = None            # (nnz_total,) target index
    seg_starts: np.ndarray | None = None                # (n_nonempty,) start in the concatenation
    nonempty: np.ndarray | None = None                  # (n_nonempty,) target indices
    gather_values: np.ndarray | None = None             # (nnz_total, 3) unscaled deltas
    normal_values: bytes | None = None                  # (nnz_total, 3) float32 normal deltas


@dataclass
class MeshGroup:
    name: str
    first_person: str
    primitives: list
    morph_names: list             # [] or the 67 animation names


def _clean_skin(joints: np.ndarray, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """≤ 4 influences, sorted, unused slots (0 weight) pointing at joint 0, rows summing to 1.

    The validator rejects a joint used twice with weight (ACCESSOR_JOINTS_INDEX_DUPLICATE) and
    warns on a zero weight with a non-zero joint (ACCESSOR_JOINTS_USED_ZERO_WEIGHT).
    """
    j = np.asarray(joints, np.int64).copy()
    w = np.asarray(weights, np.float64).copy()
    w[w < 1e-6] = 0.0
    # merge duplicate joints within a row
    for a in range(4):
        for b in range(a + 1, 4):
            dup = (j[:, a] == j[:, b]) & (w[:, b] > 0) & (w[:, a] > 0)
            w[dup, a] += w[dup, b]
            w[dup, b] = 0.0
    order = np.argsort(-w, axis=1, kind="stable")
    w = np.take_along_axis(w, order, 1)
    j = np.take_along_axis(j, order, 1)
    s = w.sum(1, keepdims=True)
    if np.any(s <= 0):
        raise ValueError(f"{int((s <= 0).sum())} rig vertices have no skin weight")
    w /= s
    j[w == 0] = 0
    w32 = w.astype(np.float32)
    # put the float32 rounding residue on the largest weight
    w32[:, 0] += (1.0 - w32.astype(np.float64).sum(1)).astype(np.float32)
    return j.astype(np.uint8), w32


def _normal_matrix(verts: np.ndarray, tris: np.ndarray):
    """Sparse (V, T) matrix summing area-weighted face normals into welded vertex normals."""
    from scipy import sparse

    nv, nt = len(verts), len(tris)
    inc = sparse.csr_matrix((np.ones(3 * nt, np.float32), (tris.reshape(-1), np.repeat(np.arange(nt), 3))),
                            shape=(nv, nt))
    # weld vertices at identical positions (UV seams, part boundaries) so normals are smooth there
    _, group = np.unique(np.round(verts.astype(np.float64), 6), axis=0, return_inverse=True)
    group = group.reshape(-1)
    W = sparse.csr_matrix((np.ones(nv, np.float32), (np.arange(nv), group)), shape=(nv, group.max() + 1))
    return (W @ (W.T @ inc)).tocsr()


def _collar_below_the_head(rig, body_bgr: np.ndarray) -> np.ndarray:
    """The body texture with its collar below the head part
    (:func:`avatarbooth.rig.textures.collar_below_the_head`), on the mid identity the rig's
    textures were drawn on."""
    from avatarbooth.rig.spec import JOINT_NAMES
    from avatarbooth.rig.texturing import collar_top_m
    from avatarbooth.rig.textures import collar_below_the_head

    mid = np.asarray(rig.neutral, np.float64) + 0.5 * np.asarray(rig.face_deltas, np.float64).sum(0)
    joints = rig.joint_positions(mid)
    top = collar_top_m(mid, np.asarray(rig.landmark_vertices), joints)
    neck_y = float(joints[JOINT_NAMES.index("Neck"), 1])
    head, body = rig.parts["head"], rig.parts["body"]
    s = body_bgr.shape[0]
    return collar_below_the_head(body_bgr, np.asarray(rig.uv, np.float64)[body.vertices] * s - 0.5,
                                 np.asarray(body.triangles) - body.vertices.start, mid[body.vertices],
                                 (neck_y + 0.005, top), float(mid[head.vertices, 1].min()))


def _keep_mask(rig, face_mask: np.ndarray) -> np.ndarray:
    """(H, W) float32 in [0, 1]: texels a bare (helmet-less) head keeps from the face texture.

    The face mask I_mask, plus the UV islands of the face-textured parts that are not head skin
    (eyeballs, teeth, tongue — they live outside the mask in the layout), dilated by 4 texels.
    """
    import cv2

    h, w = face_mask.shape
    islands = np.zeros((h, w), np.uint8)
    for name, part in rig.parts.items():
        if part.material in ("face", "eye") and name != "head":
            px = (np.asarray(rig.uv, np.float64)[np.asarray(part.triangles)] * (w, h) - 0.5)
            cv2.fillPoly(islands, np.round(px).astype(np.int32), 255)
    islands = cv2.dilate(islands, np.ones((9, 9), np.uint8))
    return np.maximum(face_mask, islands.astype(np.float32) / 255.0)


class ExportTemplate:
    """Everything about the avatar file that is the same for every capture of one rig."""

    def __init__(self, rig, *, body_jpeg_quality: int = 90, max_body_png_bytes: int = 2_000_000,
                 with_normal_targets: bool = True):
        import cv2

        self.rig = rig
        self.joint_names = [cmu_name(n) for n in rig.joint_names]
        self.joint_parents = [int(p) for p in rig.joint_parents]
        if len(self.joint_names) != 31:
            raise ValueError(f"rig has {len(self.joint_names)} joints, expected the 31 CMU joints")
        nf, nb = len(rig.face_names), len(rig.body_names)
        nv = len(rig.neutral)
        self.basis = np.ascontiguousarray(
            np.concatenate([np.asarray(rig.face_deltas, np.float32), np.asarray(rig.body_deltas, np.float32)])
            .reshape(nf + nb, nv * 3))
        self.skin_mask = skin_vertex_mask(rig)
        self.sole_mask = sole_vertex_mask(rig)
        self.mapping = head_scale_mapping(rig)
        self.anim_names = list(rig.anim_names)
        missing = [n for n in ANIM_NAMES if n not in self.anim_names]
        if missing:
            raise ValueError(f"rig lacks animation morphs {missing[:5]}…")
        anim = np.asarray(rig.anim_deltas, np.float32)
        anim_moved = np.abs(anim).max(2) > 1e-7          # (67, V)
        self.anim = anim
        joints, weights = _clean_skin(rig.skin_joints, rig.skin_weights)
        uv = np.asarray(rig.uv, np.float32)
        all_tris = np.concatenate([np.asarray(p.triangles, np.int64) for p in rig.parts.values()])
        self.normal_matrix = _normal_matrix(np.asarray(rig.neutral), all_tris)
        self.all_tris = all_tris

        # the body part's skin inside the head's openings moves to the face primitive
        # (avatarbooth.rig.face_holes): the photo's eyes, nostrils and mouth corners, not toned rims
        from avatarbooth.rig.face_holes import face_hole_triangles

        hole_t, hole_src, hole_px = face_hole_triangles(rig)
        hole_keep = {}
        hole_tris = np.zeros((0, 3), np.int64)
        hole_uv = np.zeros((0, 2), np.float32)
        if len(hole_t) and "body" in rig.parts:
            keep = np.ones(len(rig.parts["body"].triangles), bool)
            keep[hole_t] = False
            hole_keep["body"] = keep
            hole_tris = np.asarray(rig.parts["body"].triangles, np.int64)[hole_t]
            hole_uv = ((np.asarray(hole_px, np.float64) + 0.5) / rig.face_texture_size).astype(np.float32)
        self.face_hole_triangles = int(len(hole_t))
        # where each vertex lies in the face layout (the layout camera on the mid identity), for
        # the texture coordinates of geometry moved after the texture was made (texel_shift)
        from avatarbooth.rig.face_holes import layout_camera

        self.layout_camera = layout_camera(rig)
        self.layout_points = (np.asarray(rig.face_mesh(np.full(nf, 0.5)), np.float64)
                              if self.layout_camera is not None else None)
        # the face-offset spreading's per-rig matrices, built now rather than on the first export
        from avatarbooth.rig.face_offsets import spread_landmark_offsets

        spread_landmark_offsets(rig, np.zeros((68, 2)), pin_eyes=True)

        # group the parts into meshes and primitives
        by_material = {}
        for part in rig.parts.values():
            by_material.setdefault(part.material, []).append(part)
        unknown = set(by_material) - {m for _, ms, _ in GROUPS for m in ms}
        if unknown:
            raise ValueError(f"rig parts use unknown materials {sorted(unknown)}")
        self.groups: list[MeshGroup] = []
        for gname, materials, fp in GROUPS:
            prims = []
            for mat in materials:
                parts = by_material.get(mat, [])
                if not parts:
                    continue
                vidx = np.concatenate([np.arange(nv)[p.vertices] for p in parts])
                local = np.full(nv, -1, np.int64)
                local[vidx] = np.arange(len(vidx))
                tris = np.concatenate([np.asarray(p.triangles, np.int64)[hole_keep[p.name]]
                                       if p.name in hole_keep else np.asarray(p.triangles, np.int64) for p in parts])
                lt = local[tris]
                if (lt < 0).any():
                    raise ValueError(f"rig part triangles of material {mat!r} use vertices outside their parts")
                prim_uv = uv[vidx]
                if mat == "face" and len(hole_src):
                    # the body skin seen through the head's openings, drawn with the face texture
                    extra = np.full(nv, -1, np.int64)
                    extra[hole_src] = len(vidx) + np.arange(len(hole_src))
                    lt = np.concatenate([lt, extra[hole_tris]])
                    vidx = np.concatenate([vidx, hole_src])
                    prim_uv = np.concatenate([prim_uv, hole_uv])
                itype = G.USHORT if len(vidx) < 65535 else G.UINT
                idx = lt.astype(np.uint16 if itype == G.USHORT else np.uint32).reshape(-1)
                prims.append(Primitive(
                    material=mat, parts=[p.name for p in parts], vidx=vidx,
                    indices=idx.tobytes(), index_type=itype, n_indices=len(idx),
                    uv=None if mat == "helmet" else np.ascontiguousarray(prim_uv, np.float32).tobytes(),
                    joints=joints[vidx].tobytes(), weights=weights[vidx].tobytes()))
            if not prims:
                continue
            moved = any(anim_moved[:, p.vidx].any() for p in prims)
            group = MeshGroup(gname, fp, prims, list(self.anim_names) if moved else [])
            if moved:
                for p in prims:
                    m = anim_moved[:, p.vidx]                     # (67, n)
                    t_idx, l_idx = np.nonzero(m)                  # sorted by target, then vertex
                    counts = m.sum(1)
                    p.sparse_count = [int(c) for c in counts]
                    itype = np.uint16 if len(p.vidx) < 65535 else np.uint32
                    starts = np.r_[0, np.cumsum(counts)[:-1]]
                    p.sparse_idx_all = l_idx.astype(itype).tobytes()
                    p.gather_rows = p.vidx[l_idx]
                    p.gather_targets = t_idx
                    p.nonempty = np.flatnonzero(counts)
                    p.seg_starts = starts[p.nonempty]
                    p.gather_values = anim[t_idx, p.gather_rows]  # (nnz, 3) unscaled deltas
            self.groups.append(group)
        if with_normal_targets:
            self._normal_deltas(rig, anim)

        # textures: the body texture with its collar below the head part, encoded once (JPEG
        # when the PNG is large)
        body = rig.body_texture_png()
        mime = "image/png" if body[:8] == b"\x89PNG\r\n\x1a\n" else "image/jpeg"
        img = cv2.imdecode(np.frombuffer(body, np.uint8), cv2.IMREAD_COLOR)
        if img is not None:
            img = _collar_below_the_head(rig, img)
            if mime == "image/png" and len(body) > max_body_png_bytes:
                ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, body_jpeg_quality])
                mime = "image/jpeg"
            else:
                params = [cv2.IMWRITE_PNG_COMPRESSION, 6] if mime == "image/png" else [cv2.IMWRITE_JPEG_QUALITY, body_jpeg_quality]
                ok, buf = cv2.imencode(".png" if mime == "image/png" else ".jpg", img, params)
            body = buf.tobytes()
        self.body_image = body
        self.body_mime = mime
        self.face_mask = np.asarray(rig.face_mask(), np.float32)
        self.bare_head_keep = _keep_mask(rig, self.face_mask)

    def _normal_deltas(self, rig, anim):
        """NORMAL morph deltas, once per rig: n(M_ref + Δ_t) − n(M_ref) on each target's sparse set.

        M_ref is a mid identity (all face weights 0.5, no body shape). Normals barely depend on
        identity and not at all on scale, so these static deltas serve every avatar.
        """
        w = np.full(len(rig.face_names), 0.5, np.float32)
        ref = (np.asarray(rig.neutral, np.float32) + np.tensordot(w, np.asarray(rig.face_deltas, np.float32), 1))
        n_ref = self.vertex_normals(ref)
        prims = [p for g in self.groups if g.morph_names for p in g.primitives if p.gather_rows is not None]
        out = {id(p): np.zeros((len(p.gather_rows), 3), np.float32) for p in prims}
        for t in range(len(self.anim_names)):
            rows = [(p, np.flatnonzero(p.gather_targets == t)) for p in prims]
            if not any(len(r) for _, r in rows):
                continue
            n_t = self.vertex_normals(ref + anim[t])
            for p, r in rows:
                if len(r):
                    v = p.gather_rows[r]
                    out[id(p)][r] = n_t[v] - n_ref[v]
        for p in prims:
            p.normal_values = out[id(p)].tobytes()

    # ----------------------------------------------------------------------------------------
    def vertex_normals(self, verts: np.ndarray) -> np.ndarray:
        """(V, 3) float32 unit normals of the baked mesh (area-weighted, welded at seams)."""
        t = self.all_tris
        fn = np.cross(verts[t[:, 1]] - verts[t[:, 0]], verts[t[:, 2]] - verts[t[:, 0]])
        n = self.normal_matrix @ fn
        ln = np.linalg.norm(n, axis=1, keepdims=True)
        bad = ln[:, 0] < 1e-20
        n = n / np.where(ln < 1e-20, 1.0, ln)
        n[bad] = (0.0, 1.0, 0.0)
        return n.astype(np.float32)

    def texel_shift(self, moved: np.ndarray) -> np.ndarray | None:
        """(V, 2) texture-coordinate offsets (glTF UV units) for vertices moved by ``moved`` (V, 3)
        metres after the face texture was made for their unmoved place (the closed lips' seam and
        the unfolding of folded face shapes: the texture builder's head has neither): each such
        vertex takes the texel its new place has in the face layout, as the layout camera sees the
        head, so it shows what the photo shows there rather than carrying its old texel along
        (a mouth damped 5 mm lower otherwise wore the photo's lips 5 mm low: a pouty mouth).
        None when nothing moved or the rig has no layout camera."""
        d = np.asarray(moved, np.float64)
        rows = np.flatnonzero(np.abs(d).max(1) > 1e-7)
        if self.layout_camera is None or not len(rows):
            return None
        at = self.layout_points[rows]
        cam = self.layout_camera
        out = np.zeros((len(d), 2), np.float32)
        out[rows] = (cam.project(at + d[rows]) - cam.project(at)) / float(self.rig.face_texture_size)
        return out

    def build(self, baked, face_image: bytes, face_mime: str, *, helmet: bool, asset_extras: dict,
              vrm_ext: dict | None = None, vrm_builder=None,
              thumbnail: bytes | None = None, body_image: tuple[bytes, str] | None = None,
              proxies: list | None = None, normals: np.ndarray | None = None,
              uv_shift: np.ndarray | None = None) -> tuple[dict, dict, bytes, bytes]:
        """(glb document, vrm document, glb BIN chunk, vrm BIN chunk) for one baked identity;
        `body_image` (bytes, mime) replaces the template's body texture (e.g. toned to the
        subject's skin); `uv_shift` (V, 2) is added to the face material's texture coordinates
        (:meth:`texel_shift`).

        `vrm_builder(morph_nodes, first_person)` returns the VRMC_vrm object; `thumbnail` (JPEG
        bytes) becomes the .vrm's meta.thumbnailImage (an image only the .vrm carries).
        """
        verts = baked.vertices
        normals = self.vertex_normals(verts) if normals is None else normals   # (already made for the hair)
        buf = G.BufferLayout()
        accessors, meshes, nodes = [], [], []
        J = baked.joints
        nj = len(self.joint_names)
        for i, name in enumerate(self.joint_names):
            p = self.joint_parents[i]
            t = J[i] - (J[p] if p >= 0 else 0.0)
            node = {"name": name, "translation": [float(x) for x in np.float32(t)]}
            kids = [c for c in range(nj) if self.joint_parents[c] == i]
            if kids:
                node["children"] = kids
            nodes.append(node)
        root = self.joint_parents.index(-1)
        nodes.append({"name": "Armature", "children": [root]})
        ibm = np.zeros((nj, 4, 4), np.float32)
        ibm[:] = np.eye(4, dtype=np.float32)
        ibm[:, 3, :3] = -np.float32(J)          # column-major: translation in the last column
        accessors.append(G.accessor(buf.add(ibm.tobytes()), G.FLOAT, nj, "MAT4"))
        ibm_acc = 0

        materials, mat_index = [], {}
        anim_scale = np.float32(baked.anim_scale)
        morph_nodes, first_person = {}, {}
        mesh_nodes = []
        for group in self.groups:
            if group.name == "Helmet" and not helmet:
                continue
            prims_json = []
            for p in group.primitives:
                if p.material not in mat_index:
                    mat_index[p.material] = len(materials)
                    materials.append({"name": p.material, **MATERIALS[p.material]})
                pos = verts[p.vidx]
                attrs = {}
                accessors.append(G.accessor(buf.add(pos.tobytes(), G.ARRAY_BUFFER), G.FLOAT, len(pos), "VEC3",
                                            vmin=pos.min(0), vmax=pos.max(0)))
                attrs["POSITION"] = len(accessors) - 1
                accessors.append(G.accessor(buf.add(normals[p.vidx].tobytes(), G.ARRAY_BUFFER), G.FLOAT,
                                            len(pos), "VEC3"))
                attrs["NORMAL"] = len(accessors) - 1
                if p.uv is not None:
                    uv = p.uv
                    if uv_shift is not None and p.material == "face":
                        uv = np.frombuffer(p.uv, np.float32).reshape(-1, 2) + uv_shift[p.vidx]
                        uv = uv.astype(np.float32).tobytes()
                    accessors.append(G.accessor(buf.add(uv, G.ARRAY_BUFFER), G.FLOAT, len(pos), "VEC2"))
                    attrs["TEXCOORD_0"] = len(accessors) - 1
                accessors.append(G.accessor(buf.add(p.joints, G.ARRAY_BUFFER), G.UBYTE, len(pos), "VEC4"))
                attrs["JOINTS_0"] = len(accessors) - 1
                accessors.append(G.accessor(buf.add(p.weights, G.ARRAY_BUFFER), G.FLOAT, len(pos), "VEC4"))
                attrs["WEIGHTS_0"] = len(accessors) - 1
                accessors.append(G.accessor(buf.add(p.indices, G.ELEMENT_ARRAY_BUFFER), p.index_type,
                                            p.n_indices, "SCALAR"))
                prim = {"attributes": attrs, "indices": len(accessors) - 1, "material": mat_index[p.material],
                        "mode": 4}
                if group.morph_names:
                    prim["targets"] = self._targets(p, anim_scale, buf, accessors)
                prims_json.append(prim)
            mesh = {"name": group.name, "primitives": prims_json}
            if group.morph_names:
                mesh["extras"] = {"targetNames": list(group.morph_names)}
            meshes.append(mesh)
            node_i = len(nodes)
            nodes.append({"name": group.name, "mesh": len(meshes) - 1, "skin": 0})
            mesh_nodes.append(node_i)
            first_person[node_i] = group.first_person
            if group.morph_names:
                morph_nodes[node_i] = list(group.morph_names)

        images = [{"name": "face", "mimeType": face_mime, "bufferView": buf.add(face_image)},
                  {"name": "body", "mimeType": body_image[1] if body_image else self.body_mime,
                   "bufferView": buf.add(body_image[0] if body_image else self.body_image)}]
        textures = [{"sampler": 0, "source": 0, "name": "face"}, {"sampler": 1, "source": 1, "name": "body"}]
        samplers = [{"magFilter": 9729, "minFilter": 9987, "wrapS": 33071, "wrapT": 33071},
                    {"magFilter": 9729, "minFilter": 9987, "wrapS": 10497, "wrapT": 10497}]
        if proxies:
            from .hair import add_proxy_meshes

            for node_i, fp, names in add_proxy_meshes(
                    proxies, head_joint=self.joint_names.index("Head"), anim_names=self.anim_names,
                    anim_scale=float(anim_scale), buf=buf, accessors=accessors, meshes=meshes, nodes=nodes,
                    materials=materials, textures=textures, images=images, samplers=samplers):
                mesh_nodes.append(node_i)
                first_person[node_i] = fp
                if names:
                    morph_nodes[node_i] = names
        binary = buf.tobytes()
        doc = {
            "asset": {"version": "2.0", "generator": "avatarbooth exporter",
                      "copyright": "Likeness of the captured person; template rig from MakeHuman assets (CC0)",
                      "extras": {"avatarbooth": asset_extras}},
            "scene": 0,
            "scenes": [{"name": "avatar", "nodes": [nj] + mesh_nodes}],
            "nodes": nodes,
            "meshes": meshes,
            "skins": [{"name": "CMU", "inverseBindMatrices": ibm_acc, "joints": list(range(nj)), "skeleton": root}],
            "materials": materials,
            "textures": textures,
            "samplers": samplers,
            "images": images,
            "accessors": accessors,
            "bufferViews": buf.views,
            "buffers": [{"byteLength": len(binary)}],
        }
        vrm_doc, vrm_binary = None, binary
        if vrm_builder is not None:
            vrm_doc = dict(doc)
            vrm_doc["asset"] = {**doc["asset"], "generator": "avatarbooth exporter (VRM 1.0)"}
            vrm_doc["extensionsUsed"] = ["VRMC_vrm", "VRMC_materials_mtoon"]
            vrm_doc["materials"] = [mtoon_material(m, m["name"]) for m in materials]
            ext = dict(vrm_builder(morph_nodes, first_person))
            if thumbnail:
                # the thumbnail lives in the .vrm's buffer only: appended after the shared bytes
                views = [dict(v) for v in buf.views]
                offset = len(binary)
                views.append({"buffer": 0, "byteOffset": offset, "byteLength": len(thumbnail)})
                vrm_binary = binary + bytes(thumbnail) + b"\0" * ((-len(thumbnail)) % 4)
                vrm_doc["bufferViews"] = views
                vrm_doc["buffers"] = [{"byteLength": len(vrm_binary)}]
                vrm_doc["images"] = images + [{"name": "thumbnail", "mimeType": "image/jpeg",
                                               "bufferView": len(views) - 1}]
                ext["meta"] = {**ext["meta"], "thumbnailImage": len(vrm_doc["images"]) - 1}
            vrm_doc["extensions"] = {"VRMC_vrm": ext}
        return doc, vrm_doc, binary, vrm_binary

    def _targets(self, p: Primitive, anim_scale, buf, accessors) -> list:
        """Sparse POSITION morph targets of one primitive (deltas × avatar/head scale)."""
        n = len(p.vidx)
        targets = [None] * len(self.anim_names)
        if p.gather_rows is not None and len(p.gather_rows):
            vals = (p.gather_values * anim_scale).astype(np.float32)
            vmin = np.minimum.reduceat(vals, p.seg_starts, axis=0)
            vmax = np.maximum.reduceat(vals, p.seg_starts, axis=0)
            vview = buf.add(vals.tobytes())
            nview = buf.add(p.normal_values) if p.normal_values is not None else None
            iview = buf.add(p.sparse_idx_all)
            itype = G.USHORT if n < 65535 else G.UINT
            isz = 2 if itype == G.USHORT else 4
            for k, t in enumerate(p.nonempty):
                c = p.sparse_count[t]
                lo, hi = vmin[k], vmax[k]
                if c < n:  # implicit zeros count toward min/max
                    lo, hi = np.minimum(lo, 0), np.maximum(hi, 0)
                start = int(p.seg_starts[k])
                sp = {"count": c,
                      "indices": {"bufferView": iview, "byteOffset": start * isz, "componentType": itype},
                      "values": {"bufferView": vview, "byteOffset": start * 12}}
                accessors.append(G.accessor(None, G.FLOAT, n, "VEC3", vmin=lo, vmax=hi, sparse=sp))
                targets[t] = {"POSITION": len(accessors) - 1}
                if nview is not None:
                    spn = {"count": c, "indices": sp["indices"],
                           "values": {"bufferView": nview, "byteOffset": start * 12}}
                    accessors.append(G.accessor(None, G.FLOAT, n, "VEC3", sparse=spn))
                    targets[t]["NORMAL"] = len(accessors) - 1
        with_normals = p.normal_values is not None
        zero_n = None
        for t in range(len(targets)):
            if targets[t] is None:   # a target that does not move this primitive: all zeros
                accessors.append(G.accessor(None, G.FLOAT, n, "VEC3", vmin=[0, 0, 0], vmax=[0, 0, 0]))
                targets[t] = {"POSITION": len(accessors) - 1}
                if with_normals:
                    if zero_n is None:
                        accessors.append(G.accessor(None, G.FLOAT, n, "VEC3"))
                        zero_n = len(accessors) - 1
                    targets[t]["NORMAL"] = zero_n
        return targets
