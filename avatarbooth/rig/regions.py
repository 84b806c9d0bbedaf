"""Which parts of MakeHuman's mesh become which part of the rig (paper §4.1): the frontal face
region that carries the face texture, the jaw-silhouette landmarks, the mouth cavity, and the
vertex table's bookkeeping (split vertices, rows, triangles).
"""
from __future__ import annotations

import numpy as np
from .makehuman import BaseMesh
from .spec import BODY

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
