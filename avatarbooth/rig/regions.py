"""Which parts of MakeHuman's mesh become which part of the rig (paper §4.1): the frontal face
region that carries the face texture, the jaw-silhouette landmarks, the mouth cavity, and the
vertex table's bookkeeping (split vertices, rows, triangles).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .makehuman import BaseMesh, _read_gray
from .spec import BODY, LANDMARKS_HM08, MPFB, TEETH, TONGUE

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
    from .raster import rasterize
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


# ----------------------------------------------------------------------------------------
# the build's steps: the head region, the split at UV seams, the vertex table
# ----------------------------------------------------------------------------------------

#: the parts of the vertex table, in its order
PARTS_ORDER = ("body", "head", "teeth", "tongue", "eye_right", "eye_left", "helmet")


def _uv_values(uv: np.ndarray, img: np.ndarray) -> np.ndarray:
    """Values (M,) of a grey image (H, W) float at OBJ texture coordinates uv (M, 2) (v up)."""
    return _sample(img, uv[:, 0] * img.shape[1] - 0.5, (1 - uv[:, 1]) * img.shape[0] - 0.5)


@dataclass
class HeadRegion:
    """Which body quads carry the face texture (§4.1), and the landmarks and mouth cavity.

    quads (Q, 4) hm08 body quads, quad_uvs (Q, 4) their OBJ UV indices; in_head (Q,) bool the
    face-textured quads; landmarks (68,) the hm08 vertex of each iBUG landmark; cavity (N,) bool
    the mouth-cavity vertices."""
    quads: np.ndarray
    quad_uvs: np.ndarray
    in_head: np.ndarray
    landmarks: np.ndarray
    cavity: np.ndarray


def head_region(b, fmid_a: np.ndarray) -> HeadRegion:
    """The head part: quads inside the artist face mask (in body-UV space), outside the mouth
    cavity, mostly bound to the head, facing the front on the w = 0.5 face ``fmid_a`` (N, 3) dm;
    every landmark vertex keeps the quads around it (it must carry face-texture UVs, p_ref).
    ``b``: the :class:`~avatarbooth.rig.base_body.BaseBody`."""
    wheel, base, W = b.wheel, b.base, b.weights
    n_all = len(base.verts)
    jHead = b.head_joint
    keep_faces_body = np.all(base.faces <= BODY[1], axis=1)
    mouth_mask_img = _read_gray(wheel, MPFB + "textures/mpfb_inside-mouth.jpg")
    fq = base.faces[keep_faces_body]
    fu = base.face_uvs[keep_faces_body]
    corner_uv = base.uvs[fu]  # (Q, 4, 2)
    head_w = W[:, jHead] + W[:, b.skel.names.index("Neck1")]
    pq = fmid_a[fq]
    nq = np.cross(pq[:, 2] - pq[:, 0], pq[:, 3] - pq[:, 1])
    ears = _uv_values(corner_uv.reshape(-1, 2), _read_gray(wheel, MPFB + "textures/mpfb_ears.jpg")).reshape(-1, 4).mean(1)
    cand = np.all(head_w[fq] > 0.3, axis=1)
    v_ears = np.zeros(n_all)
    v_ears[base.faces.ravel()] = _uv_values(base.uvs[base.face_uvs.ravel()],
                                            _read_gray(wheel, MPFB + "textures/mpfb_ears.jpg"))
    visible = front_visible_vertices(fmid_a, fq[cand], n_all)
    lm_hm08 = jaw_silhouette_landmarks(fmid_a, np.array(LANDMARKS_HM08), W[:, jHead], v_ears, base.mirror,
                                       visible)
    visible[lm_hm08] = True   # lid-margin landmarks sit on the silhouette
    vmouth = np.zeros(n_all)
    vmouth[base.faces.ravel()] = _uv_values(base.uvs[base.face_uvs.ravel()], mouth_mask_img)
    cavity_v = mouth_cavity_vertices(fmid_a, lm_hm08, vmouth, visible)
    in_head = ((ears < 0.3) & np.all(visible[fq], axis=1) & np.all(head_w[fq] > 0.5, axis=1)
               & (nq[:, 2] > 0.05 * np.linalg.norm(nq, axis=1)))
    in_head = _clean_region(fq, in_head, n_all)
    in_head |= np.any(np.isin(fq, lm_hm08), axis=1) & np.all(head_w[fq] > 0.3, axis=1)
    return HeadRegion(fq, fu, in_head, lm_hm08, cavity_v)


@dataclass
class PartSources:
    """The hm08 vertex of each vertex of the mesh parts and their local triangles: the body split
    at its UV seams (one vertex per hm08 vertex and OBJ UV, ``body_uvi`` the UV index), the head
    one vertex per hm08 vertex (its UVs are the face layout's), teeth and tongue."""
    body_src: np.ndarray
    body_uvi: np.ndarray
    body_tris: np.ndarray
    head_src: np.ndarray
    head_tris: np.ndarray
    teeth_src: np.ndarray
    teeth_tris: np.ndarray
    tongue_src: np.ndarray
    tongue_tris: np.ndarray

    @property
    def src_all(self) -> np.ndarray:
        """(Vm,) the hm08 vertex of each mesh row (body, head, teeth, tongue)."""
        return np.concatenate([self.body_src, self.head_src, self.teeth_src, self.tongue_src])


def split_parts(base: BaseMesh, region: HeadRegion) -> PartSources:
    """The mesh parts' vertices and triangles (see :class:`PartSources`)."""
    fq, fu, in_head = region.quads, region.quad_uvs, region.in_head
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
        return src, _quads_to_tris(qi.reshape(-1, 4))

    teeth_src, teeth_tris_local = helper_faces(*TEETH)
    tongue_src, tongue_tris_local = helper_faces(*TONGUE)
    return PartSources(body_src, body_uvi, body_tris_local, head_src, head_tris_local,
                       teeth_src, teeth_tris_local, tongue_src, tongue_tris_local)


@dataclass
class VertexTable:
    """The rig's vertex table: body | head | teeth | tongue | eye_right | eye_left | helmet.

    n: V; sl: part → slice of rows; starts (8,) the parts' first rows; tris: part → (T, 3)
    triangles in table rows; source (V,) int64 the hm08 vertex of each row (−1 for eyes and
    helmet); src_all (Vm,) the hm08 vertex of the mesh rows; neutral (V, 3) F0 in metres (the
    head not yet scaled to head_size w = 0)."""
    n: int
    sl: dict
    starts: np.ndarray
    tris: dict
    source: np.ndarray
    src_all: np.ndarray
    neutral: np.ndarray


def vertex_table(parts: PartSources, neutral_mesh: np.ndarray, eyes, helmet_v: np.ndarray,
                 helmet_t: np.ndarray) -> VertexTable:
    """The vertex table of the mesh parts (their F0 ``neutral_mesh`` (Vm, 3) m), the eyeballs
    (:class:`~avatarbooth.rig.eyeballs.Eyeballs`) and the helmet (vertices, triangles)."""
    counts = [len(parts.body_src), len(parts.head_src), len(parts.teeth_src), len(parts.tongue_src),
              len(eyes.verts["right"]), len(eyes.verts["left"]), len(helmet_v)]
    starts = np.concatenate([[0], np.cumsum(counts)])
    V = int(starts[-1])
    sl = {n: slice(int(starts[i]), int(starts[i + 1])) for i, n in enumerate(PARTS_ORDER)}
    neutral = np.zeros((V, 3))
    neutral[:sl["tongue"].stop] = neutral_mesh
    neutral[sl["eye_right"]] = eyes.verts["right"]
    neutral[sl["eye_left"]] = eyes.verts["left"]
    neutral[sl["helmet"]] = helmet_v
    src_all = parts.src_all
    source = -np.ones(V, dtype=np.int64)
    source[:sl["tongue"].stop] = src_all
    tris = {
        "body": parts.body_tris + starts[0], "head": parts.head_tris + starts[1],
        "teeth": parts.teeth_tris + starts[2], "tongue": parts.tongue_tris + starts[3],
        "eye_right": eyes.tris["right"] + starts[4], "eye_left": eyes.tris["left"] + starts[5],
        "helmet": helmet_t + starts[6],
    }
    return VertexTable(V, sl, starts, tris, source, src_all, neutral)


def landmark_rows(table: VertexTable, lm_hm08: np.ndarray) -> np.ndarray:
    """(68,) the head-part row of each landmark's hm08 vertex; ValueError when one is not on
    the face-textured head."""
    sl = table.sl
    lm_rows = np.array([_row_for(table.source, v, sl, prefer="head") for v in lm_hm08])
    outside = [i for i, r_ in enumerate(lm_rows) if not sl["head"].start <= r_ < sl["head"].stop]
    if outside:
        raise ValueError(f"landmarks {outside} are not on the face-textured head part")
    return lm_rows
