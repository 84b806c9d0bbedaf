"""Is the depth map good enough to measure the torso (paper §5.3.1)? A capture whose torso has
too many holes fails with advice the operator can act on, instead of yielding wrong widths."""
from __future__ import annotations

import numpy as np

from .segmentation import Segmentation


def torso_hole_fraction(seg: Segmentation) -> float:
    """Fraction of the torso's silhouette pixels without a depth reading.

    The torso is taken as the rows 25–45 % down the silhouette's height (chest to waist of a
    standing subject, below the T-pose arms) and the columns within 12 % of that height of the
    silhouette's median column there (the arms and hands are outside it). ``seg.mask`` has its
    holes filled, so a missing reading inside the body is a silhouette pixel with depth 0.
    """
    top, bottom, _, _ = seg.bbox
    h = bottom - top + 1
    r0, r1 = top + int(0.25 * h), top + int(0.45 * h) + 1
    band = seg.mask[r0:r1]
    if not band.any():
        return 1.0
    c = int(np.median(np.nonzero(band)[1]))
    half = max(1, int(0.12 * h))
    c0, c1 = max(0, c - half), min(seg.mask.shape[1], c + half + 1)
    m = band[:, c0:c1]
    d = seg.depth_m[r0:r1, c0:c1]
    n = int(m.sum())
    return float(((d <= 0) & m).sum() / n) if n else 1.0


def torso_depth_advice(fraction: float, limit: float) -> str:
    """The failure reason for a torso with ``fraction`` of its readings missing ("" when usable)."""
    if fraction <= limit:
        return ""
    return (f"depth has holes at the torso ({100 * fraction:.0f} % of it has no reading, limit {100 * limit:.0f} %): "
            "ask the subject to take off a dark or shiny top, keep sunlight off the sensor, and capture again")
