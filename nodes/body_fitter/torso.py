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
    half the widest (the outstretched arms)."""
    top, bottom = seg.bbox[0], seg.bbox[1]
    w = seg.row_segments[top:bottom + 1]
    return int(np.median(np.flatnonzero(w >= 0.5 * w.max()))) + top


def torso_regions(seg: Segmentation, limits: BodyLimits) -> dict[str, tuple[int, int]]:
    """Row ranges [r0, r1) of the three torso regions (Figure 11), in proportion to the
    silhouette below the arm line: fractions of the rows from the T-pose arm line (0) to the
    bottom of the silhouette (1). Anchoring at the arms rather than the top keeps the regions on
    the torso whatever the head's size; the crotch is not used (thighs that touch hide it)."""
    r_arm = arm_line_row(seg)
    h = seg.bbox[1] - r_arm
    out = {}
    for name, (a, b) in zip(TORSO_NAMES, (limits.region_upper, limits.region_middle, limits.region_lower)):
        r0 = r_arm + int(round(a * h))
        r1 = max(r0 + 1, r_arm + int(round(b * h)))
        out[name] = (r0, r1)
    return out


def torso_widths(seg: Segmentation, camera: Camera, limits: BodyLimits | None = None) -> dict[str, float]:
    """Torso widths x_m (metres) of the upper, middle and lower regions (§5.3.1, Eq. 3).

    Each region is scanned row by row; the largest segment of silhouette in a row is the torso;
    the region's width is a percentile (50th, 90th, 50th) of its rows' widths, scaled by Eq. 3.
    """
    limits = limits or BodyLimits()
    cols = slice(seg.bbox[2], seg.bbox[3] + 1)
    dm = seg.depth_m[:, cols]
    flying = (dm > 0) & (np.abs(dm - seg.d_sub) > limits.flying_reject_m)
    seg_px = row_largest_segments(seg.mask[:, cols] & ~flying)
    f = float(camera.K[0, 0])
    out = {}
    for (name, (r0, r1)), pct in zip(torso_regions(seg, limits).items(), limits.percentiles):
        w = seg_px[r0:r1]
        out[name] = float(metric_from_pixels(float(np.percentile(w, pct)), seg.d_sub, f))
    return out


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
    return float(metric_from_pixels(seg.bbox[1] - arm_line_row(seg) + 1, seg.d_sub, float(camera.K[1, 1])))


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
