"""Stereo chessboard calibration (paper §3.2): synthetic boards with known truth, the OpenCV set, the CLI."""
from __future__ import annotations

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from avatarbooth.cameras import Calibration, Camera, look_at
from avatarbooth.devices.calibrate import (CalibrationInputError, board_points, calibrate_stereo, find_board_corners,
                                           pair_images, place_in_station, station_board_pose)

PATTERN = (9, 6)
SQUARE = 0.04  # m
W, H, F = 1600, 1200, 1400.0


def _board_texture(px: int = 60) -> tuple[np.ndarray, float]:
    cols, rows = PATTERN[0] + 1, PATTERN[1] + 1
    margin = px
    img = np.full((rows * px + 2 * margin, cols * px + 2 * margin), 255, np.uint8)
    for r in range(rows):
        for c in range(cols):
            if (r + c) % 2 == 0:
                img[margin + r * px: margin + (r + 1) * px, margin + c * px: margin + (c + 1) * px] = 0
    return img, px / SQUARE, 2 * px  # texture, pixels per metre, first inner corner (texture px)


def _render(cam: Camera, R_sb: np.ndarray, o: np.ndarray) -> np.ndarray:
    """Image of the board whose frame is x_station = R_sb x_board + o (first inner corner at the board origin)."""
    tex, ppm, c0 = _board_texture()
    # texture pixel (a, b) -> board point ((a - c0)/ppm, (b - c0)/ppm, 0): the first inner corner is the origin
    T = np.array([[1 / ppm, 0, -c0 / ppm], [0, 1 / ppm, -c0 / ppm], [0, 0, 1]])
    Rc = cam.R @ R_sb
    tc = cam.R @ o + cam.t
    Hm = cam.K @ np.column_stack([Rc[:, 0], Rc[:, 1], tc]) @ T
    img = cv2.warpPerspective(tex, Hm, (W, H), flags=cv2.INTER_AREA, borderValue=200)
    return cv2.GaussianBlur(img, (3, 3), 0.6)


def _rig():
    K = np.array([[F, 0, W / 2 - 0.5], [0, F, H / 2 - 0.5], [0, 0, 1]])
    R1, t1 = look_at(np.array([0.0, 1.80, 2.0]), np.array([0.0, 1.65, 0.0]))
    R2, t2 = look_at(np.array([0.0, 1.55, 2.0]), np.array([0.0, 1.65, 0.0]))
    return Camera((W, H), K, np.zeros(5), R1, t1), Camera((W, H), K, np.zeros(5), R2, t2)


@pytest.fixture(scope="module")
def synthetic_set(tmp_path_factory):
    root = tmp_path_factory.mktemp("chess")
    (root / "c1").mkdir()
    (root / "c2").mkdir()
    c1, c2 = _rig()
    rng = np.random.default_rng(3)
    n = 0
    for i in range(14):
        ang = rng.uniform(-0.35, 0.35, 3)
        Rb = cv2.Rodrigues(ang)[0] @ np.diag([1.0, -1.0, -1.0])
        centre = np.array([rng.uniform(-0.15, 0.15), rng.uniform(1.55, 1.75), rng.uniform(0.3, 0.8)])
        o = centre - Rb @ np.array([(PATTERN[0] - 1) / 2 * SQUARE, (PATTERN[1] - 1) / 2 * SQUARE, 0])
        cv2.imwrite(str(root / "c1" / f"view{i:02d}.png"), _render(c1, Rb, o))
        cv2.imwrite(str(root / "c2" / f"view{i:02d}.png"), _render(c2, Rb, o))
        n += 1
    blank = np.full((H, W), 128, np.uint8)
    cv2.imwrite(str(root / "c1" / "view99.png"), blank)
    cv2.imwrite(str(root / "c2" / "view99.png"), _render(c2, np.diag([1.0, -1, -1]), np.array([-0.16, 1.75, 0.7])))
    # the station board: vertical on the mark, top corner row 1.75 m high
    R_sb, o = station_board_pose(PATTERN, SQUARE, 1.75)
    cv2.imwrite(str(root / "board_c1.png"), _render(c1, R_sb, o))
    cv2.imwrite(str(root / "board_c2.png"), _render(c2, R_sb, o))
    return root, c1, c2


def test_corners_found_and_ordered(synthetic_set):
    root, c1, _ = synthetic_set
    g = cv2.imread(str(root / "board_c1.png"), cv2.IMREAD_GRAYSCALE)
    k = find_board_corners(g, PATTERN)
    R_sb, o = station_board_pose(PATTERN, SQUARE, 1.75)
    truth = c1.project(board_points(PATTERN, SQUARE) @ R_sb.T + o)
    assert np.abs(k - truth).max() < 0.5
    assert find_board_corners(np.full((H, W), 128, np.uint8), PATTERN) is None


def test_stereo_recovers_intrinsics_baseline_and_station_frame(synthetic_set):
    root, c1, c2 = synthetic_set
    pairs = pair_images(root / "c1", root / "c2")
    assert len(pairs) == 15
    res = calibrate_stereo(pairs, PATTERN, SQUARE, distortion=False)
    assert res.rms_px < 0.3
    assert abs(res.baseline - 0.25) < 0.003                      # the 25 cm vertical baseline
    assert np.abs(res.cam1.K - c1.K).max() < 0.005 * F
    assert [r["image"].endswith("view99.png") and r["camera"] == "c1" for r in res.rejected] == [True]
    assert len(res.per_image) == 14
    res = place_in_station(res, root / "board_c1.png", root / "board_c2.png", PATTERN, SQUARE, 1.75)
    # points at the mark come out right in the station frame (what landmark triangulation needs) ...
    from avatarbooth.cameras import triangulate

    R_sb, o = station_board_pose(PATTERN, SQUARE, 1.75)
    truth = board_points(PATTERN, SQUARE) @ R_sb.T + o
    X, err = triangulate(res.cam1, res.cam2, c1.project(truth), c2.project(truth))
    assert np.abs(X - truth).max() < 0.004 and err.max() < 1.0
    # ... while the camera centres, 2 m from a 36 x 24 cm board, are known to a few cm here
    # (a 200 px board; at the station's f = 12,790 px the board spans ~2,000 px)
    assert np.linalg.norm(res.cam1.center - c1.center) < 0.06
    assert np.linalg.norm(res.cam2.center - c2.center) < 0.06
    angle = np.degrees(np.arccos(np.clip((np.trace(res.cam1.R @ c1.R.T) - 1) / 2, -1, 1)))
    assert angle < 1.5
    assert res.station_check["c2_station_board_rms_px"] < 1.0


def test_cli_writes_design_calibration(synthetic_set, tmp_path):
    root, c1, c2 = synthetic_set
    out = tmp_path / "calibration.json"
    cmd = [sys.executable, "-m", "avatarbooth.cli", "calibrate", "stereo", "--c1", str(root / "c1"), "--c2", str(root / "c2"),
           "--pattern", "9x6", "--square", "40", "--out", str(out), "--no-distortion", "--json",
           "--station-board", str(root / "board_c1.png"), str(root / "board_c2.png"), "--board-top-height", "1.75",
           "--serial-c1", "A1", "--serial-c2", "B2", "--depth-intrinsics", "kinect2"]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    rep = json.loads(p.stdout)
    assert {"rms_px", "baseline_m", "per_image", "rejected"} <= set(rep)
    assert abs(rep["baseline_m"] - 0.25) < 0.003 and rep["rejected"][0]["image"].endswith("view99.png")
    cal = Calibration.load(out)
    assert cal.c1.serial == "A1" and cal.c2.serial == "B2"
    assert cal.depth.image_size == (512, 424) and abs(cal.depth.K[0, 0] - 365.456) < 1e-6
    assert abs(cal.c1.center[1] - 1.80) < 0.06 and abs(cal.c2.center[1] - 1.55) < 0.06
    assert abs((cal.c1.center - cal.c2.center)[1] - 0.25) < 0.004


def test_cli_bad_input_is_named(tmp_path):
    p = subprocess.run([sys.executable, "-m", "avatarbooth.cli", "calibrate", "stereo", "--c1", str(tmp_path / "nope"),
                        "--c2", str(tmp_path), "--square", "25", "--out", str(tmp_path / "c.json")],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 1 and "nope" in p.stderr and "not a folder" in p.stderr
    with pytest.raises(CalibrationInputError, match="COLSxROWS"):
        from avatarbooth.devices.calibrate import parse_pattern

        parse_pattern("9by6")


def test_opencv_stereo_set(shared_data):
    d = shared_data / "calibration" / "opencv_9x6"
    if not d.is_dir():
        pytest.skip("opencv_9x6 absent")
    pairs = pair_images(d, d)
    assert len(pairs) == 13 and pairs[0][0].name == "left01.jpg" and pairs[0][1].name == "right01.jpg"
    res = calibrate_stereo(pairs, PATTERN, 1.0)
    assert res.rms_px < 0.5
    assert 3.0 < res.baseline < 3.7          # squares; the cameras sit side by side (T mostly along x)
    assert abs(res.T[0]) > 0.95 * res.baseline
