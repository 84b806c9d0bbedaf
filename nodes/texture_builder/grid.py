"""The coarse grid of the fast MLS warp (§5.1): grid positions in texture pixels and their
bilinear upsampling to every texture pixel (or to a box of them)."""
from __future__ import annotations

import numpy as np

def coarse_grid_positions(size: int, step: int) -> np.ndarray:
    """Positions of the coarse MLS grid, laid out so that ``cv2.resize`` by ``step`` followed by
    a crop of ``step`` pixels on each side interpolates it bilinearly to every texture pixel
    without clamping: grid index k sits at ``step·k − step/2 − 0.5`` for k = 0 … size/step + 1.

    Returns (n, n, 2) float64 texture pixels (x, y), n = size/step + 2.
    """
    if size % step:
        raise ValueError(f"grid step {step} must divide the texture size {size}")
    n = size // step + 2
    x = step * np.arange(n) - step / 2.0 - 0.5
    gx, gy = np.meshgrid(x, x)
    return np.stack([gx, gy], axis=-1)


def upsample_grid_map(grid_map: np.ndarray, size: int, step: int) -> np.ndarray:
    """Bilinear upsampling of a coarse map laid out by :func:`coarse_grid_positions`.

    grid_map: (n, n, C) float32. Returns (size, size, C) float32 (C = 1 is squeezed).
    """
    import cv2

    n = grid_map.shape[0]
    big = cv2.resize(grid_map, (n * step, n * step), interpolation=cv2.INTER_LINEAR)
    return big[step:step + size, step:step + size]


def grid_range_for_box(box: tuple[int, int, int, int], size: int, step: int) -> tuple[int, int, int, int]:
    """Index range (kx0, ky0, kx1, ky1), end exclusive, of the :func:`coarse_grid_positions`
    points needed to interpolate every texture pixel of ``box`` = (x0, y0, x1, y1) bilinearly."""
    n = size // step + 2
    x0, y0, x1, y1 = box
    return (max(0, x0 // step), max(0, y0 // step),
            min(n, (x1 - 1) // step + 3), min(n, (y1 - 1) // step + 3))


def upsample_grid_box(sub_map: np.ndarray, krange: tuple[int, int, int, int],
                      box: tuple[int, int, int, int], step: int) -> np.ndarray:
    """Bilinear upsampling of the grid points ``krange`` (a sub-grid of
    :func:`coarse_grid_positions`) to the texture pixels of ``box``; equal to
    ``upsample_grid_map(full)[y0:y1, x0:x1]``. sub_map: (ky1 − ky0, kx1 − kx0, C) float32."""
    import cv2

    kx0, ky0 = krange[0], krange[1]
    x0, y0, x1, y1 = box
    h, w = sub_map.shape[:2]
    big = cv2.resize(sub_map, (w * step, h * step), interpolation=cv2.INTER_LINEAR)
    ox, oy = x0 - step * (kx0 - 1), y0 - step * (ky0 - 1)   # texture x = index + step·(k0 − 1)
    return np.ascontiguousarray(big[oy:oy + (y1 - y0), ox:ox + (x1 - x0)])


def texture_pixel_positions(size: int) -> np.ndarray:
    """(size·size, 2) float64 (x, y) of every texture pixel, row-major."""
    x = np.arange(size, dtype=np.float64)
    gx, gy = np.meshgrid(x, x)
    return np.stack([gx.ravel(), gy.ravel()], axis=1)
