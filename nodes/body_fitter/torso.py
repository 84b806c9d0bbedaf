"""Steps 4/5 of the body fit (paper §5.3.1, Figure 11): torso widths row by row in three regions
below the T-pose arm line, and the torso weights by Eq. 4."""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from avatarbooth.cameras import Camera

from .limits import BodyLimits, TORSO_NAMES
from .segmentation import Segmentation, row_largest_segments
from .height import metric_from_pixels

if TYPE_CHECKING:   # ratios.py measures with this module's functions
    from .ratios import RigRatios

def arm_line_row(seg: Segmentation) -> int:
    """Row of the T-pose arm line: the median row of the rows whose largest segment is at least
    half the widest (the outstretched arms). The segments are the silhouette's with the sensor's
    dropouts on the body bridged (``seg.bridged_row_segments``): a hole that cuts off a hand
    would lower "the widest" and add the shoulders' rows above the arms to the set."""
    top, bottom = seg.bbox[0], seg.bbox[1]
    w = seg.bridged_row_segments[top:bottom + 1]
    return int(np.median(np.flatnonzero(w >= 0.5 * w.max()))) + top


def arm_line_y(seg: Segmentation, window_px: int = 40, max_arm_px: int = 40) -> float:
    """The T-pose arm line to a fraction of a row (continuous rows: row i spans [i, i + 1)): the
    mean of the middle half, over the columns where the silhouette near :func:`arm_line_row` is
    an arm alone, of the midpoint between the arm's upper and lower edge.

    The rows "at least half the widest" that :func:`arm_line_row` takes the median of are decided
    at the hands, whose tips the sensor's mixed pixels eat: on noisy depth that set, and the arm
    line with it, moves by a row or two from the clean frame's, and the regions hung from it with
    it (≈ 1 cm of waist per row where the hips begin to flare). Each column of an arm gives the
    arm's centre independently; the mean of their middle half moves by a small fraction of a row.

    Args:
        seg: the segmentation; window_px: rows either side of the integer arm line searched;
            max_arm_px: a column's run through the arm line longer than this is not an arm
            alone (the torso, a hand held down).
    Returns the row coordinate; the integer line's centre (``arm_line_row + 0.5``) when fewer
    than 8 columns show an arm.
    """
    r = arm_line_row(seg)
    mask = seg.mask
    lo, hi = max(0, r - window_px), min(mask.shape[0], r + window_px + 1)
    win = mask[lo:hi, seg.bbox[2]:seg.bbox[3] + 1]
    k = r - lo
    on = win[k]
    # each column's run through row r: rows above r still on the silhouette, and below
    above = np.cumprod(win[k::-1], axis=0).sum(0)          # includes row r
    below = np.cumprod(win[k:], axis=0).sum(0)              # includes row r
    top, bottom = k - above + 1, k + below                  # [top, bottom) in window rows
    closed = on & (top > 0) & (bottom < win.shape[0]) & (bottom - top <= max_arm_px)
    if int(closed.sum()) < 8:
        return r + 0.5
    mids = np.sort(0.5 * (top[closed] + bottom[closed]))
    n = len(mids)
    return float(lo + mids[n // 4: n - n // 4].mean())   # the middle half's mean: a median not held to half rows


def floor_row_y(seg: Segmentation, camera: Camera, arm_y: float | None = None) -> float:
    """The row (continuous, as :func:`arm_line_y`) where the floor (station y = 0) lies beneath
    the subject at its depth d_sub: the bottom the torso regions are measured to. The
    silhouette's lowest row is the feet's, and on noisy depth the feet's last rows merge with
    the floor's readings (4 rows short on a seed-13 Kinect v2 capture, which moved the regions
    by 1–2 rows); the calibration's floor at the subject's depth does not move with the noise."""
    from .height import backproject

    c = 0.5 * (seg.bbox[2] + seg.bbox[3])
    row = float(arm_line_row(seg)) if arm_y is None else arm_y - 0.5   # any row of the torso: the ray's depth is d_sub
    P = backproject(camera, np.array([c]), np.array([row]), np.array([seg.d_sub]))[0]
    return float(camera.project(np.array([[P[0], 0.0, P[2]]]))[0, 1]) + 0.5


#: how far (a fraction of the rows from the arm line to the feet) the calibration's floor row may
#: lie from the silhouette's bottom before the bottom is used instead (a floor the calibration
#: puts elsewhere than the feet: a wrong depth calibration, a subject on a step)
FLOOR_ROW_TOLERANCE = 0.1


def body_bottom_y(seg: Segmentation, camera: Camera | None = None, arm_y: float | None = None) -> float:
    """The bottom the torso regions and Eq. 4's body length are measured to (continuous rows):
    :func:`floor_row_y` where it agrees with the silhouette's bottom within
    :data:`FLOOR_ROW_TOLERANCE`, else (or without ``camera``) the silhouette's bottom."""
    bottom = seg.bbox[1] + 1.0
    if camera is None:
        return bottom
    a = arm_line_y(seg) if arm_y is None else arm_y
    floor = floor_row_y(seg, camera, a)
    if not np.isfinite(floor) or abs(floor - bottom) > FLOOR_ROW_TOLERANCE * max(bottom - a, 1.0):
        return bottom
    return floor


def torso_region_spans(seg: Segmentation, limits: BodyLimits, camera: Camera | None = None) -> dict[str, tuple[float, float]]:
    """Row spans [y0, y1) of the three torso regions (Figure 11), to a fraction of a row: the
    fractions ``limits.region_*`` of the rows from the arm line (:func:`arm_line_y`, 0) to the
    floor beneath the subject (:func:`body_bottom_y`, 1). Anchoring at the arms rather than the
    top keeps the regions on the torso whatever the head's size; the crotch is not used (thighs
    that touch hide it)."""
    a = arm_line_y(seg)
    b = body_bottom_y(seg, camera, a)
    h = max(b - a, 1.0)
    return {name: (a + f0 * h, a + max(f1 * h, f0 * h + 1.0))
            for name, (f0, f1) in zip(TORSO_NAMES, (limits.region_upper, limits.region_middle, limits.region_lower))}


def rows_touched(spans: dict[str, tuple[float, float]]) -> dict[str, tuple[int, int]]:
    """Row ranges [r0, r1) of the rows each span [y0, y1) touches."""
    return {name: (int(np.floor(y0)), int(np.ceil(y1))) for name, (y0, y1) in spans.items()}


def torso_regions(seg: Segmentation, limits: BodyLimits, camera: Camera | None = None) -> dict[str, tuple[int, int]]:
    """Row ranges [r0, r1) of the rows the three torso regions touch (:func:`torso_region_spans`)."""
    return rows_touched(torso_region_spans(seg, limits, camera))


def weighted_percentile(values: np.ndarray, weights: np.ndarray, q: float) -> float:
    """The ``q``-th percentile of ``values`` whose weights are ``weights`` (the rows a region
    covers in part count in part): linear between the sorted values placed at the midpoints of
    their cumulative weights."""
    v, w = np.asarray(values, np.float64), np.asarray(weights, np.float64)
    keep = w > 0
    v, w = v[keep], w[keep]
    order = np.argsort(v, kind="stable")
    v, w = v[order], w[order]
    pos = (np.cumsum(w) - 0.5 * w) / w.sum()
    return float(np.interp(q / 100.0, pos, v))


def span_row_weights(y0: float, y1: float) -> tuple[int, np.ndarray]:
    """(first row, (n,) weights): how much of each row [i, i + 1) the span [y0, y1) covers."""
    r0, r1 = int(np.floor(y0)), int(np.ceil(y1))
    i = np.arange(r0, r1, dtype=np.float64)
    return r0, np.clip(np.minimum(i + 1, y1) - np.maximum(i, y0), 0.0, 1.0)


def mixed_pixel_coverage(depth_m: np.ndarray, plate_m: np.ndarray, d_sub: float) -> np.ndarray:
    """Fraction of each pixel's footprint covered by the subject, from a mixed ("flying") reading.

    A time-of-flight pixel that straddles the silhouette receives light from the subject and from
    the wall behind it and reports a depth between the two, to first order the mix weighted by
    the share of the footprint each covers (the mixed-pixel model of ToF cameras: Hansard, Lee,
    Choi & Horaud 2013, *Time-of-Flight Cameras*, §1.3 "mixed pixels"; Godbaz, Cree & Dorrington
    2012, "Understanding and ameliorating mixed pixels"). Inverting it, the subject covers
    c = (z_plate − z) / (z_plate − d_sub) of the pixel, clipped to [0, 1]; 0 without a reading
    or a plate.

    Args:
        depth_m, plate_m: arrays of the reading and the background plate at the same pixels,
            metres (0 = none); d_sub: the subject's depth, metres.
    """
    z = np.asarray(depth_m, np.float64)
    b = np.asarray(plate_m, np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        c = (b - z) / (b - d_sub)
    return np.where((z > 0) & (b > d_sub + 0.05), np.clip(np.nan_to_num(c), 0.0, 1.0), 0.0)


def row_widths_with_mixed_edges(core: np.ndarray, coverage: np.ndarray, band_px: int) -> np.ndarray:
    """(H,) row widths in pixels: the longest run of ``core`` (readings on the subject, or holes
    inside it) plus the subject's coverage of the ``band_px`` pixels beyond each of its ends,
    where the sensor's mixed pixels lie (inside the silhouette as well as outside it, so a mixed
    reading can also cut the run short: those pixels are counted by their coverage too). The band
    stops where three core pixels in a row begin another part of the body (an arm).

    Args:
        core: (H, W) bool; coverage: (H, W) subject coverage of each pixel in [0, 1]
            (1 on ``core``); band_px: how far beyond the run mixed pixels are looked for.
    """
    core = np.asarray(core, bool)
    cov = np.asarray(coverage, np.float64)
    h, w = core.shape
    if h == 0 or w == 0:
        return np.zeros(h, np.float64)
    # each row's first longest run [s0, e0): the run length at a pixel is its column minus the
    # column of the last pixel off the core before it
    cols = np.arange(1, w + 1, dtype=np.int64)
    run = cols[None, :] - np.maximum.accumulate(np.where(core, 0, cols[None, :]), axis=1)
    e0 = np.argmax(run, axis=1) + 1
    length = run[np.arange(h), e0 - 1]
    s0 = e0 - length
    # three core pixels in a row starting at each column (another part of the body begins)
    three = np.zeros((h, w), bool)
    if w >= 3:
        three[:, :w - 2] = core[:, :-2] & core[:, 1:-1] & core[:, 2:]
    rows = np.arange(h)
    width = length.astype(np.float64)
    for side in (-1, 1):
        alive = length > 0
        for i in range(band_px):
            j = s0 - 1 - i if side < 0 else e0 + i
            alive &= (j >= 0) & (j < w)
            jc = np.clip(j, 0, w - 1)
            start3 = j - 2 if side < 0 else j            # the three pixels ending (left) or starting (right) at j
            ok3 = (start3 >= 0) & (start3 + 2 < w)
            alive &= ~(ok3 & three[rows, np.clip(start3, 0, w - 1)])
            width += np.where(alive, cov[rows, jc], 0.0)
    return np.where(length > 0, width, 0.0)


def torso_widths(seg: Segmentation, camera: Camera, limits: BodyLimits | None = None,
                 depth: np.ndarray | None = None, background: np.ndarray | None = None) -> dict[str, float]:
    """Torso widths x_m (metres) of the upper, middle and lower regions (§5.3.1, Eq. 3).

    Each region is scanned row by row; the largest segment of silhouette in a row is the torso;
    the region's width is a percentile (50th, 90th, 50th) of its rows' widths, the rows it
    covers in part weighted in part (:func:`torso_region_spans`), scaled by Eq. 3.
    Readings farther than ``flying_reject_m`` from d_sub are flying pixels: without the
    ``background`` plate ((H, W) uint16 mm) they are left out of the torso, which makes it
    narrower by the width of the sensor's mixed-pixel band (≈ 2 cm on a Kinect v2 class
    sensor); with the ``depth`` map and the ``background`` plate ((H, W) uint16 mm, D and D_bg)
    every pixel within ``limits.mixed_band_px`` of the torso's ends counts for the subject's
    share of its footprint (:func:`mixed_pixel_coverage`, :func:`row_widths_with_mixed_edges`).
    On noise-free depth both give the same widths.
    """
    limits = limits or BodyLimits()
    cols = slice(seg.bbox[2], seg.bbox[3] + 1)
    dm = seg.depth_m[:, cols]
    flying = (dm > 0) & (np.abs(dm - seg.d_sub) > limits.flying_reject_m)
    spans = torso_region_spans(seg, limits, camera)
    regions = rows_touched(spans)
    if depth is None or background is None:
        seg_px = row_largest_segments(seg.mask[:, cols] & ~flying).astype(np.float64)
    else:
        r0, r1 = min(a for a, _ in regions.values()), max(b for _, b in regions.values())
        core = seg.mask[r0:r1, cols] & ~flying[r0:r1]
        cover = mixed_pixel_coverage(np.asarray(depth, np.float64)[r0:r1, cols] * 1e-3,
                                     np.asarray(background, np.float64)[r0:r1, cols] * 1e-3, seg.d_sub)
        cover = np.where(core, 1.0, np.where(seg.mask[r0:r1, cols] & (dm[r0:r1] == 0), 1.0, cover))
        seg_px = np.zeros(seg.mask.shape[0], np.float64)
        cover = np.where(cover >= 0.05, cover, 0.0)   # the plate's own noise is no coverage
        rows = row_widths_with_mixed_edges(core, cover, limits.mixed_band_px)
        rows = widths_through_edge_holes(rows, seg, r0, r1)
        # the edge pixels' mixes are independent from row to row: a running mean over a few rows
        # keeps their noise out of the regions' percentiles (the 90th would pick it up)
        k = max(1, int(limits.width_rows_mean))
        if k > 1 and len(rows) >= k:
            rows = np.convolve(np.pad(rows, (k // 2, k - 1 - k // 2), mode="edge"), np.ones(k) / k, mode="valid")
        seg_px[r0:r1] = rows
    f = float(camera.K[0, 0])
    out = {}
    for (name, (y0, y1)), pct in zip(spans.items(), limits.percentiles):
        r0, weights = span_row_weights(y0, y1)
        w = seg_px[r0:r0 + len(weights)]
        out[name] = float(metric_from_pixels(weighted_percentile(w, weights[:len(w)], pct), seg.d_sub, f))
    return out


def widths_through_edge_holes(rows: np.ndarray, seg: Segmentation, r0: int, r1: int) -> np.ndarray:
    """(r1 − r0,) row widths, pixels, with the rows whose body edge lies in a sensor hole read
    across the hole.

    A dropout (no reading where the plate has one) at the torso's side cuts the row's silhouette
    short: its run without the dropouts (``seg.row_segments``) is shorter than with them
    (``seg.bridged_row_segments``), and the body's edge lies somewhere in the hole. On a seed-37
    Kinect v2 capture a 12 px hole at the hip read 15 of the region's 29 rows 6–7 cm narrow, and
    the median with them. Such a row's width is the bridged run — the widest the body can be
    there — capped at the wider of the nearest rows above and below whose edges were read, so a
    hole reaching past the body into the background widens no row beyond its neighbours (the
    chest's 90th percentile would pick it). Interpolating between those neighbours instead read
    the hips of a hole over most of the region short (they widen down the region) and did worse
    on the Kinect v2 sets. ``rows`` is :func:`row_widths_with_mixed_edges`' output for rows
    r0..r1 of ``seg``."""
    if seg.bridged is None:
        return rows
    rows = np.asarray(rows, np.float64)
    lo = np.asarray(seg.row_segments[r0:r1], np.float64)
    hi = np.asarray(seg.bridged_row_segments[r0:r1], np.float64)
    hidden = hi > lo + 1.0          # a pixel of the run's own jitter is no hole
    if not hidden.any() or hidden.all():
        return rows
    idx = np.arange(len(rows))
    seen = idx[~hidden]
    above = seen[np.clip(np.searchsorted(seen, idx, side="right") - 1, 0, len(seen) - 1)]
    below = seen[np.clip(np.searchsorted(seen, idx), 0, len(seen) - 1)]
    cap = np.maximum(rows[above], rows[below])
    return np.where(hidden, np.maximum(rows, np.minimum(hi, cap)), rows)


def eq4_weight(ratio: float, a0: float, am: float) -> float:
    """Eq. 4: v_m = clamp((x_m / h_sub − a_0) / (a_m − a_0)) to [0, 1]."""
    if abs(am - a0) < 1e-9:
        return 0.0
    return float(min(1.0, max(0.0, (ratio - a0) / (am - a0))))


def body_scale_m(seg: Segmentation, camera: Camera) -> float:
    """The body's length below the T-pose arm line to the feet (metres, Eq. 3).

    Eq. 4 divides widths by the height h_sub; but heads keep their metric size while bodies
    scale (§5.3.1, the head-size compensation), so a person's torso is in proportion to the
    body below the head, not to the height that includes it. With ``ratio_scale = "body"``
    (default) Eq. 4's ratios x_m / h_sub become x_m / (this length), on the rig as on the
    subject; ``"height"`` keeps the paper's h_sub.
    """
    a = arm_line_y(seg)
    return float(metric_from_pixels(body_bottom_y(seg, camera, a) - a, seg.d_sub, float(camera.K[1, 1])))


def body_weights(widths_m: dict[str, float], height_m: float, ratios: "RigRatios",
                 female_weight: float = 0.0, compensate_female: bool = True) -> dict[str, float]:
    """Eq. 4 for the three torso blendshapes.

    Args:
        widths_m: x_m per torso name (metres); height_m: h_sub, or the body scale (metres) that
            the ratios were measured with (:func:`body_scale_m`).
        ratios: a_0 and a_m measured on the rig's own shapes (:func:`rig_body_ratios`).
        female_weight: v_4 from the gender stylization. With ``compensate_female`` the base
            ratio a_0 becomes that of B0 + v_4 (B_4 − B0) (the stylization widens or narrows the
            torso too, and the width it adds should not be fitted again by v_1..v_3).
    """
    out = {}
    for name in TORSO_NAMES:
        a0 = ratios.a0[name]
        am = ratios.am[name]
        if compensate_female and female_weight > 0:
            shift = female_weight * (ratios.a_female[name] - a0)
            a0, am = a0 + shift, am + shift
        out[name] = eq4_weight(widths_m[name] / height_m, a0, am)
    return out
