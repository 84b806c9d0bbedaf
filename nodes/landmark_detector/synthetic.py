"""Synthetic stereo landmark observations for the face-fit tests and benchmark (no rendering).

A rig's 68 landmarks at random weights w ∈ [0, 1]^15 and a random near-frontal head pose are
projected into both calibrated cameras, disturbed by Gaussian pixel noise and triangulated — the
measurement the face fitter sees on a real capture, without the detector's own errors.
"""
from __future__ import annotations

import math

import numpy as np

from avatarbooth.cameras import triangulate


def rotation_from_euler_deg(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """(3, 3) rotation: roll about z, then pitch about x (up positive), then yaw about y (toward +x positive)."""
    y, p, r = (math.radians(a) for a in (yaw, pitch, roll))
    Ry = np.array([[math.cos(y), 0, math.sin(y)], [0, 1, 0], [-math.sin(y), 0, math.cos(y)]])
    Rx = np.array([[1, 0, 0], [0, math.cos(p), -math.sin(p)], [0, math.sin(p), math.cos(p)]])
    Rz = np.array([[math.cos(r), -math.sin(r), 0], [math.sin(r), math.cos(r), 0], [0, 0, 1]])
    return Ry @ Rx.T @ Rz  # pitch up: the face direction +z turns toward +y


def synthetic_landmarks(rig, rng: np.random.Generator, calibration, noise_px: float = 1.0, w=None,
                        max_angle_deg: float = 10.0, head_height=(1.50, 1.85)) -> tuple[np.ndarray, dict]:
    """Triangulated 3-D landmarks (68, 3) of the rig at random weights and near-frontal pose.

    Returns ``(q, truth)`` with truth = {weights (15,), R (3, 3), t (3,), points_2d (2, 68, 2),
    eyeball_distance_mm, landmarks_3d (68, 3) exact}.
    """
    n = len(rig.face_names)
    w = rng.uniform(0, 1, n) if w is None else np.asarray(w, float)
    M = np.asarray(rig.face_landmarks(w), np.float64)
    yaw, pitch, roll = rng.uniform(-max_angle_deg, max_angle_deg, 3)
    R = rotation_from_euler_deg(yaw, pitch, roll)
    centre = M.mean(0)
    target = np.array([rng.uniform(-0.03, 0.03), rng.uniform(*head_height), rng.uniform(-0.05, 0.05)])
    t = target - R @ centre
    X = M @ R.T + t
    p = np.stack([calibration.c1.project(X), calibration.c2.project(X)])
    if noise_px:
        p = p + rng.normal(scale=noise_px, size=p.shape)
    q, _ = triangulate(calibration.c1, calibration.c2, p[0], p[1])
    eyes = np.asarray(rig.eye_centers(rig.face_mesh(w)), np.float64)
    return q, {"weights": w, "R": R, "t": t, "points_2d": p, "landmarks_3d": X,
               "eyeball_distance_mm": 1000 * float(np.linalg.norm(eyes[0] - eyes[1])),
               "pose_deg": (float(yaw), float(pitch), float(roll))}


def planar_face_photos(calibration, copies: int = 1, face_center=(0.0, 1.65, 0.10), metres_per_px: float = 0.0017,
                       quality: int = 92, texture: np.ndarray | None = None, grain: float = 0.0,
                       seed: int = 0, face_px=(225.0, 132.0)) -> tuple[bytes, bytes]:
    """JPEGs (c1, c2) of scikit-image's public-domain astronaut photo as a flat picture standing
    at ``face_center`` (station metres, facing +z), rendered into both calibrated cameras by the
    plane's homography H = K [R a1, R a2, R a3 + t] — a stereo pair whose landmarks triangulate
    onto that plane. ``copies`` > 1 puts several faces side by side (the two-faces case);
    ``grain`` adds Gaussian sensor noise (grey levels) so the JPEG has a DSLR file's entropy.
    """
    import cv2

    if texture is None:
        import skimage.data

        texture = skimage.data.astronaut()[..., ::-1]
    tex = np.ascontiguousarray(np.hstack([texture] * copies))
    # face_px: the face centre in the texture (the astronaut's: dlib points span x 179–272, y 87–178)
    cu = face_px[0] + (copies - 1) * texture.shape[1] / 2.0
    cv_ = face_px[1]
    s = metres_per_px
    X0, Y0, Z0 = face_center
    A = np.array([[s, 0, X0 - cu * s], [0, -s, Y0 + cv_ * s], [0, 0, Z0]])
    out = []
    for cam in (calibration.c1, calibration.c2):
        H = cam.K @ np.column_stack([cam.R @ A[:, 0], cam.R @ A[:, 1], cam.R @ A[:, 2] + cam.t])
        img = cv2.warpPerspective(tex, H / H[2, 2], tuple(cam.image_size), flags=cv2.INTER_LINEAR,
                                  borderMode=cv2.BORDER_CONSTANT, borderValue=(90, 90, 90))
        if grain:
            noise = np.random.default_rng(seed + len(out)).normal(0, grain, img.shape[:2] + (1,)).astype(np.float32)
            img = np.clip(img.astype(np.float32) + noise, 0, 255).astype(np.uint8)
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])
        out.append(buf.tobytes())
    return out[0], out[1]


def scaled_calibration(calibration, factor: float):
    """The calibration with images ``factor`` times smaller (K scaled), for fast tests."""
    from avatarbooth.cameras import Calibration, Camera

    cams = {}
    for name, c in calibration.cameras.items():
        K = c.K.copy()
        K[:2] /= factor
        K[:2, 2] = (np.asarray(c.K[:2, 2]) + 0.5) / factor - 0.5
        size = (int(round(c.image_size[0] / factor)), int(round(c.image_size[1] / factor)))
        cams[name] = Camera(size, K, c.dist.copy(), c.R.copy(), c.t.copy(), c.serial)
    return Calibration(cams, calibration.depth)
