"""Camera geometry and calibration.json reading (DESIGN.md, Recording format)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from avatarbooth.cameras import Calibration, CalibrationError, Camera, intrinsics, look_at, triangulate


def station_calibration() -> Calibration:
    size = (3456, 5184)
    cams = {}
    for name, height in (("c1", 1.80), ("c2", 1.55)):
        R, t = look_at([0.0, height, 2.0], [0.0, 1.65, 0.0])
        cams[name] = Camera(size, intrinsics(12790.0, size), np.zeros(5), R, t, f"SER-{name}")
    R, t = look_at([0.0, 1.0, 1.9], [0.0, 1.0, 0.0])
    depth = Camera((512, 424), intrinsics(365.0, (512, 424)), np.zeros(5), R, t, "DEPTH")
    return Calibration(cams, depth)


def test_look_at_points_the_camera_at_the_target():
    cal = station_calibration()
    for cam in cal.cameras.values():
        uv = cam.project(np.array([[0.0, 1.65, 0.0]]))[0]
        assert np.allclose(uv, [(3456 - 1) / 2, (5184 - 1) / 2], atol=1e-6)
    # image +y is down: a point above the target projects to a smaller row
    c1 = cal.c1
    assert c1.project([[0, 1.75, 0]])[0, 1] < c1.project([[0, 1.65, 0]])[0, 1]
    # station +x (subject's left) appears on the image's right for a camera facing the subject
    assert c1.project([[0.1, 1.65, 0]])[0, 0] > c1.project([[0.0, 1.65, 0]])[0, 0]
    assert np.allclose(c1.center, [0, 1.80, 2.0])


def test_triangulate_recovers_points_and_reports_reprojection_error():
    cal = station_calibration()
    rng = np.random.default_rng(0)
    X = rng.normal([0, 1.65, 0.05], 0.05, size=(68, 3))
    p1, p2 = cal.c1.project(X), cal.c2.project(X)
    Y, err = triangulate(cal.c1, cal.c2, p1, p2)
    assert np.abs(Y - X).max() < 1e-6
    assert err.max() < 1e-4
    Y, err = triangulate(cal.c1, cal.c2, p1 + rng.normal(0, 1.0, p1.shape), p2)
    assert 0.05 < err.mean() < 2.0


def test_projection_with_distortion_matches_opencv():
    import cv2

    cal = station_calibration()
    cam = cal.c1
    cam.dist = np.array([-0.05, 0.01, 0.001, -0.0005, 0.0])
    X = np.array([[0.1, 1.7, 0.0], [-0.1, 1.6, 0.05]])
    rvec, _ = cv2.Rodrigues(cam.R)
    ref, _ = cv2.projectPoints(X, rvec, cam.t, cam.K, cam.dist)
    assert np.allclose(cam.project(X), ref.reshape(-1, 2), atol=1e-6)


def test_calibration_round_trip(tmp_path):
    cal = station_calibration()
    cal.save(tmp_path / "calibration.json")
    back = Calibration.load(tmp_path / "calibration.json")
    assert back.to_dict() == cal.to_dict()


@pytest.mark.parametrize(
    "mutate, field",
    [
        (lambda d: d.pop("depth"), "calibration.depth"),
        (lambda d: d["cameras"].pop("c2"), "calibration.cameras.c2"),
        (lambda d: d["cameras"]["c1"].update(K=[[1, 0], [0, 1]]), "calibration.cameras.c1.K"),
        (lambda d: d["cameras"]["c1"].update(R=np.diag([1, 1, 2]).tolist()), "calibration.cameras.c1.R"),
        (lambda d: d["cameras"]["c2"].update(image_size=[0, 5184]), "calibration.cameras.c2.image_size"),
        (lambda d: d["depth"].update(t=[0, 1]), "calibration.depth.t"),
        (lambda d: d.update(version=2), "calibration.version"),
    ],
)
def test_bad_calibration_names_the_field(tmp_path, mutate, field):
    d = station_calibration().to_dict()
    mutate(d)
    (tmp_path / "calibration.json").write_text(json.dumps(d))
    with pytest.raises(CalibrationError, match=field.replace(".", r"\.")):
        Calibration.load(tmp_path / "calibration.json")
