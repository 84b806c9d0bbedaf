"""Screen-space triangle rasterisers of the rig builder and its previews (numpy, no camera):
per-pixel triangle ids with barycentrics under a z-buffer, and per-vertex scalars interpolated
over 2-D triangles (texture layouts). Camera renders of meshes use :mod:`avatarbooth.render`."""
from __future__ import annotations

import numpy as np


def rasterize(px: np.ndarray, depth: np.ndarray, tris: np.ndarray, size: tuple[int, int]):
    """Z-buffer rasterisation of screen-space triangles.

    px (V, 2) pixel coordinates, depth (V,) larger = nearer, tris (T, 3), size (h, w).
    Returns tri_id (h, w) int (−1 = empty) and barycentrics (h, w, 3) float32.
    """
    h, w = size
    zbuf = np.full((h, w), -np.inf, np.float32)
    tid = -np.ones((h, w), np.int64)
    bary = np.zeros((h, w, 3), np.float32)
    P = px[tris]
    Z = depth[tris]
    lo = np.floor(P.min(1)).astype(int)
    hi = np.ceil(P.max(1)).astype(int)
    ok = (hi[:, 0] >= 0) & (hi[:, 1] >= 0) & (lo[:, 0] < w) & (lo[:, 1] < h)
    for t in np.nonzero(ok)[0]:
        x0, y0 = max(lo[t, 0], 0), max(lo[t, 1], 0)
        x1, y1 = min(hi[t, 0], w - 1), min(hi[t, 1], h - 1)
        if x1 < x0 or y1 < y0:
            continue
        a, b, c = P[t]
        det = (b[0] - a[0]) * (c[1] - a[1]) - (c[0] - a[0]) * (b[1] - a[1])
        if abs(det) < 1e-9:
            continue
        ys, xs = np.mgrid[y0:y1 + 1, x0:x1 + 1]
        l1 = ((xs - a[0]) * (c[1] - a[1]) - (c[0] - a[0]) * (ys - a[1])) / det
        l2 = ((b[0] - a[0]) * (ys - a[1]) - (xs - a[0]) * (b[1] - a[1])) / det
        l0 = 1 - l1 - l2
        inside = (l0 >= -1e-4) & (l1 >= -1e-4) & (l2 >= -1e-4)
        if not inside.any():
            continue
        z = l0 * Z[t, 0] + l1 * Z[t, 1] + l2 * Z[t, 2]
        yy, xx = ys[inside], xs[inside]
        zz = z[inside]
        better = zz > zbuf[yy, xx]
        yy, xx = yy[better], xx[better]
        zbuf[yy, xx] = zz[better]
        tid[yy, xx] = t
        bary[yy, xx] = np.stack([l0[inside][better], l1[inside][better], l2[inside][better]], -1)
    return tid, bary


def rasterize_attribute(px: np.ndarray, tris: np.ndarray, values: np.ndarray, size: int,
                        fill: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Barycentric interpolation of per-vertex scalars over 2-D triangles.

    px (V, 2) pixel positions, tris (T, 3), values (V,) -> image (size, size) float32 and a
    coverage mask (size, size) bool. Later triangles overwrite earlier ones.
    """
    img = np.full((size, size), fill, np.float32)
    cov = np.zeros((size, size), bool)
    P = px[tris]  # (T, 3, 2)
    lo = np.clip(np.floor(P.min(1)).astype(int), 0, size - 1)
    hi = np.clip(np.ceil(P.max(1)).astype(int), 0, size - 1)
    for t in range(len(tris)):
        x0, y0 = lo[t]
        x1, y1 = hi[t]
        if x1 < x0 or y1 < y0:
            continue
        xs, ys = np.meshgrid(np.arange(x0, x1 + 1), np.arange(y0, y1 + 1))
        a, b, c = P[t]
        m = np.array([[b[0] - a[0], c[0] - a[0]], [b[1] - a[1], c[1] - a[1]]])
        det = np.linalg.det(m)
        if abs(det) < 1e-12:
            continue
        inv = np.linalg.inv(m)
        dx, dy = xs - a[0], ys - a[1]
        l1 = inv[0, 0] * dx + inv[0, 1] * dy
        l2 = inv[1, 0] * dx + inv[1, 1] * dy
        l0 = 1 - l1 - l2
        inside = (l0 >= -1e-3) & (l1 >= -1e-3) & (l2 >= -1e-3)
        if not inside.any():
            continue
        v = values[tris[t]]
        val = l0 * v[0] + l1 * v[1] + l2 * v[2]
        img[ys[inside], xs[inside]] = val[inside]
        cov[ys[inside], xs[inside]] = True
    return img, cov
