"""The fast backward warp texture → crop (§5.1): MLS at the coarse grid upsampled to the mask's
box, the crop's scale relative to the texture, and the fold-over check."""
from __future__ import annotations

import numpy as np

from .errors import TextureError
from .grid import upsample_grid_box
from .plan import TexturePlan

def warp_map(plan: TexturePlan, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The backward map of the fast warp: MLS solved at the coarse grid points (one matrix
    product with q, :class:`MLSOperator`), upsampled bilinearly to the pixels of ``plan.box``.
    q: (178, 2) crop control points. Returns (grid_map (ny, nx, 2), map (h, w, 2)) float32,
    crop pixels."""
    grid_map = plan.operator.apply(q).reshape(plan.grid.shape).astype(np.float32)
    return grid_map, upsample_grid_box(grid_map, plan.grid_range, plan.box, plan.grid_step)


def crop_texture_scale(q: np.ndarray, control_ref: np.ndarray) -> float:
    """Crop pixels per texture pixel: sqrt(|det|) of the best affine map from the texture's
    control points (178, 2) to the crop's q (178, 2)."""
    P = np.c_[control_ref, np.ones(len(control_ref))]
    L = np.linalg.lstsq(P, q, rcond=None)[0][:2]
    return float(np.sqrt(abs(np.linalg.det(L))))


def check_fold_over(grid_map: np.ndarray, mask_grid: np.ndarray, max_fraction: float = 0.02) -> None:
    """Reject a warp that folds over inside the face (the crop's landmarks cross each other):
    the Jacobian determinant of the coarse backward map must be positive on at least
    1 − max_fraction of the masked cells. grid_map (n, n, 2), mask_grid (n, n)."""
    dx = grid_map[:-1, 1:] - grid_map[:-1, :-1]
    dy = grid_map[1:, :-1] - grid_map[:-1, :-1]
    det = dx[..., 0] * dy[..., 1] - dx[..., 1] * dy[..., 0]
    wgt = mask_grid[:-1, :-1] > 0.5
    if wgt.sum() == 0:
        return
    folded = float(((det <= 0) & wgt).sum() / wgt.sum())
    if folded > max_fraction:
        raise TextureError(f"degenerate control points: the warp folds over on {folded:.0%} of the face "
                           "(landmarks cross each other) — the landmark detection is wrong; capture again")
