"""The 1024² face texture layout (paper §4.1): an orthographic-like projection of the w = 0.5 face,
folded triangles unfolded into plain skin, and the teeth/tongue patches.
"""
from __future__ import annotations

from dataclasses import dataclass
import numpy as np
from .spec import FACE_TEX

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


def _obj_uv_to_px(uv: np.ndarray, size: int) -> np.ndarray:
    """obj UVs (v up) -> texture pixels (x right, y down)."""
    return np.stack([uv[:, 0] * size - 0.5, (1 - uv[:, 1]) * size - 0.5], 1)
