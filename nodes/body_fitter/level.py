"""The depth frame as a level sensor would see it (paper §5.3.1, Figure 11: the torso regions).

The torso regions are fractions of the silhouette's rows between the T-pose arm line and the
feet, placed where the rig's torso shapes widen it most (``BodyLimits.region_*``), and there a
row is ≈ 0.5 cm of width (the hips flare by about a pixel a row). When the sensor sees the floor
a degree or two off level (floor.py), the subject stands turned about the mark in its view: a
pitch θ leans the shoulders ≈ 1.45 m · θ towards or away from the sensor (≈ 1.2 px per degree),
a roll raises one shoulder and lowers the other (≈ 1 px per degree at the shoulders, 3 px at the
hands), and the arm line the regions hang from moves by several rows while the waist, near the
sensor's height, hardly moves: 1.5–2.5 cm of waist or chest width on a 1–2° floor.

:func:`level_depth_frame` undoes the turn before the regions are measured. The observed station
is the level one turned by R_t about the mark (the station origin), R_t the rotation taking +y
to the fitted floor's normal. For the points of the mark's plane z = 0 (the subject stands in it,
within ±0.15 m) that turn is a plane-induced homography between the two images (Hartley &
Zisserman, *Multiple View Geometry*, 2nd ed., §13.1):

    H = G_level · G_seen⁻¹,   G = K [R e_x, R e_y, t] (level) or K [R R_t e_x, R R_t e_y, t] (seen),

and a point 0.15 m off the plane lands within ≈ 0.4 px of its level image on a 2° floor. Both the
depth map and the plate are resampled by H (nearest reading: a mixed pixel keeps its mix); the
readings' own depth changes by ≤ 1.6 cm at the head, far inside the 5 cm tolerance.
"""
from __future__ import annotations

import numpy as np

from avatarbooth.cameras import Camera

from .floor import FloorPlane
from .height import backproject
from .segmentation import Segmentation


def tilt_rotation(normal: np.ndarray) -> np.ndarray:
    """(3, 3) R_t: the smallest rotation taking +y to the unit floor normal (Rodrigues)."""
    n = np.asarray(normal, np.float64) / np.linalg.norm(normal)
    ey = np.array([0.0, 1.0, 0.0])
    v = np.cross(ey, n)
    s, c = float(np.linalg.norm(v)), float(ey @ n)
    if s < 1e-12:
        return np.eye(3)
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx * ((1 - c) / s ** 2)


def levelling_homography(camera: Camera, floor: FloorPlane) -> np.ndarray:
    """(3, 3) H taking a pixel of the seen (turned) image to the level image, for the points of
    the mark's plane z = 0 (module docstring)."""
    K, R, t = np.asarray(camera.K, np.float64), np.asarray(camera.R, np.float64), np.asarray(camera.t, np.float64)
    Rs = R @ tilt_rotation(floor.normal)
    G_level = K @ np.stack([R[:, 0], R[:, 1], t], axis=1)
    G_seen = K @ np.stack([Rs[:, 0], Rs[:, 1], t], axis=1)
    H = G_level @ np.linalg.inv(G_seen)
    return H / H[2, 2]


#: below this floor tilt the frame is used as it is (the regions move by less than half a row;
#: the plate's fit reads a level floor 0.1–0.2° off)
MIN_TILT_DEG = 0.25


def _warp(a: np.ndarray, H: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.warpPerspective(a, H, (a.shape[1], a.shape[0]), flags=cv2.INTER_NEAREST,
                               borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def level_depth_frame(depth: np.ndarray, background: np.ndarray, camera: Camera, floor: FloorPlane | None,
                      min_tilt_deg: float = MIN_TILT_DEG) -> tuple[np.ndarray, np.ndarray]:
    """(depth, background) uint16 mm resampled into the level view (module docstring); the
    inputs themselves when there is no floor or it is level within ``min_tilt_deg``."""
    if floor is None or floor.tilt_deg < min_tilt_deg:
        return depth, background
    H = levelling_homography(camera, floor)
    return _warp(depth, H), _warp(background, H)


def level_segmentation(seg: Segmentation, depth: np.ndarray, background: np.ndarray, camera: Camera,
                       floor: FloorPlane | None, min_tilt_deg: float = MIN_TILT_DEG
                       ) -> tuple[Segmentation, np.ndarray, np.ndarray]:
    """The segmentation, the depth map and the plate in the level view (module docstring).

    The silhouette and its readings are resampled with the frame (the same nearest-reading
    homography: segmenting the resampled frame again gives the same mask, at twice the cost);
    d_sub is :func:`level_subject_depth`. Returns the inputs when the floor is level.
    """
    import dataclasses

    if floor is None or floor.tilt_deg < min_tilt_deg:
        return seg, depth, background
    H = levelling_homography(camera, floor)
    mask = _warp(seg.mask.astype(np.uint8), H).astype(bool)
    if not mask.any():
        return seg, depth, background
    rows = np.flatnonzero(mask.any(axis=1))
    cols = np.flatnonzero(mask.any(axis=0))
    bridged = None if seg.bridged is None else _warp(seg.bridged.astype(np.uint8), H).astype(bool)
    out = dataclasses.replace(seg, mask=mask, depth_m=_warp(seg.depth_m, H), d_sub=level_subject_depth(seg, camera, floor),
                              bbox=(int(rows[0]), int(rows[-1]), int(cols[0]), int(cols[-1])), bridged=bridged,
                              _row_segments=None, _bridged_segments=None)
    return out, _warp(depth, H), _warp(background, H)


def level_subject_depth(seg: Segmentation, camera: Camera, floor: FloorPlane | None, step: int = 4) -> float:
    """d_sub (metres) as a level sensor would read it: the subject's readings back-projected,
    turned back by R_tᵀ and their camera depth averaged as :func:`.segmentation.segment_subject`
    averages them (within 0.3 m of the median). The resampled frame keeps the readings' depths,
    but its pixels have the level view's scale: Eq. 3 needs the level depth with them (leaning
    1.5° towards the sensor brings the body ≈ 2.5 cm nearer, 1.4 % of every width).

    Args:
        seg: the segmentation of the seen frame; step: every step-th reading is used.
    """
    if floor is None:
        return seg.d_sub
    v, u = np.nonzero(seg.depth_m > 0)
    v, u = v[::step], u[::step]
    z = seg.depth_m[v, u].astype(np.float64)
    keep = np.abs(z - np.median(z)) < 0.3
    X = backproject(camera, u[keep], v[keep], z[keep]) @ tilt_rotation(floor.normal)   # R_tᵀ X per row
    zc = camera.to_camera(X)[:, 2]
    return float(np.mean(zc[np.abs(zc - np.median(zc)) < 0.3]))
