"""Step 1 of the body fit (paper §5.3.1, first paragraph): background subtraction of D against
the plate D_bg with the 5 cm tolerance, morphological clean-up, the largest connected body and
the average subject depth d_sub."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from avatarbooth.cameras import Camera

from .limits import BodyFitError, BodyLimits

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
        bridged: (H, W) bool, the mask and the dropouts (no reading where the plate has one)
            touching the body: what the silhouette would be if the sensor had read them (a hole
            across a forearm cuts the arm's run of the mask, not of this).
    """

    mask: np.ndarray
    depth_m: np.ndarray
    d_sub: float
    bbox: tuple[int, int, int, int]
    second_area_ratio: float
    missing_fraction: float
    foreground_px: int
    bridged: np.ndarray | None = field(default=None, repr=False)
    _row_segments: np.ndarray | None = field(default=None, repr=False)
    _bridged_segments: np.ndarray | None = field(default=None, repr=False)

    @property
    def row_segments(self) -> np.ndarray:
        """(H,) longest run of silhouette per row, pixels (computed once)."""
        if self._row_segments is None:
            self._row_segments = row_largest_segments(self.mask[:, self.bbox[2]:self.bbox[3] + 1])
        return self._row_segments

    @property
    def bridged_row_segments(self) -> np.ndarray:
        """(H,) longest run per row of ``bridged`` (the sensor's dropouts on the body do not cut
        it), pixels; ``row_segments`` without dropouts (computed once)."""
        if self.bridged is None:
            return self.row_segments
        if self._bridged_segments is None:
            self._bridged_segments = row_largest_segments(self.bridged)
        return self._bridged_segments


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
    # the sensor's dropouts (no reading where the plate has one) join what they separate: a hole
    # across a wrist leaves the hand on the body, not a blob of its own (they only connect: the
    # silhouette is still the foreground's)
    dropout = ~has_d & has_b
    joint = (fg_u8 > 0) | dropout
    n, labels = cv2.connectedComponents(joint.astype(np.uint8), connectivity=8)
    # the body is the component with the most foreground (a patch of dropouts is no subject)
    areas = np.bincount(labels[fg_u8 > 0], minlength=n)[1:] if n > 1 else np.zeros(0, np.int64)
    if not len(areas):
        raise BodyFitError(
            "no subject in front of the background plate (only small blobs of noise): ask the subject to "
            "stand on the mark facing the sensor and capture again")
    order = np.argsort(areas)[::-1]
    body_label = int(order[0]) + 1
    if areas[order[0]] < limits.min_subject_px:
        raise BodyFitError(
            "no subject in front of the background plate (only small blobs of noise): ask the subject to "
            "stand on the mark facing the sensor and capture again")
    second = float(areas[order[1]] / areas[order[0]]) if len(order) > 1 else 0.0
    body = labels == body_label
    mask = fill_holes(body & (fg_u8 > 0))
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
    return Segmentation(mask, depth_sub, d_sub, bbox, second, missing, foreground_px, mask | (body & dropout))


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
