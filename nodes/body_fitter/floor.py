"""The floor as the depth sensor sees it, for the height (paper §5.3.1: h_sub is over the floor).

The calibration puts the floor at y = 0, but a sensor knocked or a floor not level leaves it a
few degrees off in the sensor's view, and the head top, ≈ 1.9 m from the sensor and ≈ 0.3 m
off its axis, then reads up to ≈ 1.5 cm high or low against the calibrated y = 0. The
background plate D_bg sees the floor itself: :func:`fit_floor_plane` fits a plane to its
readings near y = 0 (least squares, twice trimmed at 2 cm, which also drops the multipath-raised
readings in the wall–floor corner), and :func:`height_over_floor` measures a point's height
along that plane's normal.
"""
from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np

from avatarbooth.cameras import Camera

from .height import HeadTop, backproject, pixel_rays


@dataclass(frozen=True)
class FloorPlane:
    """n · X = d in the station frame (n unit, pointing up); ``n_points`` readings support it."""

    normal: np.ndarray
    offset_m: float
    n_points: int

    @property
    def tilt_deg(self) -> float:
        return float(np.degrees(np.arccos(np.clip(self.normal[1], -1.0, 1.0))))


def fit_floor_plane(background: np.ndarray, camera: Camera, band_m: float = 0.12, reach_m: float = 1.5,
                    min_points: int = 300, stride: int = 3) -> FloorPlane | None:
    """The floor plane from the background plate's readings within ``band_m`` of y = 0 and
    ``reach_m`` of the mark (sideways and in depth), or None when fewer than ``min_points``
    readings are floor (the sensor does not see it).

    Three parameters need far fewer than the plate's 200 000 readings: every ``stride``-th row
    and column (a 512×424 plate gives ≈ 5 000 floor points at 3) keeps the fit's noise a few
    hundredths of a degree while back-projecting a ninth of the pixels (the fit was two thirds
    of the body stage's time on the full plate).

    Args:
        background: (H, W) uint16 mm, D_bg; camera: the depth camera (station frame).
    """
    s = max(1, int(stride))
    sub = background[::s, ::s]
    v, u = np.nonzero(sub > 0)
    bg_mm = sub[v, u]
    v, u = v * s, u * s
    if not len(u):
        return None
    X = backproject(camera, u, v, bg_mm.astype(np.float64) * 1e-3)
    keep = (np.abs(X[:, 1]) < band_m) & (np.abs(X[:, 0]) < reach_m) & (np.abs(X[:, 2]) < reach_m)
    P = X[keep]
    for _ in range(3):
        if len(P) < min_points:
            return None
        A = np.stack([P[:, 0], P[:, 2], np.ones(len(P))], 1)
        coef, *_ = np.linalg.lstsq(A, P[:, 1], rcond=None)
        res = P[:, 1] - A @ coef
        P = P[np.abs(res) < 0.02]
    a, b, c = coef
    n = np.array([-a, 1.0, -b])
    k = float(np.linalg.norm(n))
    return FloorPlane(n / k, float(c) / k, int(len(P)))


def height_over_floor(point: np.ndarray, plane: FloorPlane) -> float:
    """Distance of a station point (3,) above ``plane``, metres."""
    return float(np.asarray(point, np.float64) @ plane.normal - plane.offset_m)


def head_top_point(head: HeadTop, camera: Camera) -> np.ndarray:
    """(3,) the head top of :func:`~.height.height_from_depth_camera` as a station point: on the
    grazing ray at the vertex's depth, lowered by the skull-curvature term it applied."""
    ray = pixel_rays(camera, np.array([head.centre_col]), np.array([head.ray_row]))[0]
    C = camera.center
    s = (head.vertex_z - C[2]) / ray[2]
    p = C + s * ray
    p[1] -= head.ray_height_at_vertex - head.height_m
    return p


_PLATE_FLOORS: dict[tuple[str, bytes], FloorPlane | None] = {}
_PLATE_LOCK = threading.Lock()


def plate_floor(background: np.ndarray, camera: Camera) -> FloorPlane | None:
    """:func:`fit_floor_plane` of a background plate, once per plate and camera: the plate is
    recorded once with nobody on the mark and comes with every depth frame, so its floor is
    looked up by a digest of its bytes (≈ 0.3 ms for a 512×424 plate, a tenth of the fit).
    Keeps the last 8 plates."""
    import hashlib

    digest = hashlib.blake2b(np.ascontiguousarray(background).tobytes(), digest_size=16).hexdigest()
    cam = b"".join(np.ascontiguousarray(np.asarray(a, np.float64)).tobytes()
                   for a in (camera.K, camera.R, camera.t, camera.dist))
    key = (f"{digest}{background.shape}", cam)
    with _PLATE_LOCK:
        if key in _PLATE_FLOORS:
            return _PLATE_FLOORS[key]
    floor = fit_floor_plane(background, camera)
    with _PLATE_LOCK:
        while len(_PLATE_FLOORS) >= 8:
            _PLATE_FLOORS.pop(next(iter(_PLATE_FLOORS)))
        _PLATE_FLOORS[key] = floor
    return floor
