"""Background plate D_bg and the depth sensor's pose from the floor plane (paper §3.2)."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from avatarbooth.cameras import Calibration, Camera, look_at
from avatarbooth.devices.calibrate import (CalibrationInputError, KINECT2_FACTORY, backproject_depth, calibrate_background,
                                           depth_camera_from_factory, depth_pose_from_floor, fit_floor_plane, median_plate)
from avatarbooth.recording import encode_depth_png


def render_room(cam: Camera, wall_z: float = -1.6, noise_mm: float = 2.0, seed: int = 0) -> np.ndarray:
    """(424, 512) uint16 mm: floor y = 0 and a back wall z = wall_z seen by ``cam``; some holes."""
    rng = np.random.default_rng(seed)
    w, h = cam.image_size
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    d_c = np.stack([(u - cam.K[0, 2]) / cam.K[0, 0], (v - cam.K[1, 2]) / cam.K[1, 1], np.ones_like(u, float)], -1)
    d_w = d_c @ cam.R           # rows: R^T d
    C = cam.center
    with np.errstate(divide="ignore", invalid="ignore"):
        t_floor = np.where(d_w[..., 1] < 0, -C[1] / d_w[..., 1], np.inf)
        t_wall = np.where(d_w[..., 2] < 0, (wall_z - C[2]) / d_w[..., 2], np.inf)
    t = np.minimum(t_floor, t_wall)       # d_c has z = 1, so t is the depth along the optical axis
    z = t * 1000.0 + rng.normal(0, noise_mm, t.shape)
    z[~np.isfinite(t) | (t > 8)] = 0
    z[rng.random(t.shape) < 0.03] = 0
    return np.clip(z, 0, 65535).astype(np.uint16)


def _depth_cam(height=1.02, tilt_deg=-6.0, distance=1.9):
    R, t = look_at(np.array([0.0, height, distance]), np.array([0.0, height + distance * np.tan(np.radians(tilt_deg)), 0.0]))
    return depth_camera_from_factory(KINECT2_FACTORY, (R, t), "KINECT-1")


def test_median_plate_ignores_missing_and_outliers():
    a = np.full((4, 5), 1000, np.uint16)
    frames = [a.copy() for _ in range(5)]
    frames[0][0, 0] = 0
    frames[1][0, 0] = 4000
    frames[2][1, 1] = 0
    for f in frames[:4]:
        f[3, 4] = 0
    plate = median_plate(frames)
    assert plate[0, 0] == 1000 and plate[1, 1] == 1000 and plate[2, 2] == 1000
    assert plate[3, 4] == 0  # valid in 1 of 5 frames -> no reading
    assert plate.dtype == np.uint16


def test_floor_plane_height_and_tilt():
    cam = _depth_cam()
    plate = render_room(cam)
    pts = backproject_depth(plate, cam.K, stride=2)
    n, d, inl = fit_floor_plane(pts)
    assert abs(d - 1.02) < 0.01
    R, t, tilt = depth_pose_from_floor(n, d, 1.9)
    assert abs(tilt - (-6.0)) < 0.3
    assert np.degrees(np.arccos(np.clip((np.trace(R @ cam.R.T) - 1) / 2, -1, 1))) < 0.5


def test_calibrate_background_pose_and_plate():
    cam = _depth_cam(height=0.95, tilt_deg=-3.0)
    frames = [render_room(cam, seed=s) for s in range(7)]
    plate, fitted, report = calibrate_background(frames, cam)
    assert plate.shape == (424, 512) and plate.dtype == np.uint16
    assert abs(report["height_m"] - 0.95) < 0.01 and abs(report["tilt_deg"] + 3.0) < 0.3
    assert np.linalg.norm(fitted.center - cam.center) < 0.015
    # the wall behind the mark lands where it is in the station frame
    X = backproject_depth(plate, fitted.K, stride=4)
    Xs = (X - fitted.t) @ fitted.R  # camera -> station: R^T (x - t)
    wall = Xs[Xs[:, 1] > 0.3]
    assert abs(np.median(wall[:, 2]) + 1.6) < 0.03


def test_no_floor_in_view_is_explained():
    cam = _depth_cam(tilt_deg=25.0)  # looking up: the floor is out of view
    frames = [render_room(cam, wall_z=-1.0)]
    frames[0][frames[0] > 0] = 3000   # a flat wall facing the sensor only
    with pytest.raises(CalibrationInputError, match="floor"):
        calibrate_background(frames, cam)


def test_cli_background_from_pngs(tmp_path):
    cam = _depth_cam()
    pngs = []
    for s in range(3):
        p = tmp_path / f"bg{s}.png"
        p.write_bytes(encode_depth_png(render_room(cam, seed=s)))
        pngs.append(str(p))
    K = np.array([[1000.0, 0, 1727.5], [0, 1000.0, 2591.5], [0, 0, 1]])
    R, t = look_at(np.array([0, 1.8, 2.0]), np.array([0, 1.65, 0]))
    calib = Calibration({"c1": Camera((3456, 5184), K, np.zeros(5), R, t, "S1"),
                         "c2": Camera((3456, 5184), K, np.zeros(5), R, t + np.array([0, 0.25, 0]), "S2")},
                        depth_camera_from_factory())
    path = tmp_path / "calibration.json"
    calib.save(path)
    p = subprocess.run([sys.executable, "-m", "avatarbooth.cli", "calibrate", "background", "--calibration", str(path),
                        "--from-png", *pngs, "--json"], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    rep = json.loads(p.stdout)
    assert abs(rep["height_m"] - 1.02) < 0.01 and abs(rep["tilt_deg"] + 6) < 0.3
    out = Calibration.load(path)
    assert abs(out.depth.center[1] - 1.02) < 0.01 and out.c1.serial == "S1"
    assert (tmp_path / "background.png").is_file()
    p = subprocess.run([sys.executable, "-m", "avatarbooth.cli", "calibrate", "background", "--calibration", str(path)],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 1 and "--device" in p.stderr
