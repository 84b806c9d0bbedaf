"""Debug and preview pictures of the texture stage: control points (Fig. 9), intermediate
images, before/after, eyes before/after inpainting (Fig. 10), the texture on the rig's head."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .plan import TexturePlan
from .stage import FaceTextureResult

def draw_control_points(image: np.ndarray, points: np.ndarray, radius: int = 3) -> np.ndarray:
    """A copy of image with the 68 landmarks in red and the 110 inserted points in blue (Fig. 9)."""
    import cv2

    out = image.copy()
    r = max(1, int(round(radius * max(image.shape[:2]) / 1024)))
    for i, (x, y) in enumerate(np.asarray(points, np.float64)):
        colour = (0, 0, 255) if i < 68 else (255, 0, 0)
        cv2.circle(out, (int(round(x * 16)), int(round(y * 16))), r * 16, colour, -1, cv2.LINE_AA, shift=4)
    return out


def write_debug_images(folder: str | Path, crop: np.ndarray, result: FaceTextureResult) -> list[str]:
    """``--debug``: warped.png, mask.png, highlight_mask.png, points_source.png (crop with its
    control points), points_result.png (texture with p_ref's control points). Returns paths."""
    import cv2

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    d = result.debug
    images = {
        "warped.png": d["warped"],
        "mask.png": np.clip(d["mask"] * 255 + 0.5, 0, 255).astype(np.uint8),
        "highlight_mask.png": d["highlight_mask"],
        "before_inpaint.png": d["before_inpaint"],
        "points_source.png": draw_control_points(crop, result.control_points),
        "points_result.png": draw_control_points(result.image, result.control_points_ref),
    }
    paths = []
    for name, img in images.items():
        path = folder / name
        cv2.imwrite(str(path), img)
        paths.append(str(path))
    return paths


def _preview(crop: np.ndarray, pts: np.ndarray, image: np.ndarray, found: np.ndarray | None, p_ref: np.ndarray) -> np.ndarray:
    """Before/after picture: the crop with its landmarks | the texture with p_ref (green) and the
    landmarks found on it (red), both 512 px high."""
    import cv2

    h = 512
    s = h / crop.shape[0]
    left = cv2.resize(crop, (int(round(crop.shape[1] * s)), h), interpolation=cv2.INTER_AREA)
    for x, y in pts * s:
        cv2.circle(left, (int(x), int(y)), 2, (0, 0, 255), -1)
    right = cv2.resize(image, (h, h), interpolation=cv2.INTER_AREA)
    k = h / image.shape[0]
    for x, y in p_ref * k:
        cv2.circle(right, (int(x), int(y)), 3, (0, 200, 0), 1)
    if found is not None:
        for x, y in found * k:
            cv2.circle(right, (int(x), int(y)), 1, (0, 0, 255), -1)
    plain = cv2.resize(image, (h, h), interpolation=cv2.INTER_AREA)
    return np.concatenate([left, plain, right], axis=1)


def render_on_rig(rig, texture: np.ndarray, weights: np.ndarray | None = None, size: int = 512) -> np.ndarray | None:
    """Front and side views of the rig's head, eyes and teeth textured with ``texture`` (the
    rig's orthographic preview renderer), face weights ``weights`` (15,) or all 0.5. None when
    the rig has no mesh (the stand-in) or its preview module is missing."""
    try:
        from avatarbooth.rig.preview import render
    except ImportError:
        return None
    if not hasattr(rig, "face_mesh") or not hasattr(rig, "parts"):
        return None
    verts = rig.face_mesh(np.full(len(rig.face_names), 0.5) if weights is None else np.asarray(weights, float))
    parts = [rig.parts[n] for n in ("head", "eye_left", "eye_right", "teeth") if n in rig.parts]
    tris = np.concatenate([p.triangles for p in parts])
    e1 = verts[tris[:, 1]] - verts[tris[:, 0]]
    e2 = verts[tris[:, 2]] - verts[tris[:, 0]]
    fn = np.cross(e1, e2)
    normals = np.zeros_like(verts)
    for k in range(3):
        np.add.at(normals, tris[:, k], fn)
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    lm = verts[np.asarray(rig.landmark_vertices)]
    centre = (lm.min(0) + lm.max(0)) / 2
    scale = 0.65 * size / float(np.ptp(lm[:, 1]))
    views = [render(verts, tris, normals, center=centre, scale=scale, size=(size, size), view=v, uv=rig.uv,
                    textures=[texture], tri_texture=np.zeros(len(tris), int)) for v in ("front", "side")]
    return np.concatenate(views, axis=1)


def _eyes_preview(res: FaceTextureResult, plan: TexturePlan, zoom: int = 3) -> np.ndarray:
    """Both eye ROIs, zoomed: before inpainting | highlight mask in red | after."""
    import cv2

    x0 = min(e.box[0] for e in plan.eyes)
    y0 = min(e.box[1] for e in plan.eyes)
    x1 = max(e.box[2] for e in plan.eyes)
    y1 = max(e.box[3] for e in plan.eyes)
    before = res.debug["before_inpaint"]
    marked = before.copy()
    marked[res.debug["highlight_mask"] > 0] = (0, 0, 255)
    rows = [img[y0:y1, x0:x1] for img in (before, marked, res.image)]
    out = np.concatenate(rows, axis=0)
    return cv2.resize(out, None, fx=zoom, fy=zoom, interpolation=cv2.INTER_NEAREST)
