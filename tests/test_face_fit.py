"""Face fitter (issue 4, paper §5.2 Eq. 2): exact Jacobian, bounds, recovery of synthetic truth
(no rendering: rig landmarks projected into the calibrated station cameras, 1 px noise,
triangulated), IPD estimates, the node."""
from __future__ import annotations

import numpy as np
import pytest

from avatarbooth.nodes import face_fitter as ff
from avatarbooth.nodes.landmarks.bench import station_calibration
from avatarbooth.nodes.landmarks.synthetic import random_rig, synthetic_landmarks


def _template_rig():
    try:
        from avatarbooth.rig import load_rig
    except ImportError:
        pytest.skip("avatarbooth.rig is not in this checkout")
    try:
        return load_rig()
    except Exception as exc:  # the rig assets not built
        pytest.skip(f"template rig not loadable: {exc}")


@pytest.fixture(scope="module")
def fake_rig():
    return random_rig(seed=3)


@pytest.fixture(scope="module")
def cal():
    return station_calibration()


def test_station_calibration_matches_design(cal):
    assert cal.c1.image_size == (3456, 5184) and cal.c1.focal_px == pytest.approx(12790)
    assert cal.c1.center == pytest.approx([0, 1.80, 2.0]) and cal.c2.center == pytest.approx([0, 1.55, 2.0])


def test_jacobian_is_exact(fake_rig):
    rng = np.random.default_rng(0)
    B = fake_rig.landmark_basis
    F0 = fake_rig.face_landmarks(np.zeros(15)).astype(float)
    S = ff.landmark_scales(fake_rig.landmark_inner)
    q = F0 + rng.normal(scale=0.01, size=F0.shape)
    x = np.concatenate([rng.uniform(0, 1, 15), rng.normal(scale=0.3, size=3), rng.normal(scale=0.1, size=3)])
    f, J = ff.eq2_residuals(x, q, F0, B, S)
    h = 1e-6
    Jn = np.stack([(ff.eq2_residuals(x + h * e, q, F0, B, S, False) - ff.eq2_residuals(x - h * e, q, F0, B, S, False)) / (2 * h)
                   for e in np.eye(len(x))], 1)
    assert np.abs(J - Jn).max() < 1e-6 * max(1.0, np.abs(J).max())
    # the weight columns are the constant landmark basis, rotated and scaled by S
    assert np.allclose(J[:, 0].reshape(68, 3), -S * (B[0] @ ff.rodrigues(x[15:18])[0].T))


def test_outer_contour_scaling():
    S = ff.landmark_scales(np.arange(68) >= 17)
    assert np.all(S[:17] == [0.5, 0.5, 0.0]) and np.all(S[17:] == 1.0)


def test_contour_depth_drift_does_not_change_the_fit(fake_rig, cal):
    rng = np.random.default_rng(1)
    q, truth = synthetic_landmarks(fake_rig, rng, cal, noise_px=0.0)
    a = ff.fit_face_shape(q, fake_rig)
    q2 = q.copy()
    q2[:17, 2] += rng.normal(scale=0.02, size=17)  # the contour slides: its depth drifts by cm
    b = ff.fit_face_shape(q2, fake_rig)
    assert np.abs(a.weights - b.weights).max() < 1e-6


def test_noise_free_recovers_truth_fake_rig(fake_rig, cal):
    rng = np.random.default_rng(2)
    for _ in range(10):
        q, truth = synthetic_landmarks(fake_rig, rng, cal, noise_px=0.0)
        fit = ff.fit_face_shape(q, fake_rig)
        assert np.abs(fit.weights - truth["weights"]).max() < 1e-3
        assert np.abs(fit.rotation - truth["R"]).max() < 1e-3
        assert np.abs(fit.translation - truth["t"]).max() < 1e-4
        assert fit.iterations <= 50 and fit.converged and fit.rms_mm < 1e-3


def test_bounds_hold(fake_rig, cal):
    """Truth outside [0, 1] (a face beyond the rig's extremes) gives weights clamped to the box."""
    rng = np.random.default_rng(4)
    w = rng.uniform(0, 1, 15)
    w[[0, 5]] = [1.3, -0.3]
    q, truth = synthetic_landmarks(fake_rig, rng, cal, noise_px=0.0, w=w)
    fit = ff.fit_face_shape(q, fake_rig)
    assert np.all(fit.weights >= 0) and np.all(fit.weights <= 1)
    assert fit.weights[0] == pytest.approx(1.0, abs=1e-9) and fit.weights[5] == pytest.approx(0.0, abs=1e-9)


def test_matches_scipy_trf(fake_rig, cal):
    rng = np.random.default_rng(5)
    q, _ = synthetic_landmarks(fake_rig, rng, cal, noise_px=1.0)
    fit = ff.fit_face_shape(q, fake_rig)
    w, R, t, cost, _ = ff.fit_with_scipy(q, fake_rig)
    assert fit.cost <= cost * (1 + 1e-6) + 1e-18
    assert np.abs(fit.weights - w).max() < 1e-4


def test_ipd_estimates(fake_rig, cal):
    """The paper's IPD is the eye-landmark means' distance; landmarks_rig corrects it by the fitted
    rig's own landmark/pupil gap, so on rig-made landmarks it equals the eyeball distance."""
    rng = np.random.default_rng(6)
    q, truth = synthetic_landmarks(fake_rig, rng, cal, noise_px=0.0)
    fit = ff.fit_face_shape(q, fake_rig)
    assert fit.ipd_mm_landmarks == pytest.approx(1000 * np.linalg.norm(q[36:42].mean(0) - q[42:48].mean(0)))
    assert fit.ipd_mm_eyeballs == pytest.approx(truth["eyeball_distance_mm"], abs=1e-3)
    assert fit.ipd_mm_landmarks_rig == pytest.approx(truth["eyeball_distance_mm"], abs=1e-3)
    for m, v in (("landmarks", fit.ipd_mm_landmarks), ("eyeballs", fit.ipd_mm_eyeballs)):
        assert ff.fit_face_shape(q, fake_rig, ipd_method=m).ipd_mm == pytest.approx(v)
    with pytest.raises(ValueError, match="ipd_method"):
        ff.fit_face_shape(q, fake_rig, ipd_method="guess")
    # triangulated pupils give the direct estimate, the default; without them the fallback
    x_head = truth["R"][:, 0]  # pupils 62 mm apart along the head's left-right axis, plus depth noise
    pupils = np.array([1.7 * np.eye(3)[1] - 0.031 * x_head, 1.7 * np.eye(3)[1] + 0.031 * x_head + [0, 0, 0.002]])
    withp = ff.fit_face_shape(q, fake_rig, pupils_3d=pupils)
    assert withp.ipd_mm_pupils == pytest.approx(62.0 + 2.0 * x_head[2], abs=1e-3)
    assert withp.ipd_mm == withp.ipd_mm_pupils and withp.ipd_method == "pupils"
    assert fit.ipd_method == ff.IPD_FALLBACK and fit.ipd_mm == pytest.approx(fit.ipd_mm_eyeballs)


def test_depth_weight_option(fake_rig, cal):
    S = ff.landmark_scales(np.arange(68) >= 17, depth_weight=0.125)
    assert np.all(S[17:, 2] == 0.125) and np.all(S[17:, :2] == 1) and np.all(S[:17] == [0.5, 0.5, 0])
    rng = np.random.default_rng(7)
    q, truth = synthetic_landmarks(fake_rig, rng, cal, noise_px=0.0)
    fit = ff.fit_face_shape(q, fake_rig, depth_weight=0.125)
    assert np.abs(fit.weights - truth["weights"]).max() < 1e-3


def test_bad_landmarks_are_rejected(fake_rig):
    with pytest.raises(ValueError, match="68 finite"):
        ff.fit_face_shape(np.full((68, 3), np.nan), fake_rig)


# ------------------------------------------------------------------ the template rig (issue 4 "Show")

def _draws(rig, cal, n, noise_px, seed):
    rng = np.random.default_rng(seed)
    errs, eye_err, rep_err, iters = [], [], [], []
    for _ in range(n):
        q, truth = synthetic_landmarks(rig, rng, cal, noise_px=noise_px)
        fit = ff.fit_face_shape(q, rig)
        errs.append(fit.weights - truth["weights"])
        eye_err.append(fit.ipd_mm_eyeballs - truth["eyeball_distance_mm"])
        rep_err.append(fit.ipd_mm - truth["eyeball_distance_mm"])
        iters.append(fit.iterations)
    return np.array(errs), np.array(eye_err), np.array(rep_err), np.array(iters)


def test_rig_noise_free_recovers_truth(cal):
    rig = _template_rig()
    errs, eye_err, _, iters = _draws(rig, cal, 20, 0.0, seed=10)
    assert np.abs(errs).max() < 1e-3
    assert np.abs(eye_err).max() < 1e-3
    assert iters.max() <= 50


def test_rig_one_pixel_noise(cal):
    """Over many draws: weights RMSE ≤ 0.05, eyeball-distance error mean ≤ 0.5 mm (issue 4)."""
    rig = _template_rig()
    errs, eye_err, rep_err, _ = _draws(rig, cal, 60, 1.0, seed=11)
    rmse = float(np.sqrt(np.mean(errs ** 2)))
    assert rmse <= 0.05, rmse
    assert float(np.mean(np.abs(eye_err))) <= 0.5
    assert float(np.mean(np.abs(rep_err))) <= 0.5  # the reported ipd_mm, whichever estimate it is


def test_node_fits_face_landmarks(cal):
    rig = _template_rig()
    pytest.importorskip("avatarbooth.runtime.testing")
    from avatarbooth.messages import FaceLandmarks
    from avatarbooth.runtime import StageFailure
    from avatarbooth.runtime.testing import InlineNode

    rng = np.random.default_rng(13)
    q, truth = synthetic_landmarks(rig, rng, cal, noise_px=0.0)

    def msg(q3, faces=None):
        return FaceLandmarks(points_2d=truth["points_2d"].astype(np.float32), landmarks_3d=q3,
                             reprojection_px=np.zeros(68, np.float32), best_camera="c1", qa=[],
                             crop=np.zeros((4, 4, 3), np.uint8), crop_offset=[0, 0],
                             crop_points=np.zeros((68, 2), np.float32), calibration=cal.to_dict(), faces=faces or {})

    runner = InlineNode(ff.FaceFitter, {})
    try:
        out = runner.run({"FaceLandmarks": msg(q)})
        assert len(out) == 1 and out[0].schema == "FaceShape"
        shape = out[0]
        assert list(shape.weights) == list(rig.face_names)
        assert np.allclose([shape.weights[k] for k in rig.face_names], truth["weights"], atol=1e-3)
        assert shape.ipd_mm == pytest.approx(truth["eyeball_distance_mm"], abs=1e-2)
        assert shape.rotation.shape == (3, 3) and shape.iterations >= 1
        # garbage landmarks fail this capture; the node keeps serving
        with pytest.raises(StageFailure, match="does not fit"):
            runner.run({"FaceLandmarks": msg(q + rng.normal(scale=0.1, size=q.shape))})
        assert runner.run({"FaceLandmarks": msg(q)})[0].ipd_mm == pytest.approx(shape.ipd_mm)
        # pupils forwarded by the landmark stage become the reported IPD
        x_head = truth["R"][:, 0]
        pup = {"pupils": {"points_3d": [(-0.03 * x_head).tolist(), (0.031 * x_head).tolist()]}}
        assert runner.run({"FaceLandmarks": msg(q, pup)})[0].ipd_mm == pytest.approx(61.0, abs=1e-3)
    finally:
        runner.close()
