"""How far the skull's vertex lies behind the forehead, from the head's flanks in the depth map
(paper §5.3.1, h_sub from the depth camera: step 3 of :func:`.height.height_from_depth_camera`).

The depth camera looks up at the head; its height is read on the ray grazing the skull, at the
depth of the vertex (the skull's highest point), which the sensor never sees: it sits Δ behind
the forehead. One Δ for everybody (7 cm) leaves the height 1 cm off on large and small heads:
over the rig's head shapes Δ runs from 5 to 11 cm, with the head's length (its size), which a
frontal depth map does not show directly. What it does show is the head's transverse section
at the temples, on the rows 4–14 cm below the crown:

- its half-breadth a: half the row's width, its edges placed to a fraction of a pixel by the
  mixed pixels' coverage (the subject's share of each straddling pixel,
  :func:`.torso.mixed_pixel_coverage`, summed over the row);
- its flank recession r: how far the surface 1.5–2.5 cm inside the lateral edges lies behind
  the forehead (the median of those readings' depth minus the forehead's). A longer head turns
  its flanks back later: on an ellipse of semi-axes a (across) and c (front to back) the
  surface a distance δ inside the lateral edge is c (1 − √(1 − (1 − δ/a)²)) behind the front,
  which grows with c.

The vertex offset is the affine model Δ = α + β r + γ a (γ < 0: at a given length a broader
section's surface δ inside its edge is further back, so r over-reads a broad head), and the skull
top's sagittal radius ρ of :func:`.height.height_from_depth_camera` (the grazing ray touches the
skull ρ (sec φ − 1) above the vertex) comes with it. The four are the least-squares fit over
synthetic captures of the rig's own head shapes, never the evaluation sets: 130 captures of
``synth --seed 101`` and ``103`` (Kinect v2 class sensor, 30 each), ``102`` and ``104`` (basic
sensor, 30 each) and the first 10 of seed 102 through the Kinect v2 model
(:func:`fit_vertex_model`, run by ``avatarbooth stage fit-head-model``). There the height's
residual went from mean 0.39 / max 1.30 cm (one Δ for all) to 0.27 / 0.91 cm; fitted on four
of the five sets and tried on the fifth, 0.29 / 0.92 cm.
Where the flanks cannot be measured (a hole over the temples: fewer than 20 readings or 5
rows) the fixed offset of ``BodyLimits.head_vertex_behind_front_m`` stays.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: (α, β, γ, ρ) of Δ = α + β r + γ a and the skull-top radius ρ (metres): :func:`fit_vertex_model`
#: on seeds 101, 103 (kinect_v2), 102, 104 (basic) and 102 (kinect_v2, 10)
VERTEX_MODEL = (0.0644, 1.7253, -0.1033, 0.0802)
#: the rows of the transverse section, metres below the crown's edge
SECTION_ROWS_M = (0.04, 0.14)
#: the flank readings, metres inside the section's lateral edges
FLANK_BAND_M = (0.015, 0.025)
#: the range of Δ over the rig's head shapes (metres): the model is not extrapolated beyond it
VERTEX_RANGE_M = (0.04, 0.12)


@dataclass(frozen=True)
class HeadFlanks:
    """The head's transverse section (metres): ``recession_m`` r, ``half_breadth_m`` a, from
    ``n_readings`` flank readings over ``n_rows`` rows (0: not measured)."""

    recession_m: float
    half_breadth_m: float
    n_readings: int
    n_rows: int

    @property
    def measured(self) -> bool:
        return self.n_readings >= 20 and self.n_rows >= 5


def centre_runs(mask: np.ndarray, col: int) -> tuple[np.ndarray, np.ndarray]:
    """(R,) first and last column of each row's run of ``mask`` (R, W) through column ``col``
    (−1, −2 where the row is off the mask there)."""
    m = np.asarray(mask, bool)
    R, W = m.shape
    on = m[:, col]
    left = m[:, :col + 1][:, ::-1]          # col, col-1, ..., 0
    right = m[:, col:]
    n_left = np.where(left.all(axis=1), left.shape[1], np.argmin(left, axis=1))
    n_right = np.where(right.all(axis=1), right.shape[1], np.argmin(right, axis=1))
    a = np.where(on, col - n_left + 1, -1)
    b = np.where(on, col + n_right - 1, -2)
    return a, b


def head_flanks(depth_m: np.ndarray, plate_m: np.ndarray, mask: np.ndarray, crown_row: float, centre_col: float,
                z_front_m: float, px_per_m: float, rows_m: tuple[float, float] = SECTION_ROWS_M,
                band_m: tuple[float, float] = FLANK_BAND_M, edge_px: int = 3) -> HeadFlanks:
    """The head's flank recession r and half-breadth a (module docstring).

    Args:
        depth_m, plate_m: (H, W) the depth map D and the plate D_bg, camera depth in metres (0 = no
            reading); mask: (H, W) bool the silhouette with the dropouts inside it
            (:attr:`.segmentation.Segmentation.bridged`).
        crown_row: the crown's sub-pixel edge row; centre_col: the head's centre column;
        z_front_m: the forehead's camera depth (metres); px_per_m: pixels per metre there.
        rows_m: the section's rows, metres below the crown; band_m: the flank readings, metres
            inside the lateral edges; edge_px: mixed pixels looked for beyond each end of the run.
    Returns:
        HeadFlanks (recession and half-breadth in metres).
    """
    from .torso import mixed_pixel_coverage   # torso.py imports height.py, which imports this

    H, W = depth_m.shape
    r0 = max(0, int(round(crown_row + rows_m[0] * px_per_m)))
    r1 = min(H, int(round(crown_row + rows_m[1] * px_per_m)) + 1)
    col = int(round(centre_col))
    none = HeadFlanks(float("nan"), float("nan"), 0, 0)
    if r1 - r0 < 3 or not 0 <= col < W:
        return none
    a, b = centre_runs(mask[r0:r1], col)
    ok = (a >= 0) & (b - a + 1 >= 0.06 * px_per_m)
    if not ok.any():
        return none
    z = np.asarray(depth_m[r0:r1], np.float64)
    p = np.asarray(plate_m[r0:r1], np.float64)
    u = np.arange(W, dtype=np.float64)[None, :]
    window = (u >= (a - edge_px)[:, None]) & (u <= (b + edge_px)[:, None]) & ok[:, None]
    inside = (u >= a[:, None]) & (u <= b[:, None])
    # the flanks lie behind the forehead: their mixes with the wall are against that depth
    cov = mixed_pixel_coverage(z, p, z_front_m + 0.08)
    cov = np.where(inside & (z == 0), 1.0, cov) * window     # a hole inside the head is head
    s = cov.sum(axis=1)
    ok &= s > 0
    s = np.where(ok, s, 1.0)
    u0 = (cov * u).sum(axis=1) / s
    half = s / 2.0
    depth_in = half[:, None] - np.abs(u - u0[:, None])      # pixels inside the section's edge
    flank = (window & (cov >= 0.9) & (z > 0) & ok[:, None]
             & (depth_in >= band_m[0] * px_per_m) & (depth_in <= band_m[1] * px_per_m))
    n = int(flank.sum())
    if n == 0:
        return HeadFlanks(float("nan"), float(np.mean(half[ok]) / px_per_m), 0, int(ok.sum()))
    return HeadFlanks(float(np.median(z[flank]) - z_front_m), float(np.mean(half[ok]) / px_per_m), n, int(ok.sum()))


def vertex_geometry(flanks: HeadFlanks, fixed_m: float, fixed_radius_m: float,
                    model: tuple[float, float, float, float] = VERTEX_MODEL) -> tuple[float, float]:
    """(Δ, ρ), metres: the vertex's distance behind the forehead, α + β r + γ a from the measured
    flanks within :data:`VERTEX_RANGE_M`, and the model's skull-top radius; ``fixed_m`` and
    ``fixed_radius_m`` where the flanks were not measured."""
    if not flanks.measured or not np.isfinite(flanks.recession_m):
        return float(fixed_m), float(fixed_radius_m)
    alpha, beta, gamma, rho = model
    delta = alpha + beta * flanks.recession_m + gamma * flanks.half_breadth_m
    return float(np.clip(delta, *VERTEX_RANGE_M)), float(rho)


def fit_vertex_model(samples: list[tuple[float, float, float, float]]) -> tuple[tuple[float, float, float, float], float]:
    """Least-squares (α, β, γ, ρ) over ``samples`` of (r, a, φ, Δ_true) (metres, radians) and the
    residual's standard deviation (metres of Δ).

    Δ_true of a synthetic capture is the offset that puts the head top, read on the grazing ray
    of rise φ at the vertex' depth without the radius term, at the truth's height
    (:func:`.head_model_commands.vertex_offset_for_height`). The radius term lowers that top by
    ρ (sec φ − 1), as a Δ shorter by ρ (sec φ − 1) / tan φ = ρ tan(φ / 2), so
    Δ_true = α + β r + γ a − ρ tan(φ / 2) is linear in the four.
    """
    S = np.asarray(samples, np.float64)
    if S.ndim != 2 or S.shape[1] != 4 or len(S) < 6:
        raise ValueError("the head model needs at least 6 captures with measured flanks (r, a, φ, Δ)")
    X = np.c_[np.ones(len(S)), S[:, 0], S[:, 1], -np.tan(S[:, 2] / 2.0)]
    coef, *_ = np.linalg.lstsq(X, S[:, 3], rcond=None)
    res = S[:, 3] - X @ coef
    return tuple(float(c) for c in coef), float(res.std())
