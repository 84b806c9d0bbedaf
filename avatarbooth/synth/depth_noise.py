"""A Kinect v2 / Azure Kinect class depth-sensor model for synthetic captures.

The synthesizer's basic model (:func:`avatarbooth.synth.capture.kinect_noise`) has Gaussian
axial noise and a few random dropouts. Real time-of-flight sensors of this class add, and this
model renders:

- axial noise growing with the square of the distance (σ ≈ 1.5 mm · (z / 1 m)²: the quadratic
  law of Khoshelham & Elberink 2012, "Accuracy and resolution of Kinect depth data for indoor
  mapping applications", Sensors 12(2); at 2 m it is within the Azure Kinect DK's specified
  random error of ≤ 17 mm, "Azure Kinect DK hardware specifications", depth camera);
- holes: blobs of missing readings where the surface returns too little infrared (dark hair
  and fabric; the specifications' "invalid pixels" for low signal), ``holes`` blobs of 2–8 px;
- flying pixels: mixtures of fore- and background depth in a band of ``flying_band_px`` px at
  silhouette edges (the "mixed pixels" of ToF at depth discontinuities);
- multipath: light bouncing off the wall and floor lengthens readings near the wall–floor
  corner by up to ``multipath_m`` (decaying over 0.2 m from the corner);
- a floor a few degrees off level against the calibration (``tilt_deg``: the station as the
  sensor sees it is turned about the mark, while the calibration written is the nominal one).

Loose clothing changes the surface, not the sensor: :mod:`avatarbooth.synth.clothing` (``synth --clothing loose``).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: the profiles ``synth --depth-noise`` offers
DEPTH_NOISE_PROFILES = ("basic", "kinect_v2")


@dataclass(frozen=True)
class SensorModel:
    """Parameters of :func:`realistic_depth` (see the module docstring)."""

    holes: int = 8
    flying_band_px: int = 2
    flying_fraction: float = 0.8
    multipath_m: float = 0.02
    tilt_deg: float = 2.0


def tilted_camera(camera, rng: np.random.Generator, tilt_deg: float):
    """The depth camera as it sees a station whose floor is off level by up to ``tilt_deg``
    (random pitch and roll about the mark, the station origin): rendering the untilted scene
    with R' = R · R_tilt is rendering the tilted scene with the calibrated camera. Returns
    (camera', (pitch, roll) degrees)."""
    import dataclasses

    from avatarbooth.synth.station import rotation_about

    pitch, roll = (float(a) for a in rng.uniform(-tilt_deg, tilt_deg, 2))
    Rt = rotation_about(np.array([1.0, 0, 0]), np.radians(pitch)) @ rotation_about(np.array([0, 0, 1.0]), np.radians(roll))
    return dataclasses.replace(camera, R=np.asarray(camera.R) @ Rt), (round(pitch, 3), round(roll, 3))


def multipath_bias(plate_z: np.ndarray, camera, wall_z: float, amplitude_m: float) -> np.ndarray:
    """(H, W) metres added to readings near the wall–floor corner: ``amplitude_m`` · exp(−d / 0.2 m),
    d the distance of the pixel's wall/floor point from the corner line (y = 0, z = wall_z)."""
    w, h = camera.image_size
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(camera.K).T
    X = camera.center + (rays @ camera.R) * np.where(np.isfinite(plate_z), plate_z, 0.0)[..., None]
    d = np.hypot(X[..., 1], X[..., 2] - wall_z)
    return np.where(np.isfinite(plate_z), amplitude_m * np.exp(-d / 0.2), 0.0)


def hole_mask(shape: tuple[int, int], where: np.ndarray, rng: np.random.Generator, count: int) -> np.ndarray:
    """(H, W) bool: ``count`` round blobs of 2–8 px radius centred on random pixels of ``where``."""
    import cv2

    out = np.zeros(shape, np.uint8)
    ys, xs = np.nonzero(where)
    if not len(ys):
        return out.astype(bool)
    for k in rng.integers(0, len(ys), int(count)):
        cv2.circle(out, (int(xs[k]), int(ys[k])), int(rng.integers(2, 9)), 1, -1)
    return out.astype(bool)


def flying_band(scene: np.ndarray, subject_mask: np.ndarray, rng: np.random.Generator, band_px: int,
                fraction: float) -> np.ndarray:
    """``scene`` with ``fraction`` of the pixels within ``band_px`` of the silhouette holding
    t·z_fg + (1 − t)·z_bg, t ~ U(0, 1) (metres in and out)."""
    import cv2

    m = subject_mask.astype(np.uint8)
    k = np.ones((2 * band_px + 1, 2 * band_px + 1), np.uint8)
    edge = cv2.dilate(m, k) != cv2.erode(m, k)
    finite = np.where(np.isfinite(scene), scene, 10.0).astype(np.float32)
    fg, bg = cv2.erode(finite, k), cv2.dilate(finite, k)
    pick = edge & (rng.random(scene.shape) < fraction) & (bg < 9.0)
    t = rng.random(scene.shape)
    out = scene.copy()
    out[pick] = (t * fg + (1 - t) * bg)[pick]
    return out


def sensor_depth_pair(camera, subject, rng: np.random.Generator, missing: float, wall_z: float,
                      model: SensorModel = SensorModel()) -> tuple[np.ndarray, np.ndarray, dict]:
    """(depth, background) uint16 mm maps of the subject before the plate and of the plate alone,
    through the sensor model (module docstring), and what was drawn. ``camera`` is the calibrated
    depth camera (the floor tilt is applied to a copy)."""
    from avatarbooth.render import render_depth
    from avatarbooth.synth.depth import kinect_noise, plate_depth

    seen, tilt = tilted_camera(camera, rng, model.tilt_deg)
    plate = plate_depth(seen, wall_z)
    tris = np.concatenate(list(subject.triangles.values()))
    body = render_depth(seen, subject.verts, tris).astype(np.float64)
    mask = body < plate
    bias = multipath_bias(plate, seen, wall_z, model.multipath_m)
    plate_mp = plate + bias
    scene = np.where(mask, body, plate_mp)
    scene = flying_band(scene, mask, rng, model.flying_band_px, model.flying_fraction)
    holes = hole_mask(mask.shape, mask, rng, model.holes)
    depth = kinect_noise(scene, rng, missing)
    depth[holes] = 0
    background = kinect_noise(plate_mp, rng, missing)
    return depth, background, {"wall_z_m": round(float(wall_z), 4), "subject_pixels": int(mask.sum()),
                               "sensor": "kinect_v2", "floor_tilt_deg": list(tilt),
                               "hole_pixels": int(holes.sum())}
