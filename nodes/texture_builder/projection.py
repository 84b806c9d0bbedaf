"""The face texture by projection: the best camera's photo projected through its calibrated
camera onto the template head, registered to the triangulated landmarks (a step beyond §5.1's
landmark warp).

§5.1 warps the photo into the texture layout by moving least squares on the 178 control points:
each landmark of the photo lands on its layout point, and between them the warp is smooth in
2-D. The head is a 3-D surface seen in perspective, though, and the detector does not fire on the
rig's landmark vertices (the chin's landmark, for one, is detected 6 mm above and 2 cm in front of
its vertex, which lies under the chin: error_model.py), so the rendered chin, mouth corners and
lids came out where the warp put them, not where the photo has them. Here each texel of the
layout is a point of the mid-identity head (:func:`layout_surface`, once per rig, with each face
shape's displacement there and the linear map from the fit's frontal landmark offsets to the
texel's offset), moved by the face weights and offsets fitted to the same landmarks (§5.2's fit,
the exporter's spread of the offsets: the avatar's own head); per capture that head is placed on
the triangulated landmarks by a similarity (the rig's landmark vertices plus the detector's
measured offsets against the landmarks, :func:`register_similarity`) and every texel's point is
projected into the best camera's crop (:func:`projection_grid_map`). Texels the camera sees at a
grazing angle or not at all (under the nose, the jaw's sides), or that fall beyond the photo's
jaw contour, keep the landmark warp (:func:`projection_weight`, :func:`inside_face`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: facing (cosine between the surface normal and the direction to the camera) below which a
#: texel keeps the landmark warp, and the band over which the projection takes over
FACING_MIN, FACING_BAND = 0.25, 0.3
#: σ, in grid cells, of the weight's smoothing
WEIGHT_BLUR_CELLS = 1.5
#: how far (metres) behind the nearest surface seen at its pixel a texel may lie and count as seen
OCCLUSION_TOLERANCE_M = 0.004
#: the z-buffer's cell, in crop pixels (the grid's texels are 8 apart, ≈ 12 crop px)
ZBUFFER_CELL_PX = 8.0


@dataclass
class LayoutSurface:
    """The mid-identity head seen in the texture layout, at the plan's coarse grid points.

    Attributes:
        points: (ny, nx, 3) rig-frame points, metres (NaN where no head is).
        normals: (ny, nx, 3) unit normals, rig frame.
        landmarks: (68, 3) where the detector fires on the mid head: its landmark vertices plus
            the detector's measured mean offsets (error_model.py), rig frame, metres.
    """

    points: np.ndarray
    normals: np.ndarray
    landmarks: np.ndarray
    deltas: np.ndarray | None = None            # (k, ny, nx, 3) the face shapes' displacement per unit weight
    landmark_deltas: np.ndarray | None = None   # (k, 68, 3)
    offsets: np.ndarray | None = None           # (ny·nx, 68) frontal landmark offsets -> the grid's (as exported)
    landmark_offsets: np.ndarray | None = None  # (68, 68) the same at the detector's landmarks


def layout_surface(rig, grid: np.ndarray, detector: str = "dlib") -> LayoutSurface | None:
    """The head's point and normal behind each grid point (ny, nx, 2) texel coordinates of the
    face layout (the rig's layout camera renders the mid identity's head as the layout shows it);
    None for a rig without a layout camera."""
    import cv2

    from avatarbooth.nodes.landmark_detector.error_model import load_error_model
    from avatarbooth.render import rasterize_attributes

    from .delight import layout_head

    head = layout_head(rig)
    if head is None:
        return None
    cam, verts, tris, vnormals = head
    lo, hi = verts.min(0), verts.max(0)
    pos, depth = rasterize_attributes(cam, verts, tris, (verts - lo) / (hi - lo))
    nrm, _ = rasterize_attributes(cam, verts, tris, (vnormals + 1.0) / 2.0)
    seen = (depth < 0.999 * float(depth.max())).astype(np.float32)
    gx, gy = (np.ascontiguousarray(grid[..., k], dtype=np.float32) for k in (0, 1))
    sample = lambda img: cv2.remap(np.ascontiguousarray(img, np.float32), gx, gy, cv2.INTER_LINEAR,  # noqa: E731
                                   borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    cover = sample(seen)
    points = np.stack([sample(pos[..., k]) for k in range(3)], -1) * (hi - lo) + lo
    normals = np.stack([sample(nrm[..., k]) for k in range(3)], -1) * 2.0 - 1.0
    normals /= np.maximum(np.linalg.norm(normals, axis=-1, keepdims=True), 1e-9)
    off = cover < 0.999          # at the head's outline a sample mixes head and background
    points[off], normals[off] = np.nan, np.nan
    model = load_error_model(detector, rig)
    landmarks = verts[np.asarray(rig.landmark_vertices)] + (model.offset if model is not None else 0.0)
    D = np.asarray(rig.face_deltas, np.float64)
    deltas = []
    for d in D:
        dl, dh = d.min(0), d.max(0)
        img, _ = rasterize_attributes(cam, verts, tris, (d - dl) / np.maximum(dh - dl, 1e-12))
        deltas.append(np.stack([sample(img[..., k]) for k in range(3)], -1) * (dh - dl) + dl)
    deltas = np.array(deltas)
    deltas[:, off] = 0.0
    # the face fit's frontal landmark offsets spread over the head as the exporter spreads them
    # (the eyes kept), so the projection's head is the avatar's
    from avatarbooth.rig.face_offsets import landmark_offset_operator

    flat = points.reshape(-1, 3)
    have = np.all(np.isfinite(flat), axis=1)
    offsets = np.zeros((len(flat), 68))
    offsets[have] = landmark_offset_operator(rig, flat[have], pin_eyes=True)
    return LayoutSurface(points.astype(np.float64), normals.astype(np.float64), landmarks, deltas,
                         D[:, np.asarray(rig.landmark_vertices)], offsets,
                         landmark_offset_operator(rig, landmarks, pin_eyes=True))


def register_similarity(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """(s, R, t) minimising Σ |s R src_i + t − dst_i|² (Umeyama 1991): src, dst (n, 3)."""
    a, b = np.asarray(src, np.float64), np.asarray(dst, np.float64)
    ca, cb = a.mean(0), b.mean(0)
    A, B = a - ca, b - cb
    U, S, Vt = np.linalg.svd(B.T @ A / len(a))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    s = float(np.trace(np.diag(S) @ D) / (np.sum(A * A) / len(a)))
    return s, R, cb - s * R @ ca


#: the landmarks the head is placed by: the inner face (brows, nose, eyes, outer lips); the jaw's
#: triangulated depth is the noisiest (σ ≈ 16 mm, error_model.py)
REGISTRATION_LANDMARKS = np.arange(17, 60)


def projection_weight(points: np.ndarray, normals: np.ndarray, camera_center: np.ndarray,
                      depth: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(n,) in [0, 1]: how far a texel takes the projection — facing the camera (cosine past
    :data:`FACING_MIN` over :data:`FACING_BAND`) and not hidden behind the head itself (its camera
    depth within :data:`OCCLUSION_TOLERANCE_M` of the nearest texel's in its z-buffer cell).
    points, normals (n, 3) station frame; depth (n,) camera z, metres; uv (n, 2) crop px."""
    view = np.asarray(camera_center, np.float64)[None] - points
    view /= np.maximum(np.linalg.norm(view, axis=1, keepdims=True), 1e-12)
    facing = np.sum(view * normals, axis=1)
    t = np.clip((facing - FACING_MIN) / FACING_BAND, 0.0, 1.0)
    w = t * t * (3.0 - 2.0 * t)
    cell = np.floor(uv / ZBUFFER_CELL_PX).astype(np.int64)
    cell -= cell.min(0)
    shape = tuple(cell.max(0) + 1)
    zbuf = np.full(shape, np.inf)
    np.minimum.at(zbuf, (cell[:, 0], cell[:, 1]), depth)
    # a texel is compared with the nearest surface of its cell and the cells beside it
    padded = np.pad(zbuf, 1, constant_values=np.inf)
    near = np.min([padded[1 + dx:1 + dx + shape[0], 1 + dy:1 + dy + shape[1]]
                   for dx in (-1, 0, 1) for dy in (-1, 0, 1)], axis=0)
    hidden = depth > near[cell[:, 0], cell[:, 1]] + OCCLUSION_TOLERANCE_M
    return np.where(hidden, 0.0, w)


#: how far inside the photo's jaw contour (fraction of the jaw's width) a texel's projection must
#: fall: beyond it the photo shows hair, ears or the background behind the cheek
FACE_INSET = 0.04


def inside_face(uv: np.ndarray, crop_points: np.ndarray) -> np.ndarray:
    """(n,) bool: crop points ``uv`` (n, 2) inside the photo's face — the jaw contour's hull (68
    landmarks ``crop_points`` (68, 2), crop px) and the band straight above its ends, drawn in by
    :data:`FACE_INSET` of the jaw's width."""
    import cv2

    jaw = np.asarray(crop_points, np.float64)[:17]
    width = float(np.linalg.norm(jaw[16] - jaw[0]))
    top = float(np.min(np.asarray(crop_points)[:, 1])) - 2.0 * width
    poly = np.concatenate([jaw, [[jaw[16, 0], top], [jaw[0, 0], top]]])
    # the hull drawn at a quarter of the crop's resolution, its inside's distance to the edge
    f = 0.25
    lo = np.floor(np.minimum(poly.min(0), uv.min(0))) - 4.0
    hi = np.ceil(np.maximum(poly.max(0), uv.max(0))) + 4.0
    size = np.ceil((hi - lo) * f).astype(int) + 1
    mask = np.zeros((size[1], size[0]), np.uint8)
    cv2.fillConvexPoly(mask, np.round((cv2.convexHull(poly.astype(np.float32))[:, 0] - lo) * f * 16).astype(np.int32), 1,
                       cv2.LINE_8, 4)
    dist = cv2.distanceTransform(mask, cv2.DIST_L2, 3)
    idx = np.clip(np.round((uv - lo) * f).astype(int), 0, size - 1)
    return dist[idx[:, 1], idx[:, 0]] >= FACE_INSET * width * f


def projection_grid_map(surface: LayoutSurface, landmarks_3d: np.ndarray, camera, photo_to_crop,
                        crop_points: np.ndarray, weights=None,
                        landmark_offsets=None) -> tuple[np.ndarray, np.ndarray, dict]:
    """The backward map texel → crop at the grid points by projection, and its weight.

    Args:
        surface: :func:`layout_surface` of the plan's grid.
        landmarks_3d: (68, 3) triangulated landmarks, station metres.
        camera: the best camera (:class:`avatarbooth.cameras.Camera`).
        photo_to_crop: (n, 2) photo px -> (n, 2) crop px (the crop's offset and scale).
        crop_points: (68, 2) the landmarks in crop px.
        weights: (k,) the face weights fitted to the landmarks (§5.2), or None: the mid head.
        landmark_offsets: (68, 2) metres, the same fit's frontal landmark offsets
            (FaceShape.landmark_offsets), spread over the head as the exporter does; or None.
    Returns:
        (grid_map (ny, nx, 2) float32 crop px, weight (ny, nx) float32, info {scale, rms_mm,
        residual_px: the median distance between the photo's landmarks and the placed head's}).
    """
    import cv2

    ny, nx = surface.points.shape[:2]
    sel = REGISTRATION_LANDMARKS
    lms, pts = surface.landmarks, surface.points
    if weights is not None and surface.deltas is not None:
        dw = np.asarray(weights, np.float64) - 0.5
        lms = lms + np.tensordot(dw, surface.landmark_deltas, 1)
        pts = pts + np.tensordot(dw, surface.deltas, 1)
    if landmark_offsets is not None and surface.offsets is not None:
        r = np.asarray(landmark_offsets, np.float64).reshape(68, 2)
        lms = lms + np.c_[surface.landmark_offsets @ r, np.zeros(68)]
        pts = pts + np.c_[surface.offsets @ r, np.zeros(len(surface.offsets))].reshape(pts.shape)
    s, R, t = register_similarity(lms[sel], np.asarray(landmarks_3d, np.float64)[sel])
    placed = s * lms @ R.T + t
    rms_mm = 1000.0 * float(np.sqrt(np.mean(np.sum((placed[sel] - landmarks_3d[sel]) ** 2, axis=1))))
    residual = np.asarray(crop_points, np.float64) - photo_to_crop(camera.project(placed))
    P = pts.reshape(-1, 3)
    have = np.all(np.isfinite(P), axis=1)
    X = s * P[have] @ R.T + t
    N = surface.normals.reshape(-1, 3)[have] @ R.T
    uv = photo_to_crop(camera.project(X))
    depth = camera.to_camera(X)[:, 2]
    # a texel projected far from the photo's face (a registration gone wrong on bad landmarks)
    # or behind the camera takes nothing: the z-buffer and the face test stay the face's size
    cp = np.asarray(crop_points, np.float64)
    span = float(np.max(np.ptp(cp, axis=0)))
    near_face = (np.all(np.isfinite(uv), axis=1) & (depth > 0) & np.isfinite(s) & (s > 0)
                 & np.all(uv >= cp.min(0) - span, axis=1) & np.all(uv <= cp.max(0) + span, axis=1))
    grid_map = np.zeros((ny * nx, 2))
    weight = np.zeros(ny * nx)
    grid_map[have] = np.where(near_face[:, None], uv, 0.0)
    w = np.zeros(len(uv))
    if near_face.any():
        w[near_face] = projection_weight(X[near_face], N[near_face], camera.center, depth[near_face], uv[near_face])
    weight[have] = w
    # a smooth hand-over to the warp: the z-buffer's cells and the grid's step would otherwise
    # draw a jagged edge across the cheeks, seen from the side
    inside = np.zeros(ny * nx, bool)
    cand = weight > 0
    if cand.any():
        inside[cand] = inside_face(grid_map[cand], crop_points)
    weight = np.where(inside, weight, 0.0)
    weight = cv2.GaussianBlur(weight.reshape(ny, nx).astype(np.float32), (0, 0), WEIGHT_BLUR_CELLS).reshape(-1) * have
    info = {"scale": round(s, 4), "rms_mm": round(rms_mm, 2),
            "residual_px": round(float(np.median(np.linalg.norm(residual, axis=1))), 2)}
    return grid_map.reshape(ny, nx, 2).astype(np.float32), weight.reshape(ny, nx).astype(np.float32), info
