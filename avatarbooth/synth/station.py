"""The synthetic station: camera geometry of DESIGN.md "The station" (paper §3.1, Fig. 3).

Two portrait DSLRs 2.0 m in front of the mark, ``c1`` (top) at 1.80 m and ``c2`` (bottom) at
1.55 m (vertical baseline 0.25 m), toed in toward ≈1.65 m; 55 mm lens on an APS-C sensor whose
22.3 mm long side spans 5184 px, so f = 55 / 22.3 · 5184 ≈ 12,786 px. A Kinect-v2-like depth
sensor (512×424, f ≈ 365 px) 1.9 m in front of the mark, 1.0 m high, level. Each synthetic
station is jittered a little (a few cm, a fraction of a degree to a degree) as real ones differ.
"""
from __future__ import annotations

import numpy as np

from avatarbooth.cameras import Calibration, Camera, intrinsics, look_at

DSLR_SIZE = (3456, 5184)  # (width, height), portrait
DSLR_F_PX = 55.0 / 22.3 * 5184  # ≈ 12,786 px
DEPTH_SIZE = (512, 424)
DEPTH_F_PX = 365.0
C1_HEIGHT, C2_HEIGHT, DSLR_DISTANCE, TOE_IN_HEIGHT = 1.80, 1.55, 2.0, 1.65
DEPTH_HEIGHT, DEPTH_DISTANCE = 1.0, 1.9


def rotation_about(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    """(3, 3) rotation by ``angle_rad`` about a unit ``axis`` (Rodrigues)."""
    import cv2

    axis = np.asarray(axis, float)
    return cv2.Rodrigues(axis / np.linalg.norm(axis) * angle_rad)[0]


def jittered_camera(position, target, size, f_px, rng: np.random.Generator | None, pos_cm: float,
                    angle_deg: float, f_rel: float, pp_px: float, serial: str) -> Camera:
    """A camera at ``position`` looking at ``target`` (station metres), perturbed by up to
    ``pos_cm`` in position, ``angle_deg`` of rotation about a random axis, a relative focal
    length error ``f_rel`` and principal-point offsets ``pp_px`` (uniform jitter; none when
    ``rng`` is None)."""
    position = np.asarray(position, float).copy()
    target = np.asarray(target, float).copy()
    K = intrinsics(f_px, size)
    R, _ = look_at(position, target)
    if rng is not None:
        position += rng.uniform(-1, 1, 3) * pos_cm / 100.0
        R, _ = look_at(position, target + rng.uniform(-1, 1, 3) * pos_cm / 100.0)
        axis = rng.normal(size=3)
        R = rotation_about(axis, np.radians(rng.uniform(-1, 1) * angle_deg)) @ R
        f = f_px * (1 + rng.uniform(-1, 1) * f_rel)
        K[0, 0] = K[1, 1] = f
        K[:2, 2] += rng.uniform(-1, 1, 2) * pp_px
    t = -R @ position
    return Camera(tuple(size), K, np.zeros(5), R, t, serial)


def station_calibration(rng: np.random.Generator | None = None, serial_tag: str = "0000") -> Calibration:
    """The synthetic station's calibration (DESIGN.md "The station"), jittered by ``rng``.

    Returns a :class:`Calibration` with ``c1``, ``c2`` (3456×5184, f ≈ 12,786 px, toed in toward
    1.65 m) and ``depth`` (512×424, f ≈ 365 px, level at 1.0 m, 1.9 m from the mark).
    """
    c1 = jittered_camera([0, C1_HEIGHT, DSLR_DISTANCE], [0, TOE_IN_HEIGHT, 0], DSLR_SIZE, DSLR_F_PX,
                         rng, 2.0, 0.5, 0.005, 15, f"SYN-C1-{serial_tag}")
    c2 = jittered_camera([0, C2_HEIGHT, DSLR_DISTANCE], [0, TOE_IN_HEIGHT, 0], DSLR_SIZE, DSLR_F_PX,
                         rng, 2.0, 0.5, 0.005, 15, f"SYN-C2-{serial_tag}")
    depth = jittered_camera([0, DEPTH_HEIGHT, DEPTH_DISTANCE], [0, DEPTH_HEIGHT, 0], DEPTH_SIZE, DEPTH_F_PX,
                            rng, 2.0, 1.0, 0.0, 0, f"SYN-KV2-{serial_tag}")
    return Calibration({"c1": c1, "c2": c2}, depth)


def scaled_camera(camera: Camera, factor: float) -> Camera:
    """The same camera imaging at ``factor`` × its resolution (for the reduced test mode)."""
    w, h = camera.image_size
    size = (max(1, int(round(w * factor))), max(1, int(round(h * factor))))
    K = camera.K.copy()
    K[0, 0] *= factor
    K[1, 1] *= factor
    K[0, 1] *= factor
    K[0, 2] = (K[0, 2] + 0.5) * factor - 0.5
    K[1, 2] = (K[1, 2] + 0.5) * factor - 0.5
    return Camera(size, K, camera.dist.copy(), camera.R.copy(), camera.t.copy(), camera.serial)
