"""Body shape fitting from the depth map (paper §5.3.1) and the `body_fitter` node.

The stage reads top-down like the paper:

1. :func:`segment_subject` — background subtraction of D against the plate D_bg with the 5 cm
   tolerance, pixels without a reading handled, morphological clean-up, the largest connected
   body, and the average subject depth d_sub (§5.3.1, first paragraph).
2. :func:`height_from_silhouette` — h_sub from the silhouette's top and bottom by Eq. 3
   (x_m = d_sub · x_pix / f_d), as the paper does it.
3. :func:`height_from_depth_camera` — h_sub as the top of the head over the floor plane y = 0
   of the station frame, from the calibrated depth camera, with the geometry of a level sensor
   at ≈1 m looking *up* at a head whose top lies behind the face plane corrected (see there).
4. :func:`torso_widths` — the torso regions in proportion to the silhouette (below the T-pose
   arm line), scanned row by row, the largest segment of each row taken as torso (flying pixels
   rejected by depth), one width per region as a percentile (50th, 90th, 50th) of the row
   widths, metres by Eq. 3.
5. :func:`body_weights` — Eq. 4, v_m = clamp((x_m / h − a_0) / (a_m − a_0)), where a_0 and
   a_m are measured by the *same code* on depth maps of the rig's own B0 and B0 + B_m rendered
   into the same depth camera (:func:`rig_body_ratios`, cached per camera), and h is the body
   below the arm line (:func:`body_scale_m`; ``ratio_scale="height"`` for the paper's h_sub).
   With a female weight v_4 the base becomes B0 + v_4 B_4 (``compensate_female``).
6. :func:`body_qa` — advice for the operator: fully in view, on the mark, T-pose, one person,
   depth coverage.

Gender stylization (§5.3.2) lives in :mod:`avatarbooth.nodes.gender`; the node joins the two.

Units: depth maps are (H, W) uint16 millimetres with 0 = no reading; everything else is metres
in the station frame (+y up, floor y = 0, subject faces +z) unless a name says ``_px``/``_mm``.
"""
from __future__ import annotations

import json
import math
import os
import sys
import threading
import time
from dataclasses import asdict, dataclass, field, fields

import numpy as np

from avatarbooth.cameras import Camera
from avatarbooth.runtime import Node, StageFailure

TORSO_NAMES = ("torso_upper", "torso_middle", "torso_lower")
BODY_WEIGHT_NAMES = TORSO_NAMES + ("female",)
HEIGHT_METHODS = ("depth_camera", "silhouette")


class BodyFitError(ValueError):
    """The depth input cannot give a body fit; the message names the problem and what to do."""


# --------------------------------------------------------------------------------------------
# parameters


@dataclass
class BodyLimits:
    """Parameters of the fit and the QA limits (launch-file parameters of ``body_fitter``).

    Segmentation (§5.3.1): ``tolerance_m`` is the paper's 5 cm depth-noise tolerance;
    ``near_m``/``far_m`` bound a plausible subject reading (around the mark) where the plate has
    no reading; ``open_px``/``close_px`` are the morphological clean-up kernels.
    Regions (fractions of the silhouette height measured from its top) and percentiles of §5.3.1.
    QA limits: each check's ``limit`` in the ``qa`` list.
    """

    tolerance_m: float = 0.05
    near_m: float = 0.6            # plausible subject depth: mark distance - near_m ...
    far_m: float = 0.6             # ... to mark distance + far_m (where the plate has no reading)
    open_px: int = 3
    close_px: int = 5
    min_subject_px: int = 1500     # fewer foreground pixels than this: nobody in front of the plate
    # torso regions (Figure 11) as fractions of the silhouette below the T-pose arm line (0) to
    # the feet (1), see torso_regions; placed where the rig's own B_m widen its silhouette most
    # (row_largest_segments on renders of B0 and B0 + B_m; tests/test_body_fitter.py checks that
    # each region responds most to its own shape)
    region_upper: tuple[float, float] = (0.065, 0.165)
    region_middle: tuple[float, float] = (0.185, 0.270)
    region_lower: tuple[float, float] = (0.290, 0.395)
    percentiles: tuple[float, float, float] = (50.0, 90.0, 50.0)
    flying_reject_m: float = 0.25  # torso rows ignore readings this far from d_sub (flying pixels)
    height_method: str = "depth_camera"
    # head-top geometry for the depth-camera height (metres; see height_from_depth_camera)
    head_vertex_behind_front_m: float = 0.070
    head_top_radius_m: float = 0.0
    compensate_female: bool = True
    ratio_scale: str = "body"      # Eq. 4 ratios over "body" (arm line to feet) or "height" (h_sub)
    # QA limits
    edge_margin_px: int = 1        # silhouette within this many pixels of an image edge = clipped
    max_mark_offset_m: float = 0.15   # |d_sub - d_sub of the rig standing on the mark|
    max_lateral_m: float = 0.20       # |x| of the body centre from the mark
    min_arm_span_ratio: float = 0.70  # arm span / height as a fraction of the rig's T-pose ratio
    max_arm_angle_deg: float = 20.0   # hand tips above/below the arm line, seen from the body centre
    max_second_body_ratio: float = 0.15  # area of the 2nd largest blob / the body's
    max_missing_fraction: float = 0.25   # silhouette pixels without a reading
    min_height_m: float = 1.30
    min_head_above_arms_m: float = 0.17  # silhouette above the T-pose arm line (head + neck)
    max_height_m: float = 2.15

    @classmethod
    def from_params(cls, params: "BodyLimits | dict | None") -> "BodyLimits":
        """Build from a launch-file dict (unknown keys rejected with a clear message)."""
        if params is None:
            return cls()
        if isinstance(params, cls):
            return params
        if not isinstance(params, dict):
            raise BodyFitError(f"body limits must be a mapping of parameters, got {type(params).__name__}")
        known = {f.name: f for f in fields(cls)}
        unknown = sorted(set(params) - set(known))
        if unknown:
            raise BodyFitError(f"unknown body_fitter limit(s) {unknown}; known: {sorted(known)}")
        kw = {}
        for k, v in params.items():
            default = getattr(cls, k, None)
            kw[k] = tuple(float(x) for x in v) if isinstance(default, tuple) else type(default)(v) if default is not None else v
        out = cls(**kw)
        if out.ratio_scale not in ("body", "height"):
            raise BodyFitError(f"ratio_scale must be 'body' or 'height', got {out.ratio_scale!r}")
        if out.height_method not in HEIGHT_METHODS:
            raise BodyFitError(f"height_method must be one of {HEIGHT_METHODS}, got {out.height_method!r}")
        return out


# --------------------------------------------------------------------------------------------
# 1. segmentation


@dataclass
class Segmentation:
    """The segmented subject D_sub (§5.3.1).

    Attributes:
        mask: (H, W) bool silhouette of the largest connected body (holes filled).
        depth_m: (H, W) float32 metres of D_sub (0 outside the mask or without a reading).
        d_sub: average subject depth, metres (trimmed mean of the silhouette's readings).
        bbox: (top, bottom, left, right) rows/columns of the silhouette, inclusive.
        second_area_ratio: area of the second largest blob / the body's (0 when none).
        missing_fraction: silhouette pixels without a reading / silhouette pixels.
        foreground_px: foreground pixels before taking the largest body.
    """

    mask: np.ndarray
    depth_m: np.ndarray
    d_sub: float
    bbox: tuple[int, int, int, int]
    second_area_ratio: float
    missing_fraction: float
    foreground_px: int
    _row_segments: np.ndarray | None = field(default=None, repr=False)

    @property
    def row_segments(self) -> np.ndarray:
        """(H,) longest run of silhouette per row, pixels (computed once)."""
        if self._row_segments is None:
            self._row_segments = row_largest_segments(self.mask[:, self.bbox[2]:self.bbox[3] + 1])
        return self._row_segments


def mark_depth(camera: Camera) -> float:
    """Depth (camera z, metres) of the subject's mark, the station origin."""
    return float(camera.t[2])


def check_depth_inputs(depth: np.ndarray, background: np.ndarray, camera: Camera) -> None:
    """Raise BodyFitError for inputs the fit cannot use (wrong type/size, no readings)."""
    for name, a in (("depth map", depth), ("background plate", background)):
        if not isinstance(a, np.ndarray) or a.ndim != 2:
            raise BodyFitError(f"{name} must be a 2-D uint16 array in millimetres, got {getattr(a, 'shape', type(a).__name__)}")
    if depth.dtype != np.uint16 or background.dtype != np.uint16:
        raise BodyFitError(f"depth map and background plate must be uint16 millimetres, got {depth.dtype} and {background.dtype}")
    h, w = depth.shape
    if background.shape != depth.shape:
        bh, bw = background.shape
        raise BodyFitError(
            f"background plate is {bw}x{bh} but the depth map is {w}x{h}: the plate was recorded with another "
            "sensor or mode; clear the mark and record a new background plate with this depth sensor")
    cw, ch = camera.image_size
    if (cw, ch) != (w, h):
        raise BodyFitError(
            f"depth map is {w}x{h} but the depth camera calibration is for {cw}x{ch}: "
            "calibrate this depth sensor (or use its matching calibration.json)")
    n_valid = int(np.count_nonzero(depth))
    if n_valid == 0:
        raise BodyFitError(
            "depth map has no readings (all zeros): check that the depth sensor is connected, uncovered and "
            "streaming, then capture again")
    if n_valid < 0.05 * depth.size:
        raise BodyFitError(
            f"depth map has readings in only {100.0 * n_valid / depth.size:.1f}% of pixels: the sensor is covered, "
            "blinded or failing; check it and capture again")
    if np.count_nonzero(background) < 0.05 * background.size:
        raise BodyFitError(
            "background plate has (almost) no readings: clear the mark and record a new background plate")


def fill_holes(mask: np.ndarray) -> np.ndarray:
    """(H, W) bool -> the same with every region of False not connected to the border set True
    (a flood fill of the background from a 1-pixel frame around the image)."""
    import cv2

    h, w = mask.shape
    pad = np.zeros((h + 2, w + 2), np.uint8)
    pad[1:-1, 1:-1] = mask
    ff_mask = np.zeros((h + 4, w + 4), np.uint8)
    cv2.floodFill(pad, ff_mask, (0, 0), 2, flags=4)
    return pad[1:-1, 1:-1] != 2


def segment_subject(depth: np.ndarray, background: np.ndarray, camera: Camera,
                    limits: BodyLimits | None = None) -> Segmentation:
    """Segment the subject from the background plate (§5.3.1, D_sub and d_sub).

    A pixel is foreground when it has a reading and (a) the plate has one and the reading is
    nearer than the plate by more than ``tolerance_m`` (5 cm), or (b) the plate has none (0) and
    the reading is plausible for a subject on the mark (within ``near_m``/``far_m`` of the
    mark's depth). Pixels without a reading (0 in D) are unknown: never seeds, but filled when
    enclosed by the body (holes) or bridged by the closing. Then an opening (removes flying
    pixels and speckle), a closing, the largest connected component, and its holes filled.

    Args:
        depth, background: (H, W) uint16 millimetres, 0 = no reading.
        camera: the depth camera (for the mark's depth).
    Returns:
        Segmentation. Raises BodyFitError when nobody stands in front of the plate.
    """
    import cv2

    limits = limits or BodyLimits()
    check_depth_inputs(depth, background, camera)
    d = depth.astype(np.float32) * 1e-3
    b = background.astype(np.float32) * 1e-3
    has_d = depth > 0
    has_b = background > 0
    dm = mark_depth(camera)
    plausible = (d > dm - limits.near_m) & (d < dm + limits.far_m)
    fg = has_d & np.where(has_b, (b - d) > limits.tolerance_m, plausible)
    fg_u8 = fg.astype(np.uint8)
    if limits.open_px > 1:
        fg_u8 = cv2.morphologyEx(fg_u8, cv2.MORPH_OPEN, np.ones((limits.open_px, limits.open_px), np.uint8))
    if limits.close_px > 1:
        fg_u8 = cv2.morphologyEx(fg_u8, cv2.MORPH_CLOSE, np.ones((limits.close_px, limits.close_px), np.uint8))
    foreground_px = int(fg_u8.sum())
    if foreground_px < limits.min_subject_px:
        raise BodyFitError(
            "no subject in front of the background plate (nothing nearer than the plate by "
            f"{100 * limits.tolerance_m:.0f} cm): ask the subject to stand on the mark facing the sensor, "
            "or record a new background plate if the room changed")
    n, labels, stats, _ = cv2.connectedComponentsWithStats(fg_u8, connectivity=8)
    areas = stats[1:, cv2.CC_STAT_AREA]
    order = np.argsort(areas)[::-1]
    body_label = int(order[0]) + 1
    if areas[order[0]] < limits.min_subject_px:
        raise BodyFitError(
            "no subject in front of the background plate (only small blobs of noise): ask the subject to "
            "stand on the mark facing the sensor and capture again")
    second = float(areas[order[1]] / areas[order[0]]) if len(order) > 1 else 0.0
    mask = fill_holes(labels == body_label)
    depth_sub = np.where(mask & has_d, d, 0.0).astype(np.float32)
    vals = depth_sub[depth_sub > 0]
    if vals.size == 0:
        raise BodyFitError("the subject's silhouette has no depth readings: check the depth sensor and capture again")
    med = float(np.median(vals))
    vals = vals[np.abs(vals - med) < 0.3]   # drop flying pixels towards the wall
    d_sub = float(vals.mean())
    rows = np.flatnonzero(mask.any(axis=1))
    cols = np.flatnonzero(mask.any(axis=0))
    bbox = (int(rows[0]), int(rows[-1]), int(cols[0]), int(cols[-1]))
    missing = float(np.count_nonzero(mask & ~has_d) / max(1, np.count_nonzero(mask)))
    return Segmentation(mask, depth_sub, d_sub, bbox, second, missing, foreground_px)


# --------------------------------------------------------------------------------------------
# 2./3. height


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


def height_from_depth_camera(seg: Segmentation, camera: Camera, limits: BodyLimits | None = None) -> HeadTop:
    """h_sub as the top of the head over the floor plane y = 0 (station frame), §5.3.1.

    Geometry. The depth camera (≈1 m high, level, 1.9 m away) looks *up* at the head, so the top
    of the silhouette is not the top of the head: it is the ray from the camera that grazes the
    skull, tangent to it *behind* the face plane (the skull's highest point, the vertex, sits
    ≈9–10 cm behind the forehead) and above the vertex' height at the face's depth. Scaling the
    silhouette top at the body's mean depth d_sub (Eq. 3) therefore reads too low. Here:

    1. the grazing ray through the upper edge of the silhouette's top row at the head's centre
       column, from the calibrated camera centre, in the station frame (rise angle φ);
    2. the forehead's station z from the depth readings 3–8 cm below the top, central columns;
    3. the vertex lies ``head_vertex_behind_front_m`` behind it; a skull top of sagittal radius
       ρ (``head_top_radius_m``) centred below the vertex is tangent to the ray where the ray's
       height at the vertex' z exceeds the vertex by ρ (sec φ − 1), so
       top = y_ray(z_vertex) − ρ (sec φ − 1).

    Over the rise angles of the station (φ ≈ 12–27° for 1.5–2.0 m) the two terms are nearly
    collinear (tan φ vs. sec φ − 1), so one effective offset carries both: the defaults
    (Δ = 0.070 m, ρ = 0) are the least-squares fit of the residual y_ray(z_front) − top =
    Δ tan φ over 40 subjects made from the rig's own head shapes at metric head size (random face
    weights, heights 1.5–2.0 m), rendered with sensor noise: mean |residual| 0.38 cm, max 1.0 cm.
    Without the correction (Δ = ρ = 0) the head reads 2–4.5 cm low.

    The floor is y = 0 of the calibrated station frame; the feet (which vanish into the floor
    within the 5 cm tolerance) are not needed.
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
    vertex_z = front_z - limits.head_vertex_behind_front_m
    # the grazing ray through the upper edge of the top row (pixel centres are integers)
    ray = pixel_rays(camera, np.array([u_c]), np.array([t_row - 0.5]))[0]
    C = camera.center
    if abs(ray[2]) < 1e-9:
        raise BodyFitError("depth camera looks parallel to the subject's mark plane: check the depth calibration")
    s = (vertex_z - C[2]) / ray[2]
    y_ray = float(C[1] + s * ray[1])
    horiz = math.hypot(ray[0], ray[2])
    phi = math.atan2(ray[1], horiz)
    rho = limits.head_top_radius_m
    height = y_ray - rho * (1.0 / math.cos(phi) - 1.0) if phi > 0 else y_ray
    return HeadTop(float(height), math.degrees(phi), front_z, vertex_z, y_ray, float(t_row), u_c)


# --------------------------------------------------------------------------------------------
# 4./5. torso widths and Eq. 4


def row_largest_segments(mask: np.ndarray) -> np.ndarray:
    """(H, W) bool -> (H,) length in pixels of the longest run of True in each row (§5.3.1).

    Vectorised: the run length at a pixel is its column minus the column of the last False
    before it (a running maximum along the row).
    """
    m = np.asarray(mask, bool)
    h, w = m.shape
    cols = np.arange(1, w + 1, dtype=np.int32)
    last_false = np.maximum.accumulate(np.where(m, 0, cols[None, :]), axis=1)
    return (cols[None, :] - last_false).max(axis=1).astype(np.int64)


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


# --------------------------------------------------------------------------------------------
# rendering the rig into the depth camera (for a_0 / a_m, and synthetic inputs)


def render_depth(vertices: np.ndarray, triangles: np.ndarray, camera: Camera) -> np.ndarray:
    """Z-buffer rasterization of a triangle mesh into a camera: (H, W) float32 camera z, metres.

    0 where no triangle covers a pixel centre. OpenCV 5's ``cv2.triangleRasterizeDepth`` does
    the work in C++: it images an OpenGL-style centred pinhole (x right, y up, looking down −z,
    principal point at the buffer centre, vertical field of view), so our K maps onto it by
    scaling x by f_x / f_y and shearing x' = x + a z, y' = y + b z for the principal point, which
    leaves z and so the depth buffer exact. :func:`render_depth_numpy` is the slow pure-numpy
    reference (used by the tests to check this mapping). Distortion is ignored.

    Args:
        vertices: (V, 3) station metres; triangles: (T, 3) int indices.
    """
    import cv2

    if not hasattr(cv2, "triangleRasterizeDepth"):
        return render_depth_numpy(vertices, triangles, camera)
    w, h = camera.image_size
    K = camera.K
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    Xc = camera.to_camera(vertices)
    x, y, z = Xc[:, 0], Xc[:, 1], Xc[:, 2]
    a = (cx - (w - 1) / 2.0) / fy
    b = (cy - (h - 1) / 2.0) / fy
    xs = (fx * x + K[0, 1] * y) / fy + a * z
    ys = y + b * z
    rv = np.ascontiguousarray(np.stack([xs, -ys, -z], axis=1), dtype=np.float32)
    tris = np.ascontiguousarray(np.asarray(triangles), dtype=np.int32)
    z_far = 100.0
    depth = np.full((h, w), z_far, np.float32)
    settings = cv2.TriangleRasterizeSettings()
    settings.setCullingMode(cv2.RASTERIZE_CULLING_NONE)
    fov = 2.0 * np.arctan((h / 2.0) / fy)
    depth = cv2.triangleRasterizeDepth(rv, tris, depth, np.eye(4), float(fov), 0.05, z_far, settings)
    depth = np.asarray(depth, np.float32)
    depth[depth >= z_far * 0.999] = 0.0
    return depth


def render_depth_numpy(vertices: np.ndarray, triangles: np.ndarray, camera: Camera, max_bbox_px: int = 12) -> np.ndarray:
    """Pure-numpy z-buffer rasterization (the reference for :func:`render_depth`), same output.

    0 where no triangle covers a pixel centre. Vectorised: triangles whose pixel bounding box
    fits ``max_bbox_px`` are rasterized together, one offset within the box at a time; larger
    ones one by one. Depth is interpolated linearly in screen space (fine at these sizes).

    Args:
        vertices: (V, 3) station metres; triangles: (T, 3) int indices.
    """
    w, h = camera.image_size
    Xc = camera.to_camera(vertices)
    z = Xc[:, 2]
    uv = camera.project(vertices)
    tri = np.asarray(triangles, np.int64)
    tri = tri[np.all(z[tri] > 0.05, axis=1)]
    P = uv[tri]                       # (T, 3, 2)
    Z = z[tri]                        # (T, 3)
    lo = np.floor(P.min(axis=1)).astype(np.int64) + 1   # first integer pixel centre >= min
    lo = np.maximum(lo, 0)
    hi = np.floor(P.max(axis=1)).astype(np.int64)
    hi = np.minimum(hi, [w - 1, h - 1])
    keep = np.all(hi >= lo, axis=1)
    P, Z, lo, hi = P[keep], Z[keep], lo[keep], hi[keep]
    ext = hi - lo + 1
    small = np.all(ext <= max_bbox_px, axis=1)
    zbuf = np.full(h * w, np.inf, np.float64)

    def raster(P, Z, lo, ext_max):
        x0, y0 = P[:, 0, 0], P[:, 0, 1]
        e1 = P[:, 1] - P[:, 0]
        e2 = P[:, 2] - P[:, 0]
        det = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
        ok = np.abs(det) > 1e-12
        P_, Z_, lo_, e1, e2, det, x0, y0 = P[ok], Z[ok], lo[ok], e1[ok], e2[ok], det[ok], x0[ok], y0[ok]
        for dy in range(ext_max[1]):
            for dx in range(ext_max[0]):
                px = lo_[:, 0] + dx
                py = lo_[:, 1] + dy
                rx, ry = px - x0, py - y0
                b1 = (rx * e2[:, 1] - ry * e2[:, 0]) / det
                b2 = (e1[:, 0] * ry - e1[:, 1] * rx) / det
                b0 = 1 - b1 - b2
                inside = (b0 >= 0) & (b1 >= 0) & (b2 >= 0) & (px < w) & (py < h)
                if not inside.any():
                    continue
                zz = (b0 * Z_[:, 0] + b1 * Z_[:, 1] + b2 * Z_[:, 2])[inside]
                idx = (py * w + px)[inside]
                np.minimum.at(zbuf, idx, zz)

    emax = ext.max(axis=1)
    for lo_e, hi_e in ((0, 2), (3, 4), (5, 8), (9, max_bbox_px)):   # buckets: few offsets for tiny triangles
        sel = small & (emax >= lo_e) & (emax <= hi_e)
        if sel.any():
            raster(P[sel], Z[sel], lo[sel], ext[sel].max(axis=0))
    for i in np.flatnonzero(~small):   # large triangles: the whole box at once
        (x0, y0), e1, e2 = P[i, 0], P[i, 1] - P[i, 0], P[i, 2] - P[i, 0]
        det = e1[0] * e2[1] - e1[1] * e2[0]
        if abs(det) < 1e-12:
            continue
        py, px = np.mgrid[lo[i, 1]:hi[i, 1] + 1, lo[i, 0]:hi[i, 0] + 1]
        rx, ry = px - x0, py - y0
        b1 = (rx * e2[1] - ry * e2[0]) / det
        b2 = (e1[0] * ry - e1[1] * rx) / det
        b0 = 1 - b1 - b2
        inside = (b0 >= 0) & (b1 >= 0) & (b2 >= 0)
        zz = (b0 * Z[i, 0] + b1 * Z[i, 1] + b2 * Z[i, 2])[inside]
        np.minimum.at(zbuf, (py * w + px)[inside], zz)
    zbuf[~np.isfinite(zbuf)] = 0.0
    return zbuf.reshape(h, w).astype(np.float32)


def body_triangles(rig) -> np.ndarray:
    """(T, 3) triangles of every skin-coloured part the depth sensor sees (the helmet excluded:
    the subject wears none in the booth)."""
    tris = [p.triangles for name, p in rig.parts.items() if getattr(p, "material", "") != "helmet" and name != "helmet"]
    return np.concatenate(tris, axis=0)


def station_plate(camera: Camera, wall_z: float = -1.2, max_range_m: float = 4.5) -> np.ndarray:
    """(H, W) float32 camera z (metres) of an empty station: the floor y = 0 and a wall at z = wall_z.

    0 beyond ``max_range_m`` (no reading). Used for synthetic inputs and the rig measurements.
    """
    w, h = camera.image_size
    uu, vv = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    rays = pixel_rays(camera, uu.ravel(), vv.ravel())
    C = camera.center
    with np.errstate(divide="ignore", invalid="ignore"):
        s_floor = np.where(rays[:, 1] < -1e-9, -C[1] / rays[:, 1], np.inf)
        s_wall = np.where(rays[:, 2] < -1e-9, (wall_z - C[2]) / rays[:, 2], np.inf)
    s = np.minimum(s_floor, s_wall)
    z_cam = s * (rays @ camera.R[2])
    z_cam[~np.isfinite(z_cam) | (z_cam > max_range_m)] = 0.0
    return z_cam.reshape(h, w).astype(np.float32)


def to_depth_mm(z_m: np.ndarray) -> np.ndarray:
    """(H, W) metres -> uint16 millimetres (0 stays 0)."""
    return np.clip(np.round(np.asarray(z_m) * 1000.0), 0, 65535).astype(np.uint16)


def simulate_depth_frame(body_z: np.ndarray, plate_z: np.ndarray, rng: np.random.Generator | None = None,
                         noise: bool = True, flying_fraction: float = 0.5, missing_fraction: float = 0.01
                         ) -> tuple[np.ndarray, np.ndarray]:
    """A Kinect-v2-like (depth, background) pair in uint16 mm from rendered metres.

    Noise σ = 1.5 mm · (z / 1 m)² (DESIGN.md), flying pixels at silhouette edges (a mix of the
    near and far depths) for ``flying_fraction`` of edge pixels, and missing readings.
    """
    import cv2

    rng = rng or np.random.default_rng(0)
    scene = np.where((body_z > 0) & ((plate_z == 0) | (body_z < plate_z)), body_z, plate_z).astype(np.float64)
    body = (body_z > 0) & (scene == body_z)
    bg = plate_z.astype(np.float64).copy()
    if noise:
        for a in (scene, bg):
            valid = a > 0
            a[valid] += rng.normal(0, 1, valid.sum()) * 1.5e-3 * a[valid] ** 2
        k = np.ones((3, 3), np.uint8)
        b8 = body.astype(np.uint8)
        edge = body & (cv2.erode(b8, k) == 0)
        outer = (cv2.dilate(b8, k) > 0) & ~body
        near_map = cv2.erode(np.where(body, scene, 99.0).astype(np.float32), k).ravel()
        far_map = cv2.dilate(np.where(body, 0.0, scene).astype(np.float32), k).ravel()
        for m in (edge, outer):
            idx = np.flatnonzero(m.ravel() & (rng.random(m.size) < flying_fraction))
            if idx.size:
                near, far = near_map[idx], far_map[idx]
                far = np.where(far > 0, far, near + 1.0)
                alpha = rng.random(idx.size)
                scene.ravel()[idx] = alpha * near + (1 - alpha) * far
        scene[rng.random(scene.shape) < missing_fraction] = 0
        bg[rng.random(bg.shape) < missing_fraction] = 0
    return to_depth_mm(scene), to_depth_mm(bg)


# --------------------------------------------------------------------------------------------
# a_0 and a_m from the rig's own shapes


@dataclass
class RigRatios:
    """Ratios of torso width to avatar height measured on rendered rig shapes (Eq. 4).

    Attributes:
        a0: per torso name, x_m / h of B0; am: of B0 + B_m (v_m = 1); a_female: of B0 + B_4.
        span_ratio: silhouette width / height of B0 in its T-pose (QA reference).
        d_sub_offset_m: d_sub − mark depth for B0 standing on the mark (QA reference).
        height_m: the mean height (rig frame) the rig was rendered at.
        widths_m: the measured ratios x_m / h per shape ("base", names...).
    """

    a0: dict[str, float]
    am: dict[str, float]
    a_female: dict[str, float]
    span_ratio: float
    d_sub_offset_m: float
    height_m: float
    widths_m: dict[str, dict[str, float]] = field(default_factory=dict)


_RATIO_CACHE: dict[tuple, RigRatios] = {}
_RATIO_LOCK = threading.Lock()


def arm_elevation_deg(seg: Segmentation) -> float:
    """Largest angle (degrees) between horizontal and the line from the arm line at the body's
    centre column to a hand tip (the silhouette's leftmost / rightmost pixels): ≈0° in a T-pose."""
    r_arm = arm_line_row(seg)
    cols = np.flatnonzero(seg.mask[r_arm])
    c = 0.5 * (cols[0] + cols[-1]) if cols.size else 0.5 * (seg.bbox[2] + seg.bbox[3])
    out = 0.0
    for col in (seg.bbox[2], seg.bbox[3]):
        rows = np.flatnonzero(seg.mask[:, col])
        dy = abs(float(np.median(rows)) - r_arm)
        dx = max(abs(col - c), 1.0)
        out = max(out, float(np.degrees(np.arctan2(dy, dx))))
    return out


def arm_span_px(seg: Segmentation) -> float:
    """Widest largest-segment over the silhouette's rows (T-pose: the arm span), pixels."""
    return float(seg.row_segments.max())


def render_rig_frame(rig, camera: Camera, height_m: float, v: np.ndarray | None = None,
                     w: np.ndarray | None = None) -> np.ndarray:
    """(H, W) float32 camera z of rig.body_mesh(w, v, height_m) on the mark, metres."""
    w = np.zeros(len(rig.face_names)) if w is None else w
    v = np.zeros(len(rig.body_names)) if v is None else v
    verts = rig.body_mesh(w, v, height_m=height_m)
    return render_depth(verts, body_triangles(rig), camera)


def _camera_key(camera: Camera) -> str:
    """Cache key of a depth camera, rounded so that re-calibrations of one station (and the
    synthesizer's jittered cameras) share their rig ratios: 1 px in K, 5 cm in t, 0.02 in R
    (the ratios change by far less than the sensor's resolution over such differences)."""
    return json.dumps([np.round(camera.K, 0).tolist(), np.round(np.asarray(camera.t) / 0.05).astype(int).tolist(),
                       np.round(np.asarray(camera.R) / 0.02).astype(int).tolist(), list(camera.image_size)])


def rig_body_ratios(rig, camera: Camera, limits: BodyLimits | None = None,
                    heights_m: tuple[float, ...] = (1.60, 1.75, 1.90)) -> RigRatios:
    """a_0 and a_m of Eq. 4 measured from the rig's own shapes with the fitting code (§5.3.1).

    B0 and B0 + B_m (and B0 + B_female) are rendered into ``camera`` standing on the mark,
    scaled to each of ``heights_m``, without noise, in front of an empty plate, then segmented
    and measured by :func:`segment_subject` and :func:`torso_widths` exactly as a capture;
    a = x_m / h with h the rendered mesh's true top of head (the rig's ``height_m`` is the
    2.00 m frame, not the top of B0's head), averaged over the heights (the sensor's 5 mm
    pixels quantise a single rendering). Cached per (rig version, camera, limits); ~1 s the
    first time.
    """
    limits = limits or BodyLimits()
    key = (getattr(rig, "version", id(rig)), _camera_key(camera),
           json.dumps(asdict(limits), sort_keys=True, default=str), tuple(float(h) for h in heights_m))
    with _RATIO_LOCK:
        if key in _RATIO_CACHE:
            return _RATIO_CACHE[key]
    plate = station_plate(camera)
    bg = to_depth_mm(plate)
    names = list(rig.body_names)
    tris = body_triangles(rig)
    shown = np.unique(tris)
    w0 = np.zeros(len(rig.face_names))
    f = float(camera.K[0, 0])

    def measure(v):
        ratios, spans, offsets = [], [], []
        for h in heights_m:
            verts = rig.body_mesh(w0, v, height_m=h)
            top = float(verts[shown, 1].max())
            d, _ = simulate_depth_frame(render_depth(verts, tris, camera), plate, noise=False)
            seg = segment_subject(d, bg, camera, limits)
            w = torso_widths(seg, camera, limits)
            scale = top if limits.ratio_scale == "height" else body_scale_m(seg, camera)
            ratios.append({n: w[n] / scale for n in TORSO_NAMES})
            spans.append(metric_from_pixels(arm_span_px(seg), seg.d_sub, f) / top)
            offsets.append(seg.d_sub - mark_depth(camera))
        mean = {n: float(np.mean([r[n] for r in ratios])) for n in TORSO_NAMES}
        return mean, float(np.mean(spans)), float(np.mean(offsets))

    a0, span, offset = measure(np.zeros(len(names)))
    widths = {"base": a0}
    am = {}
    for name in TORSO_NAMES:
        v = np.zeros(len(names))
        v[names.index(name)] = 1.0
        widths[name] = measure(v)[0]
        am[name] = widths[name][name]
    a_female = dict(a0)
    if "female" in names:
        v = np.zeros(len(names))
        v[names.index("female")] = 1.0
        a_female = widths["female"] = measure(v)[0]
    out = RigRatios(a0, am, a_female, span, offset, float(np.mean(heights_m)), widths)
    with _RATIO_LOCK:
        _RATIO_CACHE[key] = out
    return out


# --------------------------------------------------------------------------------------------
# 6. QA


def qa_item(check: str, ok: bool, value, limit, advice: str) -> dict:
    """One QA entry {check, ok, value, limit, advice} (advice empty when ok)."""
    if isinstance(value, float):
        value = round(value, 4)
    return {"check": check, "ok": bool(ok), "value": value, "limit": limit, "advice": "" if ok else advice}


def body_qa(seg: Segmentation, camera: Camera, ratios: RigRatios | None, height_m: float,
            limits: BodyLimits) -> list[dict]:
    """Operator advice for the body capture (§7): in view, on the mark, T-pose, one person."""
    w, h = camera.image_size
    top, bottom, left, right = seg.bbox
    m = limits.edge_margin_px
    qa = []
    head_clipped = top <= m
    feet_clipped = bottom >= h - 1 - m
    side_clipped = left <= m or right >= w - 1 - m
    qa.append(qa_item("body_head_in_view", not head_clipped, int(top), f"> {m} px from the top edge",
                      "the head is cut off at the top of the depth image: the subject may be too tall or too close "
                      "for the sensor; ask them to step back onto the mark, check the sensor stands level at 1 m"))
    above = float(metric_from_pixels(arm_line_row(seg) - top, seg.d_sub, float(camera.K[1, 1])))
    qa.append(qa_item("body_head_seen", above >= limits.min_head_above_arms_m, above, limits.min_head_above_arms_m,
                      "the depth sensor sees too little head above the arms (dark hair, a hat or a hood absorbs "
                      "its infrared light), so the height reads low: ask the subject to take off the hat, or tie "
                      "back dark hair, and capture again"))
    qa.append(qa_item("body_feet_in_view", not feet_clipped, int(h - 1 - bottom), f"> {m} px from the bottom edge",
                      "the feet are cut off at the bottom of the depth image: ask the subject to step back onto "
                      "the mark; check the sensor height and that nothing stands in front of it"))
    qa.append(qa_item("body_arms_in_view", not side_clipped, [int(left), int(w - 1 - right)], f"> {m} px from the side edges",
                      "an arm or the body is cut off at the side of the depth image: ask the subject to stand "
                      "centred on the mark"))
    f = float(camera.K[0, 0])
    # on the mark: depth and lateral offset
    ref = ratios.d_sub_offset_m if ratios is not None else -0.07
    off = seg.d_sub - mark_depth(camera) - ref
    if off > limits.max_mark_offset_m:
        adv = f"the subject stands {100 * off:.0f} cm behind the mark: ask them to step forward onto it"
    else:
        adv = f"the subject stands {-100 * off:.0f} cm in front of the mark: ask them to step back onto it"
    qa.append(qa_item("body_on_mark", abs(off) <= limits.max_mark_offset_m, float(off),
                      limits.max_mark_offset_m, adv))
    ys, xs = np.nonzero(seg.mask[top + (bottom - top) // 2: bottom + 1])
    ys = ys + top + (bottom - top) // 2
    zc = seg.depth_m[ys, xs]
    ok_px = zc > 0
    if ok_px.any():
        x_station = backproject(camera, xs[ok_px], ys[ok_px], zc[ok_px])[:, 0]
        lateral = float(np.median(x_station))
    else:
        lateral = 0.0
    side = "left" if lateral > 0 else "right"
    qa.append(qa_item("body_centred", abs(lateral) <= limits.max_lateral_m, lateral, limits.max_lateral_m,
                      f"the subject stands {100 * abs(lateral):.0f} cm to their {side} of the mark: ask them to "
                      "move onto it"))
    # T-pose: arm span relative to height (against the rig's own T-pose) and the hands' elevation
    span = float(metric_from_pixels(arm_span_px(seg), seg.d_sub, f)) / max(height_m, 1e-6)
    need = limits.min_arm_span_ratio * (ratios.span_ratio if ratios is not None else 1.0)
    angle = arm_elevation_deg(seg)
    ok = span >= need and angle <= limits.max_arm_angle_deg
    qa.append(qa_item("body_t_pose", ok, [round(span, 3), round(angle, 1)],
                      [round(need, 3), limits.max_arm_angle_deg],
                      "the arms are not out in a T-pose: ask the subject to raise both arms sideways to shoulder "
                      "height, palms down, and hold still"))
    qa.append(qa_item("body_one_person", seg.second_area_ratio <= limits.max_second_body_ratio,
                      seg.second_area_ratio, limits.max_second_body_ratio,
                      "something else large is in front of the background plate (a second person or an object): "
                      "clear the capture area so only the subject stands there"))
    qa.append(qa_item("body_depth_coverage", seg.missing_fraction <= limits.max_missing_fraction,
                      seg.missing_fraction, limits.max_missing_fraction,
                      "the sensor got no reading on much of the body (black or shiny clothing, strong sunlight): "
                      "ask the subject to take off a dark jacket, or shade the windows"))
    qa.append(qa_item("body_height_range", limits.min_height_m <= height_m <= limits.max_height_m, float(height_m),
                      [limits.min_height_m, limits.max_height_m],
                      f"the measured height {100 * height_m:.0f} cm is outside the station's range: check that the "
                      "subject stands upright on the mark with head and feet in view"))
    return qa


# --------------------------------------------------------------------------------------------
# the stage function


@dataclass
class BodyFit:
    """Result of :func:`fit_body_shape` (the BodyShape message without the gender part)."""

    height_m: float
    height_method: str
    heights_m: dict[str, float]
    weights: dict[str, float]
    widths_m: dict[str, float]
    qa: list[dict]
    d_sub_m: float = 0.0
    bbox: tuple[int, int, int, int] = (0, 0, 0, 0)
    head_top: dict = field(default_factory=dict)
    timings_ms: dict[str, float] = field(default_factory=dict)


def fit_body_shape(depth: np.ndarray, background: np.ndarray, depth_camera, rig,
                   limits: BodyLimits | dict | None = None, female_weight: float = 0.0,
                   ratios: RigRatios | None = None) -> BodyFit:
    """Depth-based body fitting (§5.3.1): height and the three torso weights, with QA.

    Args:
        depth, background: (424, 512) uint16 mm (0 = no reading); D and the plate D_bg.
        depth_camera: Camera or its CAM dict (station frame calibration of the depth sensor).
        rig: the template rig (for a_0/a_m; measured once per camera and cached).
        limits: BodyLimits or launch-file dict.
        female_weight: v_4 from the gender stylization (see :func:`body_weights`).
        ratios: precomputed :func:`rig_body_ratios` (else computed/cached here).
    Returns:
        BodyFit. Raises BodyFitError for unusable input (zeros, plate size, nobody there).
    """
    t0 = time.perf_counter()
    limits = BodyLimits.from_params(limits)
    camera = depth_camera if isinstance(depth_camera, Camera) else Camera.from_dict(depth_camera, "depth_camera")
    seg = segment_subject(depth, background, camera, limits)
    t1 = time.perf_counter()
    heights = {"silhouette": height_from_silhouette(seg, camera)}
    head = None
    extra_qa = []
    try:
        head = height_from_depth_camera(seg, camera, limits)
        heights["depth_camera"] = head.height_m
    except BodyFitError as exc:
        extra_qa.append(qa_item("body_head_depth", False, None, None,
                                f"{exc} (the height falls back to the silhouette, Eq. 3)"))
    method = limits.height_method if limits.height_method in heights else "silhouette"
    height = float(heights[method])
    t2 = time.perf_counter()
    if ratios is None:
        ratios = rig_body_ratios(rig, camera, limits)
    t3 = time.perf_counter()
    widths = torso_widths(seg, camera, limits)
    scale = height if limits.ratio_scale == "height" else body_scale_m(seg, camera)
    weights = body_weights(widths, scale, ratios, female_weight, limits.compensate_female)
    qa = body_qa(seg, camera, ratios, height, limits) + extra_qa
    t4 = time.perf_counter()
    return BodyFit(
        height_m=height, height_method=method, heights_m={k: float(v) for k, v in heights.items()},
        weights=weights, widths_m=widths, qa=qa, d_sub_m=seg.d_sub, bbox=seg.bbox,
        head_top=asdict(head) if head is not None else {},
        timings_ms={"segment": 1e3 * (t1 - t0), "height": 1e3 * (t2 - t1), "rig_ratios": 1e3 * (t3 - t2),
                    "widths_qa": 1e3 * (t4 - t3)})


# --------------------------------------------------------------------------------------------
# overrides and presets


def resolve_preset(name: str, presets: dict) -> dict:
    """A named body preset from the launch file: {height_m, weights: {name: v}} (paper §7)."""
    if not presets or name not in presets:
        known = ", ".join(sorted(presets or {})) or "none"
        raise BodyFitError(f"unknown body preset {name!r}; the launch file defines: {known}")
    p = presets[name]
    if not isinstance(p, dict) or "height_m" not in p:
        raise BodyFitError(f"body preset {name!r} must give height_m and weights in the launch file")
    weights = {n: float(p.get("weights", {}).get(n, 0.0)) for n in BODY_WEIGHT_NAMES}
    bad = [n for n in p.get("weights", {}) if n not in BODY_WEIGHT_NAMES]
    if bad:
        raise BodyFitError(f"body preset {name!r} has unknown weight(s) {bad}; use {list(BODY_WEIGHT_NAMES)}")
    return {"height_m": float(p["height_m"]), "weights": weights}


def gender_override(label: str) -> dict:
    """The gender dict for an operator override (wins over the classifier)."""
    if label not in ("female", "male"):
        raise BodyFitError(f"gender override must be 'female' or 'male', got {label!r}")
    p = 1.0 if label == "female" else 0.0
    return {"label": label, "p_female": p, "c_g": 0.0, "female_weight": p, "source": "override"}


def combine_body_shape(fit: BodyFit | None, gender: dict, overrides: dict, presets: dict) -> dict:
    """The BodyShape fields from the depth fit, the gender and the operator overrides.

    Overrides win: a ``body_preset`` replaces height and weights (its ``female`` weight too,
    unless a ``gender`` override is given); a ``gender`` override sets the female weight.
    """
    overrides = overrides or {}
    qa = list(fit.qa) if fit is not None else []
    if overrides.get("body_preset"):
        p = resolve_preset(str(overrides["body_preset"]), presets)
        weights = dict(p["weights"])
        if not overrides.get("gender") and "female" not in (presets[overrides["body_preset"]].get("weights") or {}):
            weights["female"] = float(gender.get("female_weight", 0.0))
        height, method = p["height_m"], f"preset:{overrides['body_preset']}"
    elif fit is not None:
        weights = dict(fit.weights)
        weights["female"] = float(gender.get("female_weight", 0.0))
        height, method = fit.height_m, fit.height_method
    else:
        raise BodyFitError("no body fit and no body preset")
    if overrides.get("gender"):
        weights["female"] = float(gender["female_weight"])
    return {
        "height_m": float(height), "height_method": method,
        "heights_m": dict(fit.heights_m) if fit is not None else {},
        "weights": {n: float(weights.get(n, 0.0)) for n in BODY_WEIGHT_NAMES},
        "widths_m": dict(fit.widths_m) if fit is not None else {},
        "gender": gender, "qa": qa,
    }


# --------------------------------------------------------------------------------------------
# the node

def _load_rig():
    """The template rig (a seam for tests)."""
    from avatarbooth.rig import load_rig

    return load_rig()


class BodyFitter(Node):
    """DepthFrame + FaceLandmarks (joined by capture_id) -> BodyShape (§5.3).

    Params (launch file): ``limits`` (BodyLimits fields), ``body_presets`` ({name: {height_m,
    weights}}), ``gender`` (params of :class:`avatarbooth.nodes.gender.GenderClassifier`:
    method, fisher_model, c_max), ``calibration`` (optional path of the station's
    calibration.json: the rig ratios a_0/a_m for its depth camera are measured at setup; any
    other depth camera gets its own, measured once on its first capture and cached).
    """

    name = "body_fitter"
    inputs = ["DepthFrame", "FaceLandmarks"]
    outputs = ["BodyShape"]

    def setup(self):
        from avatarbooth.nodes.gender import GenderClassifier

        params = dict(getattr(self, "params", None) or {})
        self.limits = BodyLimits.from_params(params.get("limits"))
        self.presets = dict(params.get("body_presets") or {})
        for name in self.presets:
            resolve_preset(name, self.presets)   # a bad preset is a launch-file error: say so at start
        self.rig = _load_rig()
        self.gender = GenderClassifier(**(params.get("gender") or {}))
        self.gender.warm_up()
        self._ratios: dict[str, RigRatios] = {}
        if params.get("calibration"):   # the station's calibration.json: measure a_0/a_m now, not on capture 1
            from avatarbooth.cameras import Calibration

            self.ratios_for(Calibration.load(params["calibration"]).depth)

    def ratios_for(self, camera: Camera) -> RigRatios:
        key = _camera_key(camera)
        if key not in self._ratios:
            self._ratios[key] = rig_body_ratios(self.rig, camera, self.limits)
        return self._ratios[key]

    def process(self, inputs, ctx):
        from avatarbooth.messages import BodyShape

        frame = inputs["DepthFrame"]
        landmarks = inputs["FaceLandmarks"]
        overrides = dict(getattr(ctx, "overrides", None) or {})
        result = body_shape_from_inputs(
            np.asarray(frame.depth), np.asarray(frame.background), frame.depth_camera,
            np.asarray(landmarks.crop), np.asarray(landmarks.crop_points), self.rig, self.limits,
            self.gender, overrides, self.presets, self.ratios_for)
        return [BodyShape(**result)]


def body_shape_from_inputs(depth, background, depth_camera, crop, crop_points, rig, limits, classifier,
                           overrides=None, presets=None, ratios_for=None) -> dict:
    """The whole §5.3 stage on plain arrays: gender, depth fit, overrides -> BodyShape fields.

    Raises StageFailure with an actionable reason when the capture cannot be fitted (no
    subject, unusable depth map) and no body preset was chosen.
    """
    from avatarbooth.nodes.gender import GenderError

    overrides = overrides or {}
    presets = presets or {}
    timings = {}
    t0 = time.perf_counter()
    gender_qa = []
    if overrides.get("gender"):
        try:
            gender = gender_override(str(overrides["gender"]))
        except BodyFitError as exc:
            raise StageFailure(str(exc)) from None
    else:
        try:
            g = classifier.classify(crop, crop_points)
            gender = {"label": g.label, "p_female": g.p_female, "c_g": g.c_g,
                      "female_weight": g.female_weight, "source": g.source}
        except GenderError as exc:
            gender = {"label": "unknown", "p_female": 0.0, "c_g": 0.0, "female_weight": 0.0, "source": "none"}
            gender_qa.append(qa_item("gender_face", False, None, None,
                                     f"{exc}; the body gets no female stylization (set a gender override if wanted)"))
    timings["gender"] = 1e3 * (time.perf_counter() - t0)
    t1 = time.perf_counter()
    camera = depth_camera if isinstance(depth_camera, Camera) else Camera.from_dict(depth_camera, "depth_camera")
    fit = None
    try:
        ratios = ratios_for(camera) if ratios_for is not None else None
        fit = fit_body_shape(depth, background, camera, rig, limits, gender["female_weight"], ratios)
    except BodyFitError as exc:
        if not overrides.get("body_preset"):
            raise StageFailure(str(exc)) from None
        gender_qa.append(qa_item("body_depth_fit", False, None, None, f"{exc} (the body preset is used instead)"))
    timings["body_fit"] = 1e3 * (time.perf_counter() - t1)
    try:
        out = combine_body_shape(fit, gender, overrides, presets)
    except BodyFitError as exc:
        raise StageFailure(str(exc)) from None
    out["qa"] = out["qa"] + gender_qa
    out["timings_ms"] = timings
    return out


# --------------------------------------------------------------------------------------------
# commands


def register(subparsers) -> None:
    """`avatarbooth fit-body`, `avatarbooth bench-body` and (from gender.py) `avatarbooth gender`."""
    p = subparsers.add_parser("fit-body", help="fit height and torso shape (and gender) to one capture (paper §5.3)")
    p.add_argument("capture_dir", metavar="CAPTURE_DIR")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--height-method", choices=HEIGHT_METHODS, default=None)
    p.add_argument("--gender", choices=("female", "male"), default=None, help="override the classifier")
    p.add_argument("--no-gender", action="store_true", help="skip the gender classifier (female weight 0)")
    p.set_defaults(func=_cmd_fit_body)
    b = subparsers.add_parser("bench-body", help="time the body fit + gender against the budget (0.03 s)")
    b.add_argument("--json", action="store_true")
    b.add_argument("--repeat", type=int, default=30)
    b.add_argument("--captures", default=None, help="a folder of captures to time on (default: synthetic)")
    b.set_defaults(func=_cmd_bench_body)
    e = subparsers.add_parser("eval-body", help="height/weight errors of the body fit on captures with truth.json")
    e.add_argument("captures", help="a folder of capture folders (or one)")
    e.add_argument("--json", action="store_true")
    e.add_argument("--gender", action="store_true", help="also classify gender from c1.jpg and score it")
    e.set_defaults(func=_cmd_eval_body)
    from avatarbooth.nodes import gender as _gender

    _gender.register(subparsers)


def _err(msg: str) -> int:
    print(f"avatarbooth: {msg}", file=sys.stderr)
    return 1


def fit_capture(folder, limits=None, classifier=None, gender_override_label=None, use_gender=True) -> dict:
    """Run the stage on one capture folder -> BodyShape fields + timings_ms (for the commands).

    The face crop comes from c1.jpg (HOG + 68 points, this module's stand-in for the landmark
    detector's forwarded crop). One-off costs (model loads, the rig ratios for this depth
    camera) are reported apart as ``setup_ms`` so ``timings_ms`` is the warm per-capture cost.
    """
    from avatarbooth.nodes.gender import GenderClassifier, GenderError, detect_face_crop
    from avatarbooth.recording import read_capture

    t0 = time.perf_counter()
    cap = read_capture(folder)
    rig = _load_rig()
    limits = BodyLimits.from_params(limits)
    overrides = {}
    crop = pts = None
    if gender_override_label:
        overrides["gender"] = gender_override_label
    elif use_gender:
        try:
            crop, pts = detect_face_crop(cap.c1_jpeg)
        except GenderError:
            crop = pts = None
    if not use_gender and not gender_override_label:
        overrides["gender"] = "male"   # female weight 0
    classifier = classifier or GenderClassifier()
    if crop is not None:
        classifier.warm_up()
    ratios = rig_body_ratios(rig, cap.calibration.depth, limits)
    setup_ms = 1e3 * (time.perf_counter() - t0)

    class _NoFace:
        def classify(self, crop, points):
            raise GenderError("no face found in c1.jpg for the gender classifier")

    out = body_shape_from_inputs(cap.depth, cap.background, cap.calibration.depth, crop, pts, rig, limits,
                                 classifier if crop is not None else _NoFace(), overrides,
                                 ratios_for=lambda cam: ratios)
    if not use_gender and not gender_override_label:
        out["gender"] = {"label": "unknown", "p_female": 0.0, "c_g": 0.0, "female_weight": 0.0, "source": "skipped"}
    out["setup_ms"] = setup_ms
    out["capture_id"] = cap.capture_id
    if cap.truth is not None:
        out["truth"] = {k: cap.truth.get(k) for k in ("height_m", "gender", "body_weights")}
    return out


def _cmd_fit_body(args) -> int:
    from avatarbooth.recording import RecordingError

    limits = {"height_method": args.height_method} if args.height_method else None
    try:
        out = fit_capture(args.capture_dir, limits, gender_override_label=args.gender, use_gender=not args.no_gender)
    except RecordingError as exc:
        return _err(str(exc))
    except (BodyFitError, StageFailure) as exc:
        return _err(f"{args.capture_dir}: {exc}")
    if args.json:
        print(json.dumps(out, default=_json_default))
    else:
        print(f"height {100 * out['height_m']:.1f} cm ({out['height_method']}); "
              + ", ".join(f"{k} {100 * v:.1f} cm" for k, v in out["heights_m"].items()))
        print("weights " + ", ".join(f"{k} {v:.2f}" for k, v in out["weights"].items()))
        print("widths  " + ", ".join(f"{k} {100 * v:.1f} cm" for k, v in out["widths_m"].items()))
        g = out["gender"]
        print(f"gender  {g['label']} (p_female {g['p_female']:.2f}, c_g {g['c_g']:.1f}, source {g['source']})")
        for q in out["qa"]:
            if not q["ok"]:
                print(f"QA {q['check']}: {q['advice']}")
    return 0


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def _cmd_eval_body(args) -> int:
    from avatarbooth.recording import RecordingError, list_captures

    folders = list_captures(args.captures)
    if not folders:
        return _err(f"{args.captures}: no capture folders (with capture.json) found")
    rows = []
    for f in folders:
        try:
            out = fit_capture(f, use_gender=args.gender)
        except (RecordingError, BodyFitError, StageFailure) as exc:
            rows.append({"capture": str(f), "error": str(exc)})
            continue
        truth = out.get("truth") or {}
        row = {"capture": str(f), "height_m": out["height_m"], "heights_m": out["heights_m"],
               "truth_height_m": truth.get("height_m"), "weights": out["weights"],
               "truth_weights": truth.get("body_weights"), "gender": out["gender"],
               "truth_gender": truth.get("gender"), "timings_ms": out["timings_ms"]}
        rows.append(row)
    summary = evaluate_heights(rows)
    summary["weights"] = evaluate_weights(rows)
    if args.gender:
        from avatarbooth.nodes.gender import confusion

        scored = [r for r in rows if r.get("truth_gender") in ("female", "male") and "gender" in r]
        summary["gender"] = confusion([r["truth_gender"] for r in scored], [r["gender"]["label"] for r in scored])
        males = [r["gender"]["female_weight"] for r in scored if r["truth_gender"] == "male"]
        summary["gender"]["max_female_weight_for_male"] = max(males) if males else None
    result = {"captures": rows, "summary": summary}
    if args.json:
        print(json.dumps(result, default=_json_default))
    else:
        for method in HEIGHT_METHODS:
            if method not in summary:
                continue
            s = summary[method]
            print(f"{method}: n={s['n']} mean abs error {100 * s['mean_abs_m']:.2f} cm, max {100 * s['max_abs_m']:.2f} cm, "
                  f"mean signed {100 * s['mean_signed_m']:+.2f} cm")
        for name, w in summary["weights"].items():
            print(f"weight {name}: n={w['n']} RMSE {w['rmse']:.3f}, correlation {w['corr']:.2f}")
        if "gender" in summary:
            g = summary["gender"]
            print(f"gender: accuracy {100 * g['accuracy']:.1f}% of {g['n']}, confusion {g['confusion']}, "
                  f"largest female weight for a male {g['max_female_weight_for_male']}")
    return 0


def evaluate_heights(rows: list[dict]) -> dict:
    """Mean/max absolute and mean signed height error per method over rows with a truth height."""
    out = {}
    for method in HEIGHT_METHODS:
        err = [r["heights_m"][method] - r["truth_height_m"] for r in rows
               if r.get("truth_height_m") is not None and method in r.get("heights_m", {})]
        if err:
            e = np.asarray(err)
            out[method] = {"n": int(e.size), "mean_abs_m": float(np.abs(e).mean()), "max_abs_m": float(np.abs(e).max()),
                           "mean_signed_m": float(e.mean())}
    return out


def evaluate_weights(rows: list[dict]) -> dict:
    """RMSE and correlation of the fitted torso weights against truth body_weights (where given)."""
    out = {}
    for name in TORSO_NAMES:
        pairs = [(r["weights"][name], r["truth_weights"][name]) for r in rows
                 if "weights" in r and (r.get("truth_weights") or {}).get(name) is not None]
        if len(pairs) >= 2:
            a = np.asarray(pairs, float)
            corr = float(np.corrcoef(a[:, 0], a[:, 1])[0, 1]) if a[:, 0].std() > 0 and a[:, 1].std() > 0 else 0.0
            out[name] = {"n": len(pairs), "rmse": float(np.sqrt(np.mean((a[:, 0] - a[:, 1]) ** 2))), "corr": corr}
    return out


def _cmd_bench_body(args) -> int:
    from avatarbooth.nodes.gender import GenderClassifier, GenderError, detect_face_crop

    rig = _load_rig()
    limits = BodyLimits()
    classifier = GenderClassifier()
    classifier.warm_up()
    frames = []
    if args.captures:
        from avatarbooth.recording import list_captures, read_capture

        for f in list_captures(args.captures)[:5]:
            cap = read_capture(f)
            try:
                crop, pts = detect_face_crop(cap.c1_jpeg)
            except GenderError:
                crop, pts = None, None
            frames.append((cap.depth, cap.background, cap.calibration.depth, crop, pts))
    if not frames:
        cam = default_depth_camera()
        z = render_rig_frame(rig, cam, 1.75)
        d, bg = simulate_depth_frame(z, station_plate(cam), np.random.default_rng(1))
        crop, pts = _bench_face()
        frames.append((d, bg, cam, crop, pts))
    t0 = time.perf_counter()
    cams = [f[2] if isinstance(f[2], Camera) else Camera.from_dict(f[2]) for f in frames]
    ratios = [rig_body_ratios(rig, c, limits) for c in cams]
    setup_ms = 1e3 * (time.perf_counter() - t0) / len(cams)
    body_ms, gender_ms, total_ms, cpu_ms = [], [], [], []
    for i in range(max(1, args.repeat)):
        k = i % len(frames)
        d, bg, _, crop, pts = frames[k]
        c0 = time.process_time()
        t0 = time.perf_counter()
        if crop is not None:
            try:
                classifier.classify(crop, pts)
            except GenderError:
                pass
        t1 = time.perf_counter()
        fit_body_shape(d, bg, cams[k], rig, limits, ratios=ratios[k])
        t2 = time.perf_counter()
        cpu_ms.append(1e3 * (time.process_time() - c0))
        gender_ms.append(1e3 * (t1 - t0))
        body_ms.append(1e3 * (t2 - t1))
        total_ms.append(1e3 * (t2 - t0))
    try:
        load = os.getloadavg()[0]
    except (AttributeError, OSError):
        load = None
    res = {
        "repeat": len(total_ms), "inputs": "captures" if args.captures else "synthetic",
        "setup_ms_rig_ratios_per_camera": setup_ms,
        "body_fit_ms": {"p50": float(np.median(body_ms)), "max": float(np.max(body_ms))},
        "gender_ms": {"p50": float(np.median(gender_ms)), "max": float(np.max(gender_ms))},
        "total_ms": {"p50": float(np.median(total_ms)), "p95": float(np.percentile(total_ms, 95))},
        "cpu_ms_per_capture": {"p50": float(np.median(cpu_ms))},
        "load_average_1min": load, "cores": os.cpu_count(),
        "budget_ms": 30.0, "paper_ms": {"body_fit": 140.0, "gender": 100.0, "total": 240.0},
        "within_budget": bool(np.median(total_ms) <= 30.0),
    }
    if args.json:
        print(json.dumps(res))
    else:
        print(f"body fit {res['body_fit_ms']['p50']:.1f} ms (paper 140 ms), gender {res['gender_ms']['p50']:.1f} ms "
              f"(paper 100 ms), total p50 {res['total_ms']['p50']:.1f} ms / p95 {res['total_ms']['p95']:.1f} ms, "
              f"budget 30 ms; CPU {res['cpu_ms_per_capture']['p50']:.1f} ms per capture; one-off rig ratios {setup_ms:.0f} ms "
              f"per camera; load average {load}")
    return 0


def default_depth_camera() -> Camera:
    """The reference depth sensor of DESIGN.md: 512×424, f_d = 365 px, 1.9 m from the mark, 1.0 m high, level."""
    from avatarbooth.cameras import intrinsics, look_at

    R, t = look_at(np.array([0.0, 1.0, 1.9]), np.array([0.0, 1.0, 0.0]))
    return Camera((512, 424), intrinsics(365.0, (512, 424)), np.zeros(5), R, t, "synthetic-depth")


def _bench_face():
    """A face crop + 68 points for the benchmark: scikit-image's astronaut (public domain)."""
    from avatarbooth.nodes.gender import GenderError, detect_face_crop_image

    try:
        from skimage import data

        img = np.ascontiguousarray(data.astronaut()[..., ::-1])
        return detect_face_crop_image(img)
    except (ImportError, GenderError):
        return None, None
