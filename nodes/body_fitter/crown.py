"""The top edge of the head in the depth image to a fraction of a pixel (paper §5.3.1, h_sub).

The depth-camera height (:func:`.height.height_from_depth_camera`) follows the ray that grazes
the skull through the silhouette's upper edge; one pixel of that edge is ≈ 0.5 cm of height at
the station's 1.9 m. A time-of-flight sensor of the Kinect v2 class does not give that edge as a
clean step: the pixels straddling it report a mix of the head's and the wall's depth (the
"mixed" or "flying" pixels, Hansard, Lee, Choi & Horaud 2013, *Time-of-Flight Cameras*, §1.3),
and a band of them above the crown is enough to move the first row with a reading near the
head by one or two rows (the height then reads 0.5–1.5 cm high). Here the edge is measured
with the mixed-pixel model instead of thresholded:

1. per column near the head's centre, the subject's share of each pixel's footprint is
   c = (z_plate − z) / (z_plate − z_head) (the depth a mixed pixel reports is, to first order,
   the footprint-weighted mix of the two surfaces; :func:`.torso.mixed_pixel_coverage` inverts
   it the same way for the torso widths);
2. with a pixel r covering rows [r − ½, r + ½], a column whose first solid pixel is r_s has its
   edge at e = r_s − ½ − Σ_{r < r_s} c(r) (the shares above the solid run add up to the part of
   the pixels above r_s − ½ that the head covers);
3. the crown's occluding contour is smooth and, seen from the front, symmetric about the
   head's centre column u_c (the silhouette's): a parabola e(u) = e₀ + a (u − u_c)², a ≥ 0 (the
   top of the head's ellipse seen from below, to second order), fitted to the columns' edges,
   twice trimmed of columns off by more than 1.5 px (holes, a stray mix), gives the crown's
   edge e₀. The apex is not a free parameter: over ±2.5 cm (±5 columns) it is poorly
   determined, and where a hole or a run of mixed pixels leaves usable columns on one side
   only, a free parabola extrapolates its apex rows above the head (2.7 px, +1.7 cm of height,
   on one capture of the seed-101 Kinect v2 set).

On depth without mixed pixels the shares above r_s are 0 and e = r_s − ½, which is the edge the
integer-row estimate used (so the head-geometry constants fitted with it stay valid).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class CrownEdge:
    """The head's upper edge: ``row`` (sub-pixel, image rows, the edge between pixels r − 1 and
    r is r − ½), at column ``col``; from ``n_columns`` columns' edges (0: the integer fallback)."""

    row: float
    col: float
    n_columns: int


def column_edge_rows(depth_m: np.ndarray, plate_m: np.ndarray, z_head: np.ndarray, solid: float = 0.9,
                     run: int = 3) -> np.ndarray:
    """(C,) sub-pixel upper edge of the subject in each column of a window (NaN where unusable).

    Args:
        depth_m, plate_m: (R, C) readings and background plate over the window, metres
            (0 = no reading), the window's first row above the head; z_head: (C,) the head's
            depth in each column, metres.
        solid: share above which a pixel counts as fully on the head; run: how many such pixels
            in a row start the solid head (a lone high mix does not).
    Returns:
        (C,) edge rows relative to the window's first row (step 2 of the module docstring); NaN
        for a column without a solid run, with a missing reading above it, or without the plate.
    """
    z = np.asarray(depth_m, np.float64)
    b = np.asarray(plate_m, np.float64)
    zh = np.asarray(z_head, np.float64)[None, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        c = np.clip((b - z) / (b - zh), 0.0, 1.0)
    c = np.where((z > 0) & (b > zh + 0.05), c, np.nan)
    is_solid = np.nan_to_num(c, nan=0.0) >= solid
    R, C = c.shape
    # first row starting ``run`` solid pixels in a row
    starts = np.ones((R - run + 1, C), bool)
    for k in range(run):
        starts &= is_solid[k:R - run + 1 + k]
    has = starts.any(axis=0)
    r_s = np.argmax(starts, axis=0)
    above = np.arange(R)[:, None] < r_s[None, :]
    shares = np.where(above, c, 0.0)
    bad = np.any(above & np.isnan(c), axis=0)
    edge = r_s - 0.5 - np.nansum(shares, axis=0)
    return np.where(has & ~bad & (r_s > 0), edge, np.nan)


def crown_edge(depth_m: np.ndarray, plate_m: np.ndarray, top_row: int, centre_col: float, head_z: float,
               px_per_m: float, half_width_m: float = 0.025) -> CrownEdge:
    """The crown's upper edge (module docstring): per-column edges within ``half_width_m`` of the
    head's centre column, a trimmed parabola through them symmetric about that column, its
    apex. Over ±2.5 cm (≈ ±5 columns at 1.9 m) the crown is close to a parabola; wider, the skull's flanks fall off faster than
    one and pull its apex up (on noise-free depth of 32 subjects: max error 1.06 cm at ±2.5 cm,
    1.24 cm at ±5 cm, from 1.04 cm with the integer edge).

    Args:
        depth_m, plate_m: (H, W) the depth map D and the plate D_bg, metres (0 = no reading).
        top_row: the first silhouette row with a reading near the head (integer estimate);
        centre_col: the head's centre column; head_z: the head's depth near the crown (camera
            z, metres); px_per_m: pixels per metre at the head's depth.
    Returns:
        CrownEdge (``col`` is ``centre_col``); with fewer than 3 usable columns the integer
        estimate top_row − ½.
    """
    H, W = depth_m.shape
    half = max(3, int(round(half_width_m * px_per_m)))
    c0, c1 = max(0, int(round(centre_col)) - half), min(W, int(round(centre_col)) + half + 1)
    r0 = max(0, int(top_row) - 6)
    r1 = min(H, int(top_row) + 12)
    fallback = CrownEdge(float(top_row) - 0.5, float(centre_col), 0)
    if r1 - r0 < 6 or c1 - c0 < 5:
        return fallback
    z = depth_m[r0:r1, c0:c1]
    z_head = np.full(c1 - c0, float(head_z))
    e = column_edge_rows(z, plate_m[r0:r1, c0:c1], z_head) + r0
    du = np.arange(c0, c1, dtype=np.float64) - centre_col
    ok = np.isfinite(e)
    for _ in range(3):
        if ok.sum() < 3:
            return fallback
        A = np.stack([du[ok] ** 2, np.ones(ok.sum())], 1)
        (a, e0), *_ = np.linalg.lstsq(A, e[ok], rcond=None)
        if a < 0:   # a crown cannot be hollow: noise; the level of the columns' edges
            a, e0 = 0.0, float(np.median(e[ok]))
        res = e - (a * du ** 2 + e0)
        keep = ok & (np.abs(np.nan_to_num(res, nan=np.inf)) < 1.5)
        if keep.sum() == ok.sum():
            break
        ok = keep
    return CrownEdge(float(e0), float(centre_col), int(ok.sum()))
