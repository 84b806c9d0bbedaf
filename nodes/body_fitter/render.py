"""The rig rendered into the depth camera (paper §5.3.1: for a_0 / a_m of Eq. 4, and synthetic
inputs): z-buffer depth maps, the station's background plate, simulated sensor frames."""
from __future__ import annotations

import numpy as np

from avatarbooth.cameras import Camera

from .height import pixel_rays

def render_depth(vertices: np.ndarray, triangles: np.ndarray, camera: Camera) -> np.ndarray:
    """Z-buffer rasterization of a triangle mesh into a camera: (H, W) float32 camera z, metres.

    0 where no triangle covers a pixel centre. OpenCV 5's ``cv2.triangleRasterizeDepth`` does
    the work in C++: it images an OpenGL-style centred pinhole (x right, y up, looking down −z,
    principal point at the buffer centre, vertical field of view), so our K maps onto it by
    scaling x by f_x / f_y and shearing x' = x + a z, y' = y + b z for the principal point, which
    leaves z and so the depth buffer exact. :func:`render_depth_numpy` is the slow pure-numpy
    reference (used by the tests to check this mapping). Distortion is ignored.

    Args:
        vertices: (V, 3) station metres; triangles: (T, 3) int indices.
    """
    import cv2

    if not hasattr(cv2, "triangleRasterizeDepth"):
        return render_depth_numpy(vertices, triangles, camera)
    w, h = camera.image_size
    K = camera.K
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    Xc = camera.to_camera(vertices)
    x, y, z = Xc[:, 0], Xc[:, 1], Xc[:, 2]
    a = (cx - (w - 1) / 2.0) / fy
    b = (cy - (h - 1) / 2.0) / fy
    xs = (fx * x + K[0, 1] * y) / fy + a * z
    ys = y + b * z
    rv = np.ascontiguousarray(np.stack([xs, -ys, -z], axis=1), dtype=np.float32)
    tris = np.ascontiguousarray(np.asarray(triangles), dtype=np.int32)
    z_far = 100.0
    depth = np.full((h, w), z_far, np.float32)
    settings = cv2.TriangleRasterizeSettings()
    settings.setCullingMode(cv2.RASTERIZE_CULLING_NONE)
    fov = 2.0 * np.arctan((h / 2.0) / fy)
    depth = cv2.triangleRasterizeDepth(rv, tris, depth, np.eye(4), float(fov), 0.05, z_far, settings)
    depth = np.asarray(depth, np.float32)
    depth[depth >= z_far * 0.999] = 0.0
    return depth


def render_depth_numpy(vertices: np.ndarray, triangles: np.ndarray, camera: Camera, max_bbox_px: int = 12) -> np.ndarray:
    """Pure-numpy z-buffer rasterization (the reference for :func:`render_depth`), same output.

    0 where no triangle covers a pixel centre. Vectorised: triangles whose pixel bounding box
    fits ``max_bbox_px`` are rasterized together, one offset within the box at a time; larger
    ones one by one. Depth is interpolated linearly in screen space (fine at these sizes).

    Args:
        vertices: (V, 3) station metres; triangles: (T, 3) int indices.
    """
    w, h = camera.image_size
    Xc = camera.to_camera(vertices)
    z = Xc[:, 2]
    uv = camera.project(vertices)
    tri = np.asarray(triangles, np.int64)
    tri = tri[np.all(z[tri] > 0.05, axis=1)]
    P = uv[tri]                       # (T, 3, 2)
    Z = z[tri]                        # (T, 3)
    lo = np.floor(P.min(axis=1)).astype(np.int64) + 1   # first integer pixel centre >= min
    lo = np.maximum(lo, 0)
    hi = np.floor(P.max(axis=1)).astype(np.int64)
    hi = np.minimum(hi, [w - 1, h - 1])
    keep = np.all(hi >= lo, axis=1)
    P, Z, lo, hi = P[keep], Z[keep], lo[keep], hi[keep]
    ext = hi - lo + 1
    small = np.all(ext <= max_bbox_px, axis=1)
    zbuf = np.full(h * w, np.inf, np.float64)

    def raster(P, Z, lo, ext_max):
        x0, y0 = P[:, 0, 0], P[:, 0, 1]
        e1 = P[:, 1] - P[:, 0]
        e2 = P[:, 2] - P[:, 0]
        det = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
        ok = np.abs(det) > 1e-12
        P_, Z_, lo_, e1, e2, det, x0, y0 = P[ok], Z[ok], lo[ok], e1[ok], e2[ok], det[ok], x0[ok], y0[ok]
        for dy in range(ext_max[1]):
            for dx in range(ext_max[0]):
                px = lo_[:, 0] + dx
                py = lo_[:, 1] + dy
                rx, ry = px - x0, py - y0
                b1 = (rx * e2[:, 1] - ry * e2[:, 0]) / det
                b2 = (e1[:, 0] * ry - e1[:, 1] * rx) / det
                b0 = 1 - b1 - b2
                inside = (b0 >= 0) & (b1 >= 0) & (b2 >= 0) & (px < w) & (py < h)
                if not inside.any():
                    continue
                zz = (b0 * Z_[:, 0] + b1 * Z_[:, 1] + b2 * Z_[:, 2])[inside]
                idx = (py * w + px)[inside]
                np.minimum.at(zbuf, idx, zz)

    emax = ext.max(axis=1)
    for lo_e, hi_e in ((0, 2), (3, 4), (5, 8), (9, max_bbox_px)):   # buckets: few offsets for tiny triangles
        sel = small & (emax >= lo_e) & (emax <= hi_e)
        if sel.any():
            raster(P[sel], Z[sel], lo[sel], ext[sel].max(axis=0))
    for i in np.flatnonzero(~small):   # large triangles: the whole box at once
        (x0, y0), e1, e2 = P[i, 0], P[i, 1] - P[i, 0], P[i, 2] - P[i, 0]
        det = e1[0] * e2[1] - e1[1] * e2[0]
        if abs(det) < 1e-12:
            continue
        py, px = np.mgrid[lo[i, 1]:hi[i, 1] + 1, lo[i, 0]:hi[i, 0] + 1]
        rx, ry = px - x0, py - y0
        b1 = (rx * e2[1] - ry * e2[0]) / det
        b2 = (e1[0] * ry - e1[1] * rx) / det
        b0 = 1 - b1 - b2
        inside = (b0 >= 0) & (b1 >= 0) & (b2 >= 0)
        zz = (b0 * Z[i, 0] + b1 * Z[i, 1] + b2 * Z[i, 2])[inside]
        np.minimum.at(zbuf, (py * w + px)[inside], zz)
    zbuf[~np.isfinite(zbuf)] = 0.0
    return zbuf.reshape(h, w).astype(np.float32)


def body_triangles(rig) -> np.ndarray:
    """(T, 3) triangles of every skin-coloured part the depth sensor sees (the helmet excluded:
    the subject wears none in the booth)."""
    tris = [p.triangles for name, p in rig.parts.items() if getattr(p, "material", "") != "helmet" and name != "helmet"]
    return np.concatenate(tris, axis=0)


def station_plate(camera: Camera, wall_z: float = -1.2, max_range_m: float = 4.5) -> np.ndarray:
    """(H, W) float32 camera z (metres) of an empty station: the floor y = 0 and a wall at z = wall_z.

    0 beyond ``max_range_m`` (no reading). Used for synthetic inputs and the rig measurements.
    """
    w, h = camera.image_size
    uu, vv = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    rays = pixel_rays(camera, uu.ravel(), vv.ravel())
    C = camera.center
    with np.errstate(divide="ignore", invalid="ignore"):
        s_floor = np.where(rays[:, 1] < -1e-9, -C[1] / rays[:, 1], np.inf)
        s_wall = np.where(rays[:, 2] < -1e-9, (wall_z - C[2]) / rays[:, 2], np.inf)
    s = np.minimum(s_floor, s_wall)
    z_cam = s * (rays @ camera.R[2])
    z_cam[~np.isfinite(z_cam) | (z_cam > max_range_m)] = 0.0
    return z_cam.reshape(h, w).astype(np.float32)


def to_depth_mm(z_m: np.ndarray) -> np.ndarray:
    """(H, W) metres -> uint16 millimetres (0 stays 0)."""
    return np.clip(np.round(np.asarray(z_m) * 1000.0), 0, 65535).astype(np.uint16)


def simulate_depth_frame(body_z: np.ndarray, plate_z: np.ndarray, rng: np.random.Generator | None = None,
                         noise: bool = True, flying_fraction: float = 0.5, missing_fraction: float = 0.01
                         ) -> tuple[np.ndarray, np.ndarray]:
    """A Kinect-v2-like (depth, background) pair in uint16 mm from rendered metres.

    Noise σ = 1.5 mm · (z / 1 m)² (DESIGN.md), flying pixels at silhouette edges (a mix of the
    near and far depths) for ``flying_fraction`` of edge pixels, and missing readings.
    """
    import cv2

    rng = rng or np.random.default_rng(0)
    scene = np.where((body_z > 0) & ((plate_z == 0) | (body_z < plate_z)), body_z, plate_z).astype(np.float64)
    body = (body_z > 0) & (scene == body_z)
    bg = plate_z.astype(np.float64).copy()
    if noise:
        for a in (scene, bg):
            valid = a > 0
            a[valid] += rng.normal(0, 1, valid.sum()) * 1.5e-3 * a[valid] ** 2
        k = np.ones((3, 3), np.uint8)
        b8 = body.astype(np.uint8)
        edge = body & (cv2.erode(b8, k) == 0)
        outer = (cv2.dilate(b8, k) > 0) & ~body
        near_map = cv2.erode(np.where(body, scene, 99.0).astype(np.float32), k).ravel()
        far_map = cv2.dilate(np.where(body, 0.0, scene).astype(np.float32), k).ravel()
        for m in (edge, outer):
            idx = np.flatnonzero(m.ravel() & (rng.random(m.size) < flying_fraction))
            if idx.size:
                near, far = near_map[idx], far_map[idx]
                far = np.where(far > 0, far, near + 1.0)
                alpha = rng.random(idx.size)
                scene.ravel()[idx] = alpha * near + (1 - alpha) * far
        scene[rng.random(scene.shape) < missing_fraction] = 0
        bg[rng.random(bg.shape) < missing_fraction] = 0
    return to_depth_mm(scene), to_depth_mm(bg)


def default_depth_camera() -> Camera:
    """The reference depth sensor of DESIGN.md: 512×424, f_d = 365 px, 1.9 m from the mark, 1.0 m high, level."""
    from avatarbooth.cameras import intrinsics, look_at

    R, t = look_at(np.array([0.0, 1.0, 1.9]), np.array([0.0, 1.0, 0.0]))
    return Camera((512, 424), intrinsics(365.0, (512, 424)), np.zeros(5), R, t, "synthetic-depth")
