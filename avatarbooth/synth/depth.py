"""The depth map of a synthetic capture (paper §3): the subject and the background plate seen by a
Kinect-like sensor, its noise growing with distance, missing readings and flying pixels at edges.
"""
from __future__ import annotations

import numpy as np
from avatarbooth.cameras import Camera
from avatarbooth.render import render_depth
from avatarbooth.synth.subject import Subject
from .options import SynthOptions

KINECT_RANGE_M = (0.5, 4.5)


# ---------------------------------------------------------------------------- depth


def plate_depth(camera: Camera, wall_z: float, floor_y: float = 0.0) -> np.ndarray:
    """(H, W) float64 camera-frame z (metres) of the empty station: a wall at station
    z = ``wall_z`` (behind the mark, negative) and the floor y = ``floor_y``; inf if neither."""
    w, h = camera.image_size
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(camera.K).T  # z_cam = 1
    d = rays @ camera.R  # station directions (R^T d), per unit camera z
    C = camera.center
    with np.errstate(divide="ignore", invalid="ignore"):
        s_wall = np.where(d[..., 2] < 0, (wall_z - C[2]) / d[..., 2], np.inf)
        s_floor = np.where(d[..., 1] < 0, (floor_y - C[1]) / d[..., 1], np.inf)
    s = np.minimum(s_wall, s_floor)
    s[s <= 0] = np.inf
    return s


def kinect_noise(z: np.ndarray, rng: np.random.Generator, missing: float) -> np.ndarray:
    """Kinect-v2-like readings of a clean depth map z (metres, inf = nothing): Gaussian noise
    σ = 1.5 mm · (z / 1 m)², ``missing`` readings dropped, outside 0.5–4.5 m dropped; returns
    (H, W) uint16 millimetres, 0 = no reading."""
    zz = np.where(np.isfinite(z), z, 0.0)
    noisy = zz + rng.standard_normal(z.shape) * 1.5e-3 * zz**2
    mm = np.round(noisy * 1000.0)
    bad = ~np.isfinite(z) | (zz < KINECT_RANGE_M[0]) | (zz > KINECT_RANGE_M[1]) | (rng.random(z.shape) < missing)
    mm[bad] = 0
    return np.clip(mm, 0, 65535).astype(np.uint16)


def flying_pixels(scene: np.ndarray, subject_mask: np.ndarray, rng: np.random.Generator, fraction: float) -> np.ndarray:
    """Mix fore- and background depth at silhouette edges (the Kinect's flying pixels).

    Args:
        scene: (H, W) clean depth, metres; subject_mask: (H, W) bool.
    Returns: a copy of ``scene`` where ``fraction`` of the edge pixels (both sides of the
    silhouette) hold t·z_fg + (1 − t)·z_bg, t ~ U(0, 1).
    """
    import cv2

    m = subject_mask.astype(np.uint8)
    k = np.ones((3, 3), np.uint8)
    edge = (cv2.dilate(m, k) != cv2.erode(m, k))
    finite = np.where(np.isfinite(scene), scene, 10.0).astype(np.float32)
    fg = cv2.erode(finite, k)   # min filter
    bg = cv2.dilate(finite, k)  # max filter
    pick = edge & (rng.random(scene.shape) < fraction) & (bg < 9.0)
    t = rng.random(scene.shape)
    out = scene.copy()
    out[pick] = (t * fg + (1 - t) * bg)[pick]
    return out


def render_depth_pair(camera: Camera, subject: Subject, rng: np.random.Generator, options: SynthOptions
                      ) -> tuple[np.ndarray, np.ndarray, dict]:
    """(depth, background) uint16 mm maps of the subject before the plate, and the plate alone."""
    wall_z = -(options.wall_m + float(rng.uniform(-0.2, 0.2)) - camera.center[2])
    if options.depth_noise == "kinect_v2":  # holes, flying pixels, multipath, floor tilt
        from avatarbooth.synth.depth_noise import sensor_depth_pair

        return sensor_depth_pair(camera, subject, rng, options.missing, wall_z)
    plate = plate_depth(camera, wall_z)
    tris = np.concatenate(list(subject.triangles.values()))
    body = render_depth(camera, subject.verts, tris).astype(np.float64)
    mask = body < plate
    scene = np.where(mask, body, plate)
    scene = flying_pixels(scene, mask, rng, options.flying)
    depth = kinect_noise(scene, rng, options.missing)
    background = kinect_noise(plate, rng, options.missing)
    return depth, background, {"wall_z_m": round(float(wall_z), 4), "subject_pixels": int(mask.sum())}
