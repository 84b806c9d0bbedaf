"""The far PD (the headset's IPD) from pupils that fixate the cameras, and the synthesizer's gaze."""
import numpy as np
import pytest

from avatarbooth.nodes.face_fitter.ipd import (PUPIL_TO_ROTATION_CENTRE_M, far_pd_mm,
                                               rotation_centres_of_fixating_pupils)
from avatarbooth.synth.gaze import EyeModel, gaze_directions, magnify_iris_px, rotation_between


def _fixating(centres, target, r=PUPIL_TO_ROTATION_CENTRE_M):
    d = target - centres
    return centres + r * d / np.linalg.norm(d, axis=1, keepdims=True)


@pytest.mark.parametrize("distance_m", [0.5, 1.0, 2.0, 3.0])
def test_far_pd_undoes_the_vergence_exactly(distance_m):
    rng = np.random.default_rng(3)
    for _ in range(20):
        ipd = rng.uniform(0.054, 0.074)
        mid = np.array([rng.uniform(-0.05, 0.05), 1.6 + rng.uniform(-0.1, 0.1), 0.1])
        C = np.stack([mid - [ipd / 2, 0, 0], mid + [ipd / 2, 0, 0]])
        T = np.array([rng.uniform(-0.1, 0.1), rng.uniform(1.3, 1.9), mid[2] + distance_m])
        P = _fixating(C, T)
        # the pupils converge: their distance is short of the far PD by ≈ 2 r sin θ
        short = (ipd - np.linalg.norm(P[1] - P[0])) * 1000
        theta = np.arctan(ipd / 2 / distance_m)
        assert short == pytest.approx(2 * PUPIL_TO_ROTATION_CENTRE_M * 1000 * np.sin(theta), rel=0.2)
        assert np.allclose(rotation_centres_of_fixating_pupils(P, T), C, atol=1e-9)
        assert far_pd_mm(P, T, [1, 0, 0]) == pytest.approx(ipd * 1000, abs=1e-6)


def test_far_pd_is_measured_along_the_head_axis():
    C = np.array([[-0.031, 1.6, 0.1], [0.031, 1.6, 0.1]])
    T = np.array([0.0, 1.6, 2.1])
    P = _fixating(C, T)
    P[1, 2] += 0.004  # 4 mm of triangulation error in depth does not lengthen the IPD
    assert far_pd_mm(P, T, [1, 0, 0]) == pytest.approx(62.0, abs=0.01)


def test_gaze_directions_and_rotation():
    a, b = np.array([0.1, 0.2, 1.0]), np.array([-0.3, 0.0, 1.0])
    R = rotation_between(a, b)
    assert np.allclose(R @ R.T, np.eye(3)) and np.linalg.det(R) == pytest.approx(1.0)
    assert np.allclose(R @ (a / np.linalg.norm(a)), b / np.linalg.norm(b))
    C = np.array([[-0.03, 1.6, 0.1], [0.03, 1.6, 0.1]])
    T = np.array([0.0, 1.7, 2.1])
    cam = gaze_directions(C, "camera", T, np.eye(3))
    assert cam[0, 0] > 0 > cam[1, 0]  # each eye turns inward
    assert np.allclose(gaze_directions(C, "parallel", T, np.eye(3)), [[0, 0, 1], [0, 0, 1]])
    with pytest.raises(ValueError, match="gaze"):
        gaze_directions(C, "sideways", T, np.eye(3))


def test_iris_magnified_about_the_pupil():
    px = {"eye_right": np.array([[10.0, 10.0], [14.0, 10.0]]), "eye_left": np.array([[50.0, 10.0], [46.0, 10.0]])}
    out = magnify_iris_px(px, np.array([[10.0, 10.0], [50.0, 10.0]]), 2.0)
    assert np.allclose(out["eye_right"], [[10, 10], [12, 10]]) and np.allclose(out["eye_left"], [[50, 10], [48, 10]])
    assert EyeModel().is_default() and not EyeModel(iris_scale=1.1).is_default()
