"""Steps 2/3 of the body fit (paper §5.3.1): the subject's height h_sub from the silhouette by
Eq. 3 (x_m = d_sub · x_pix / f_d), and as the top of the head over the floor from the calibrated
depth camera."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from avatarbooth.cameras import Camera

from .limits import BodyFitError, BodyLimits
from .segmentation import Segmentation
from .crown import CrownEdge, crown_edge
from .head_flanks import HeadFlanks, head_flanks, vertex_geometry

def metric_from_pixels(x_pix: np.ndarray | float, d_sub: float, f_d: float) -> np.ndarray | float:
    """Eq. 3: in-plane metric body dimension x_m = d_sub · x_pix / f_d (metres)."""
    return d_sub * np.asarray(x_pix, dtype=np.float64) / f_d if np.ndim(x_pix) else d_sub * float(x_pix) / f_d


def height_from_silhouette(seg: Segmentation, camera: Camera) -> float:
    """h_sub from the silhouette's top and bottom by Eq. 3, as in the paper (§5.3.1).

    The extent counts whole pixels (bottom − top + 1) and uses the mean focal length. This
    estimate is biased: the top of the silhouette is the head's occluding contour seen from
    below, behind the body's mean depth; the feet's lowest centimetres vanish into the floor
    within the 5 cm tolerance. :func:`height_from_depth_camera` corrects both.
    """
    top, bottom, _, _ = seg.bbox
    return float(metric_from_pixels(bottom - top + 1, seg.d_sub, float(camera.K[1, 1])))


def pixel_rays(camera: Camera, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(N,) pixel coordinates -> (N, 3) unit ray directions in the station frame."""
    p = np.stack([np.asarray(u, float), np.asarray(v, float), np.ones(np.shape(u))], axis=-1).reshape(-1, 2 + 1)
    if np.any(camera.dist):
        p[:, :2] = camera.undistort_points(p[:, :2])
    d = (p @ np.linalg.inv(camera.K).T) @ camera.R   # K^-1 p, then R^T applied to each camera ray
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def backproject(camera: Camera, u: np.ndarray, v: np.ndarray, z_cam: np.ndarray) -> np.ndarray:
    """Pixels (u, v) with camera-frame depth z (metres) -> (N, 3) station points."""
    u = np.asarray(u, float).ravel()
    v = np.asarray(v, float).ravel()
    z = np.asarray(z_cam, float).ravel()
    p = np.stack([u, v, np.ones_like(u)], axis=1)
    if np.any(camera.dist):
        p[:, :2] = camera.undistort_points(p[:, :2])
    xc = (p @ np.linalg.inv(camera.K).T) * z[:, None]
    return (xc - camera.t) @ camera.R   # R^T (x_cam - t)


@dataclass
class HeadTop:
    """The head-top estimate of :func:`height_from_depth_camera` (station frame, metres)."""

    height_m: float
    ray_elevation_deg: float
    front_z: float
    vertex_z: float
    ray_height_at_vertex: float
    top_row: float
    centre_col: float
    n_front: int = 0
    #: the grazing ray's image row: the head's sub-pixel upper edge (crown.py), else top_row − ½
    crown_row: float = float("nan")
    #: columns whose mixed-pixel edges located the crown (0: the integer edge top_row − ½)
    crown_columns: int = 0
    #: Δ, the vertex's distance behind the forehead used (metres; head_flanks.py)
    vertex_offset_m: float = float("nan")
    #: the head's transverse section it came from (metres; NaN: not measured, Δ fixed)
    flank_recession_m: float = float("nan")
    head_half_breadth_m: float = float("nan")

    @property
    def ray_row(self) -> float:
        return self.crown_row if np.isfinite(self.crown_row) else self.top_row - 0.5


def height_from_depth_camera(seg: Segmentation, camera: Camera, limits: BodyLimits | None = None,
                             depth: np.ndarray | None = None, background: np.ndarray | None = None) -> HeadTop:
    """h_sub as the top of the head over the floor plane y = 0 (station frame), §5.3.1.

    Geometry. The depth camera (≈1 m high, level, 1.9 m away) looks *up* at the head, so the top
    of the silhouette is not the top of the head: it is the ray from the camera that grazes the
    skull, tangent to it *behind* the face plane (the skull's highest point, the vertex, sits
    ≈9–10 cm behind the forehead) and above the vertex' height at the face's depth. Scaling the
    silhouette top at the body's mean depth d_sub (Eq. 3) therefore reads too low. Here:

    1. the grazing ray through the upper edge of the silhouette's top row at the head's centre
       column, from the calibrated camera centre, in the station frame (rise angle φ);
    2. the forehead's station z from the depth readings 3–8 cm below the top, central columns;
    3. the vertex lies Δ behind it; a skull top of sagittal radius ρ (``head_top_radius_m``)
       centred below the vertex is tangent to the ray where the ray's height at the vertex' z
       exceeds the vertex by ρ (sec φ − 1), so top = y_ray(z_vertex) − ρ (sec φ − 1).

    Over the rise angles of the station (φ ≈ 12–27° for 1.5–2.0 m) the two terms are nearly
    collinear (tan φ vs. sec φ − 1): one offset alone carries both nearly as well. Δ is this
    head's (``head_vertex_model`` "flanks", :mod:`.head_flanks`): Δ = α + β r + γ a from the
    flank recession r and half-breadth a of the head's transverse section at the temples, with
    its ρ, fitted over synthetic captures of the rig's own head shapes; where the flanks are not
    measured, and with ``head_vertex_model`` "fixed", ``head_vertex_behind_front_m`` (the same
    captures' mean) and ``head_top_radius_m`` (0).
    Without the correction (Δ = ρ = 0) the head reads 2–4.5 cm low.

    The floor is y = 0 of the calibrated station frame; the feet (which vanish into the floor
    within the 5 cm tolerance) are not needed. With the raw ``depth`` map and the ``background``
    plate ((H, W) uint16 mm) the upper edge of step 1 is the crown's sub-pixel edge from the
    mixed pixels around it (:func:`.crown.crown_edge`), not the first row with a reading.
    """
    limits = limits or BodyLimits()
    mask = seg.mask
    top = seg.bbox[0]
    f = float(camera.K[1, 1])
    px_per_m = f / max(seg.d_sub, 0.3)
    # head-consistent pixels: within the first 25 cm below the top, depth near the head's front
    band_end = min(mask.shape[0], top + int(round(0.25 * px_per_m)))
    head = mask[top:band_end]
    hd = seg.depth_m[top:band_end]
    valid = head & (hd > 0)
    if np.count_nonzero(valid) < 10:
        raise BodyFitError("the head has no depth readings in the depth map: check the sensor's view of the head and capture again")
    head_front = float(np.percentile(hd[valid], 10))
    consistent = valid & (hd < head_front + 0.30)
    rows_with = np.flatnonzero(consistent.any(axis=1))
    t_row = top + int(rows_with[0])
    # head's centre column from the rows 2–12 cm below the top
    r0 = max(0, t_row - top + int(round(0.02 * px_per_m)))
    r1 = max(r0 + 1, t_row - top + int(round(0.12 * px_per_m)))
    vv, uu = np.nonzero(consistent[r0:r1])
    u_c = float(np.median(uu)) if uu.size else float(np.median(np.nonzero(consistent)[1]))
    # forehead front: rows 3–8 cm below the top, columns within ±2.5 cm of the centre
    f0 = t_row - top + int(round(0.03 * px_per_m))
    f1 = t_row - top + int(round(0.08 * px_per_m)) + 1
    half = max(1, int(round(0.025 * px_per_m)))
    c0, c1 = int(round(u_c)) - half, int(round(u_c)) + half + 1
    sub = consistent[f0:f1, max(0, c0):c1]
    fv, fu = np.nonzero(sub)
    if fv.size < 3:
        fv, fu = np.nonzero(consistent)
        f0, c0 = 0, 0
    rows = fv + f0 + top
    cols = fu + max(0, c0)
    pts = backproject(camera, cols, rows, seg.depth_m[rows, cols])
    front_z = float(np.median(pts[:, 2]))
    # the grazing ray through the head's upper edge (pixel centres are integers: the top row's
    # upper edge is t_row - 0.5; the mixed pixels around it place the edge within that pixel)
    crown = CrownEdge(t_row - 0.5, u_c, 0)
    if depth is not None and background is not None:
        near = consistent[t_row - top + 2:t_row - top + 8, max(0, c0):c1]
        zn = hd[t_row - top + 2:t_row - top + 8, max(0, c0):c1][near]
        if zn.size:
            crown = crown_edge(np.asarray(depth, np.float32) * 1e-3, np.asarray(background, np.float32) * 1e-3,
                               t_row, u_c, float(np.median(zn)), px_per_m)
    flanks = HeadFlanks(float("nan"), float("nan"), 0, 0)
    if depth is not None and background is not None and limits.head_vertex_model == "flanks":
        z_front_cam = float(np.median(seg.depth_m[rows, cols]))
        mask_b = seg.bridged if seg.bridged is not None else mask
        flanks = head_flanks(np.asarray(depth, np.float32) * 1e-3, np.asarray(background, np.float32) * 1e-3,
                             mask_b, crown.row, u_c, z_front_cam, f / max(z_front_cam, 0.3))
    delta, rho = vertex_geometry(flanks, limits.head_vertex_behind_front_m, limits.head_top_radius_m)
    vertex_z = front_z - delta
    ray = pixel_rays(camera, np.array([u_c]), np.array([crown.row]))[0]
    C = camera.center
    if abs(ray[2]) < 1e-9:
        raise BodyFitError("depth camera looks parallel to the subject's mark plane: check the depth calibration")
    s = (vertex_z - C[2]) / ray[2]
    y_ray = float(C[1] + s * ray[1])
    horiz = math.hypot(ray[0], ray[2])
    phi = math.atan2(ray[1], horiz)
    height = y_ray - rho * (1.0 / math.cos(phi) - 1.0) if phi > 0 else y_ray
    return HeadTop(float(height), math.degrees(phi), front_z, vertex_z, y_ray, float(t_row), u_c, int(len(pts)),
                   float(crown.row), int(crown.n_columns), float(delta), flanks.recession_m, flanks.half_breadth_m)
