"""The skin tone of an annotated face, so landmark accuracy can be reported for dark and light
skin separately.

The measure is the individual typology angle (ITA°) of the cheeks in CIELAB,
ITA = atan((L* − 50) / b*) · 180/π (Chardon, Cretois & Hourseau 1991, "Skin colour typology
and suntanning pathways", Int. J. Cosmet. Sci. 13:191–208), with their six groups as used by
Del Bino et al. (2006): very light > 55°, light 41–55°, intermediate 28–41°, tan 10–28°,
brown −30–10°, dark < −30°. It is read from the photo as the detector sees it (the booth's
light included), not from a self-report, and a grey photo has none.
"""
from __future__ import annotations

import math

import numpy as np

#: (lower bound in degrees, group name), from the lightest group down
ITA_GROUPS = ((55.0, "very light"), (41.0, "light"), (28.0, "intermediate"), (10.0, "tan"),
              (-30.0, "brown"), (-math.inf, "dark"))

#: 0-based 68-point indices round each cheek: a jaw point, the jaw point below it, the nose
#: base's side and the lower eyelid above it (the subject's right cheek, then the left)
CHEEKS = ((1, 2, 31, 41), (15, 14, 35, 46))


def ita_group(ita_deg: float | None) -> str | None:
    """ITA° -> Chardon's group name (None for None)."""
    if ita_deg is None:
        return None
    return next(name for lower, name in ITA_GROUPS if ita_deg > lower)


def cheek_ita_deg(bgr: np.ndarray, points: np.ndarray) -> float | None:
    """ITA° of the two cheeks of a face: (H, W, 3) uint8 BGR photo, (68, 2) landmark pixels.

    Each cheek is a disk of radius 0.08 × the outer-eye-corner distance round the centroid of
    :data:`CHEEKS`; the median L* and b* over both disks give the angle. Returns None when the
    photo is grey (no chroma to read: mean channel spread under 2 levels) or the cheeks lie
    outside it.
    """
    import cv2

    points = np.asarray(points, np.float64)
    if bgr is None or bgr.ndim != 3 or points.shape != (68, 2):
        return None
    h, w = bgr.shape[:2]
    radius = 0.08 * float(np.linalg.norm(points[45] - points[36]))
    pixels = []
    for idx in CHEEKS:
        cx, cy = points[list(idx)].mean(axis=0)
        x0, x1 = int(max(0, cx - radius)), int(min(w, cx + radius + 1))
        y0, y1 = int(max(0, cy - radius)), int(min(h, cy + radius + 1))
        if x1 <= x0 or y1 <= y0:
            continue
        patch = bgr[y0:y1, x0:x1].reshape(-1, 3)
        gx, gy = np.meshgrid(np.arange(x0, x1), np.arange(y0, y1))
        inside = ((gx - cx) ** 2 + (gy - cy) ** 2 <= radius ** 2).ravel()
        pixels.append(patch[inside])
    if not pixels or sum(len(p) for p in pixels) < 10:
        return None
    px = np.concatenate(pixels).astype(np.float32)
    if float(np.mean(px.max(axis=1) - px.min(axis=1))) < 2.0:
        return None
    lab = cv2.cvtColor((px / 255.0).reshape(-1, 1, 3), cv2.COLOR_BGR2LAB).reshape(-1, 3)
    L, b = float(np.median(lab[:, 0])), float(np.median(lab[:, 2]))
    return math.degrees(math.atan2(L - 50.0, b)) if b > 0 else (90.0 if L > 50 else -90.0)
