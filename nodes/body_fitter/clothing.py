"""Loose clothing seen in the depth map (paper §5.3.1 measures the silhouette, §7: the subject
wears fitted clothes).

The torso widths are the body's only when the clothes follow it. A loose shirt hangs from the
chest: 1–3 cm of ease all round and, below the chest, straight down instead of in at the waist,
so the chest reads ≈ 3 cm and the waist 5–10 cm wide, and nothing in the width profile tells it
from a body that is wide at the waist. What tells it is where the shirt ends: at the hem the
front surface steps back from the hanging fabric to the body under it, across the whole width of
the torso, by the ease plus the hang. A body's own front has no such edge: from the belly to the
thighs it curves back smoothly (the largest step over 4 rows, ≈ 2 cm down the body, is ≤ 1.3 cm
on 44 synthetic subjects on two sensor models, 3.4–5.1 cm under a loose shirt).

:func:`hem_depth_step` measures the largest such step below the arm line; the fit does not try
to recover the body under the garment (no part of the torso is uncovered to anchor the shape
prior on), it asks the operator to have the shirt tucked in or changed
(:func:`loose_clothing_qa`).
"""
from __future__ import annotations

import numpy as np

from .qa import qa_item
from .segmentation import Segmentation


def hem_depth_step(seg: Segmentation, r_arm: int, span: tuple[float, float] = (0.15, 0.55), rows_apart: int = 4,
                   erode_px: int = 7, reject_m: float = 0.25) -> tuple[float, int]:
    """The largest step back of the torso's front surface going down the body (metres) and its row.

    Per row, the median reading of the silhouette's interior (the mask eroded by ``erode_px``,
    away from the mixed pixels at its edges; readings within ``reject_m`` of d_sub) from
    ``span`` = fractions of the rows between the arm line ``r_arm`` and the silhouette's bottom;
    the step between rows r and r + ``rows_apart`` is profile[r + rows_apart] − profile[r]
    (positive: the surface below is farther from the sensor).

    Args:
        seg: the segmentation (mask, depth_m metres, d_sub, bbox).
    Returns:
        (step_m, row) with step_m 0.0 where no two rows have readings.
    """
    import cv2

    bottom = seg.bbox[1]
    h = bottom - r_arm
    r0, r1 = r_arm + int(span[0] * h), min(bottom, r_arm + int(span[1] * h))
    if r1 - r0 <= rows_apart:
        return 0.0, r0
    c0, c1 = seg.bbox[2], seg.bbox[3] + 1
    mask = seg.mask[r0:r1, c0:c1].astype(np.uint8)
    inner = cv2.erode(mask, np.ones((erode_px, erode_px), np.uint8)).astype(bool)
    d = seg.depth_m[r0:r1, c0:c1]
    ok = inner & (d > 0) & (np.abs(d - seg.d_sub) < reject_m)
    z = np.where(ok, d, np.nan)
    enough = ok.sum(axis=1) > 10
    prof = np.full(r1 - r0, np.nan)
    if enough.any():
        with np.errstate(all="ignore"):
            prof[enough] = np.nanmedian(z[enough], axis=1)
    step = prof[rows_apart:] - prof[:-rows_apart]
    if not np.isfinite(step).any():
        return 0.0, r0
    k = int(np.nanargmax(step))
    return float(step[k]), int(r0 + k + rows_apart // 2)


def loose_clothing_qa(step_m: float, row: int, limit_m: float) -> dict:
    """The QA entry for :func:`hem_depth_step`: fails above ``limit_m`` with what to do."""
    return qa_item("body_fitted_clothes", step_m <= limit_m, float(step_m), limit_m,
                   f"loose shirt: its hem stands {100 * step_m:.0f} cm off the body (depth row {row}), so the "
                   "torso reads wider than the body under it; ask the subject to tuck it in or put on the "
                   "fitted booth shirt, and capture again")
