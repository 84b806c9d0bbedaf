"""Face fitter (paper §5.2 Eq. 2): exact Jacobian, bounds, recovery of synthetic truth
(no rendering: the template rig's landmarks at random known weights projected into the calibrated station cameras, 1 px noise,
triangulated), IPD estimates, the node."""
from __future__ import annotations

import importlib
import numpy as np
import pytest

from avatarbooth.nodes.face_fitter.eq2 import IPD_FALLBACK, IPD_METHOD, eq2_residuals, eq2_whitened_residuals, landmark_scales, reprojection_residuals, rodrigues
from avatarbooth.nodes.face_fitter.fit import fit_face_shape, fit_with_scipy
from avatarbooth.nodes.face_fitter.node import FaceFitter
from avatarbooth.nodes.landmark_detector.bench import station_calibration
from avatarbooth.nodes.landmark_detector.synthetic import synthetic_landmarks


@pytest.fixture(scope="module")
def rig(template_rig):
    """The template rig: truth is drawn from its own face shapes with random known weights, and the
    fits must recover it."""
    return template_rig


@pytest.fixture(scope="module")
def cal():
    return station_calibration()


def test_station_calibration_matches_design(cal):
    assert cal.c1.image_size == (3456, 5184) and cal.c1.focal_px == pytest.approx(12790)
    assert cal.c1.center == pytest.approx([0, 1.80, 2.0]) and cal.c2.center == pytest.approx([0, 1.55, 2.0])


def test_jacobian_is_exact(rig):
    rng = np.random.default_rng(0)
    B = rig.landmark_basis
    F0 = rig.face_landmarks(np.zeros(15)).astype(float)
    S = landmark_scales(rig.landmark_inner)
    q = F0 + rng.normal(scale=0.01, size=F0.shape)
    x = np.concatenate([rng.uniform(0, 1, 15), rng.normal(scale=0.3, size=3), rng.normal(scale=0.1, size=3)])
    f, J = eq2_residuals(x, q, F0, B, S)
    h = 1e-6
    Jn = np.stack([(eq2_residuals(x + h * e, q, F0, B, S, False) - eq2_residuals(x - h * e, q, F0, B, S, False)) / (2 * h)
                   for e in np.eye(len(x))], 1)
    assert np.abs(J - Jn).max() < 1e-6 * max(1.0, np.abs(J).max())
    # the weight columns are the constant landmark basis, rotated and scaled by S
    assert np.allclose(J[:, 0].reshape(68, 3), -S * (B[0] @ rodrigues(x[15:18])[0].T))


def test_outer_contour_scaling():
    S = landmark_scales(np.arange(68) >= 17)
    assert np.all(S[:17] == [0.5, 0.5, 0.0]) and np.all(S[17:] == 1.0)


def test_contour_depth_drift_does_not_change_the_fit(rig, cal):
    rng = np.random.default_rng(1)
    q, truth = synthetic_landmarks(rig, rng, cal, noise_px=0.0)
    a = fit_face_shape(q, rig)
    q2 = q.copy()
    q2[:17, 2] += rng.normal(scale=0.02, size=17)  # the contour slides: its depth drifts by cm
    b = fit_face_shape(q2, rig)
    assert np.abs(a.weights - b.weights).max() < 1e-6


def test_noise_free_recovers_truth_and_pose(rig, cal):
    """Landmarks of the rig at random known weights and pose: the fit gives them back, and the
    eyeball distance of the fitted rig."""
    rng = np.random.default_rng(2)
    for _ in range(10):
        q, truth = synthetic_landmarks(rig, rng, cal, noise_px=0.0)
        fit = fit_face_shape(q, rig)
        assert np.abs(fit.weights - truth["weights"]).max() < 1e-3
        assert abs(fit.ipd_mm_eyeballs - truth["eyeball_distance_mm"]) < 1e-3
        assert np.abs(fit.rotation - truth["R"]).max() < 1e-3
        assert np.abs(fit.translation - truth["t"]).max() < 1e-4
        assert fit.iterations <= 50 and fit.converged and fit.rms_mm < 1e-3


def test_bounds_hold(rig, cal):
    """Truth outside [0, 1] (a face beyond the rig's extremes) gives weights in the box: the
    box-constrained optimum (scipy's bounded TRF as the reference), the weight pushed past its
    extreme held at the bound. (The rig's shapes overlap, so a weight pushed below 0 may be taken
    over by the others; only the one beyond 1 is checked at its bound.)"""
    rng = np.random.default_rng(4)
    w = rng.uniform(0, 1, 15)
    w[[0, 5]] = [1.3, -0.3]
    q, truth = synthetic_landmarks(rig, rng, cal, noise_px=0.0, w=w)
    fit = fit_face_shape(q, rig)
    assert np.all(fit.weights >= 0) and np.all(fit.weights <= 1)
    assert fit.weights[0] == pytest.approx(1.0, abs=1e-9)
    w_ref, _, _, cost_ref, _ = fit_with_scipy(q, rig)
    assert fit.cost <= cost_ref * (1 + 1e-6) + 1e-18
    assert np.abs(fit.weights - w_ref).max() < 1e-4


def test_matches_scipy_trf(rig, cal):
    rng = np.random.default_rng(5)
    q, _ = synthetic_landmarks(rig, rng, cal, noise_px=1.0)
    fit = fit_face_shape(q, rig)
    w, R, t, cost, _ = fit_with_scipy(q, rig)
    assert fit.cost <= cost * (1 + 1e-6) + 1e-18
    assert np.abs(fit.weights - w).max() < 1e-4


def test_ipd_estimates(rig, cal):
    """The paper's IPD is the eye-landmark means' distance; landmarks_rig corrects it by the fitted
    rig's own landmark/pupil gap, so on rig-made landmarks it equals the eyeball distance."""
    rng = np.random.default_rng(6)
    q, truth = synthetic_landmarks(rig, rng, cal, noise_px=0.0)
    fit = fit_face_shape(q, rig)
    assert fit.ipd_mm_landmarks == pytest.approx(1000 * np.linalg.norm(q[36:42].mean(0) - q[42:48].mean(0)))
    assert fit.ipd_mm_eyeballs == pytest.approx(truth["eyeball_distance_mm"], abs=1e-3)
    assert fit.ipd_mm_landmarks_rig == pytest.approx(truth["eyeball_distance_mm"], abs=1e-3)
    for m, v in (("landmarks", fit.ipd_mm_landmarks), ("eyeballs", fit.ipd_mm_eyeballs)):
        assert fit_face_shape(q, rig, ipd_method=m).ipd_mm == pytest.approx(v)
    with pytest.raises(ValueError, match="ipd_method"):
        fit_face_shape(q, rig, ipd_method="guess")
    # triangulated pupils give the direct estimate, the default; without them the fallback
    x_head = truth["R"][:, 0]  # pupils 62 mm apart along the head's left-right axis, plus depth noise
    pupils = np.array([1.7 * np.eye(3)[1] - 0.031 * x_head, 1.7 * np.eye(3)[1] + 0.031 * x_head + [0, 0, 0.002]])
    withp = fit_face_shape(q, rig, pupils_3d=pupils)
    assert withp.ipd_mm_pupils == pytest.approx(62.0 + 2.0 * x_head[2], abs=1e-3)
    assert withp.ipd_mm == withp.ipd_mm_pupils and withp.ipd_method == "pupils"
    assert fit.ipd_method == IPD_FALLBACK and fit.ipd_mm == pytest.approx(fit.ipd_mm_eyeballs)


def test_depth_weight_option(rig, cal):
    S = landmark_scales(np.arange(68) >= 17, depth_weight=0.125)
    assert np.all(S[17:, 2] == 0.125) and np.all(S[17:, :2] == 1) and np.all(S[:17] == [0.5, 0.5, 0])
    rng = np.random.default_rng(7)
    q, truth = synthetic_landmarks(rig, rng, cal, noise_px=0.0)
    fit = fit_face_shape(q, rig, depth_weight=0.125)
    assert np.abs(fit.weights - truth["weights"]).max() < 1e-3


def test_bad_landmarks_are_rejected(rig):
    with pytest.raises(ValueError, match="68 finite"):
        fit_face_shape(np.full((68, 3), np.nan), rig)


# ------------------------------------------------------------------ the template rig

def _draws(rig, cal, n, noise_px, seed):
    rng = np.random.default_rng(seed)
    errs, eye_err, rep_err, iters = [], [], [], []
    for _ in range(n):
        q, truth = synthetic_landmarks(rig, rng, cal, noise_px=noise_px)
        fit = fit_face_shape(q, rig)
        errs.append(fit.weights - truth["weights"])
        eye_err.append(fit.ipd_mm_eyeballs - truth["eyeball_distance_mm"])
        rep_err.append(fit.ipd_mm - truth["eyeball_distance_mm"])
        iters.append(fit.iterations)
    return np.array(errs), np.array(eye_err), np.array(rep_err), np.array(iters)


def test_one_pixel_noise(rig, cal):
    """Over many draws: weights RMSE ≤ 0.05, eyeball-distance error mean ≤ 0.5 mm."""
    errs, eye_err, rep_err, _ = _draws(rig, cal, 60, 1.0, seed=11)
    rmse = float(np.sqrt(np.mean(errs ** 2)))
    assert rmse <= 0.05, rmse
    assert float(np.mean(np.abs(eye_err))) <= 0.5
    assert float(np.mean(np.abs(rep_err))) <= 0.5  # the reported ipd_mm, whichever estimate it is


def test_node_fits_face_landmarks(rig, cal):
    importlib.import_module("avatarbooth.runtime.testing")
    from avatarbooth.messages import FaceLandmarks, Pupils
    from avatarbooth.runtime import StageFailure
    from avatarbooth.runtime.testing import InlineNode

    rng = np.random.default_rng(13)
    q, truth = synthetic_landmarks(rig, rng, cal, noise_px=0.0)

    def msg(q3, pupils=None):
        return FaceLandmarks(points_2d=truth["points_2d"].astype(np.float32), landmarks_3d=q3,
                             reprojection_px=np.zeros(68, np.float32), best_camera="c1", qa=[],
                             crop=np.zeros((4, 4, 3), np.uint8), crop_offset=[0, 0],
                             crop_points=np.zeros((68, 2), np.float32), calibration=cal.to_dict(), backend="", pupils=pupils)

    runner = InlineNode(FaceFitter, {})
    try:
        out = runner.run({"FaceLandmarks": msg(q)})
        assert len(out) == 1 and out[0].schema == "FaceShape"
        shape = out[0]
        assert list(shape.weights) == list(rig.face_names)
        assert np.allclose([shape.weights[k] for k in rig.face_names], truth["weights"], atol=1e-3)
        assert shape.ipd_mm == pytest.approx(truth["eyeball_distance_mm"], abs=1e-2)
        assert shape.rotation.shape == (3, 3) and shape.iterations >= 1
        assert shape.qa and shape.qa[0]["check"] == "face_fit_rms_mm" and shape.qa[0]["ok"]
        # garbage landmarks: a poor fit is advice for the operator, not a failed capture (DESIGN, QA)
        bad = runner.run({"FaceLandmarks": msg(q + rng.normal(scale=0.1, size=q.shape))})[0]
        assert bad.qa[0]["check"] == "face_fit_rms_mm" and not bad.qa[0]["ok"]
        assert bad.qa[0]["value"] > bad.qa[0]["limit"] and "capture again" in bad.qa[0]["advice"]
        # landmarks that could not be triangulated fail this capture; the node keeps serving
        with pytest.raises(StageFailure, match="NaN"):
            runner.run({"FaceLandmarks": msg(np.full_like(q, np.nan))})
        assert runner.run({"FaceLandmarks": msg(q)})[0].ipd_mm == pytest.approx(shape.ipd_mm)
        # pupils forwarded by the landmark stage become the reported IPD
        x_head = truth["R"][:, 0]
        pup = Pupils(points_2d={}, points_3d=[(-0.03 * x_head).tolist(), (0.031 * x_head).tolist()], ipd_mm=61.0)
        # ... as the far PD: the eyes' vergence toward the DSLRs undone (ipd.far_pd_mm)
        from avatarbooth.nodes.face_fitter.ipd import far_pd_mm, fixation_point

        with_pupils = runner.run({"FaceLandmarks": msg(q, pup)})[0]
        assert with_pupils.ipd_method == "far_pd" and with_pupils.ipd_mm_pupils == pytest.approx(61.0, abs=1e-3)
        expected = far_pd_mm(np.array(pup.points_3d), fixation_point(cal), with_pupils.rotation[:, 0])
        assert with_pupils.ipd_mm == pytest.approx(expected, abs=1e-6) and with_pupils.ipd_mm > 61.0
    finally:
        runner.close()


# ------------------------------------------------------------------ calibrated method (detector error model)

def _fake_model(rig, offset_scale=0.004, prior_sd=float("inf"), seed=20):
    from avatarbooth.nodes.landmark_detector.error_model import ErrorModel

    rng = np.random.default_rng(seed)
    L = np.tile(0.001 / 0.0015 * np.eye(3), (68, 1, 1))   # σ = 1.5 mm on every axis
    L[:17, 2, 2] = 0.001 / 0.015                          # the contour's depth: σ = 15 mm
    return ErrorModel(backend="fake", landmark_vertices=np.asarray(rig.landmark_vertices, np.int64),
                      offset=rng.normal(scale=offset_scale, size=(68, 3)), whitening=L, prior_sd=prior_sd,
                      ipd_pupils_bias_mm=1.25)


def _q_with_offset(q, truth, model):
    """Landmarks where the detector fires: the rig's landmarks plus the model's rig-frame offset."""
    return q + model.offset @ truth["R"].T


def test_whitened_jacobian_is_exact(rig):
    rng = np.random.default_rng(21)
    B = rig.landmark_basis
    F0 = rig.face_landmarks(np.zeros(15)).astype(float)
    L = rng.normal(size=(68, 3, 3))
    q = F0 + rng.normal(scale=0.01, size=F0.shape)
    prior = np.full(15, 0.3)
    x = np.concatenate([rng.uniform(0, 1, 15), rng.normal(scale=0.3, size=3), rng.normal(scale=0.1, size=3)])
    f, J = eq2_whitened_residuals(x, q, F0, B, L, prior)
    h = 1e-6
    Jn = np.stack([(eq2_whitened_residuals(x + h * e, q, F0, B, L, prior, False)
                    - eq2_whitened_residuals(x - h * e, q, F0, B, L, prior, False)) / (2 * h) for e in np.eye(len(x))], 1)
    assert np.abs(J - Jn).max() < 1e-6 * max(1.0, np.abs(J).max())
    # the diagonal case is Eq. 2's S_i
    S = landmark_scales(rig.landmark_inner)
    Ld = np.zeros((68, 3, 3))
    Ld[:, [0, 1, 2], [0, 1, 2]] = S
    assert np.allclose(eq2_whitened_residuals(x, q, F0, B, Ld, None, False), eq2_residuals(x, q, F0, B, S, False))


def test_calibrated_fit_undoes_the_detector_offset(rig, cal):
    """Landmarks displaced by the detector's (modelled) offset: the calibrated fit recovers w exactly,
    the paper's Eq. 2 on the rig vertices does not."""
    model = _fake_model(rig)
    rng = np.random.default_rng(22)
    worse = 0
    for _ in range(5):
        q, truth = synthetic_landmarks(rig, rng, cal, noise_px=0.0)
        qd = _q_with_offset(q, truth, model)
        fit = fit_face_shape(qd, rig, error_model=model)
        assert fit.method == "calibrated"
        assert np.abs(fit.weights - truth["weights"]).max() < 1e-3
        assert np.abs(fit.rotation - truth["R"]).max() < 1e-3
        plain = fit_face_shape(qd, rig, method="eq2")
        worse += np.abs(plain.weights - truth["weights"]).max() > 0.02
    assert worse >= 4


def test_calibrated_fit_is_robust_to_a_failed_detection(rig, cal):
    """The lower lip found far off in one photo = 10 cm in depth: Cauchy reweighting keeps the shape."""
    model = _fake_model(rig)
    rng = np.random.default_rng(23)
    q, truth = synthetic_landmarks(rig, rng, cal, noise_px=0.5)
    qd = _q_with_offset(q, truth, model)
    qd[[55, 56, 57, 58, 65, 66, 67], 2] += 0.10
    robust = fit_face_shape(qd, rig, error_model=model)
    plain = fit_face_shape(qd, rig, error_model=model, robust_rounds=0)
    e_r = np.sqrt(np.mean((robust.weights - truth["weights"]) ** 2))
    e_p = np.sqrt(np.mean((plain.weights - truth["weights"]) ** 2))
    assert e_r < 0.05 and e_r < 0.5 * e_p, (e_r, e_p)


def test_prior_and_held_weights(rig, cal):
    rng = np.random.default_rng(24)
    q, truth = synthetic_landmarks(rig, rng, cal, noise_px=0.0)
    free = _fake_model(rig)
    strong = _fake_model(rig, prior_sd=1e-4)
    qd = _q_with_offset(q, truth, free)
    w_free = fit_face_shape(qd, rig, error_model=free).weights
    w_prior = fit_face_shape(qd, rig, error_model=strong).weights
    assert np.abs(w_prior - 0.5).max() < 0.5 * np.abs(w_free - 0.5).max()   # MAP pulls toward 0.5
    held = _fake_model(rig)
    held.held = [rig.face_names[3]]
    assert fit_face_shape(qd, rig, error_model=held).weights[3] == 0.5


def test_pupil_ipd_estimates(rig, cal):
    model = _fake_model(rig)
    rng = np.random.default_rng(25)
    q, truth = synthetic_landmarks(rig, rng, cal, noise_px=0.0)
    x_head = truth["R"][:, 0]
    pupils = np.array([-0.031 * x_head, 0.031 * x_head]) + [0, 1.7, 0]
    qd = _q_with_offset(q, truth, model)
    fit = fit_face_shape(qd, rig, error_model=model, pupils_3d=pupils)
    # without a fixation point (no calibration) the far PD is the measured pupil distance
    assert fit.ipd_method == "pupils" and IPD_METHOD == "far_pd"
    assert fit.ipd_mm == fit.ipd_mm_pupils == pytest.approx(62.0, abs=1e-6)
    # with it, the pupils' vergence toward the fixation point 2 m away is undone (≈ +0.33 mm)
    far = fit_face_shape(qd, rig, error_model=model, pupils_3d=pupils, fixation=[0, 1.7, 2.0])
    assert far.ipd_method == "far_pd" and far.ipd_mm == far.ipd_mm_far_pd
    assert far.ipd_mm - 62.0 == pytest.approx(2 * 10.5 * np.sin(np.arctan(0.031 / 2.0)), abs=0.03)
    assert fit.ipd_mm_pupils_calibrated == pytest.approx(62.0 - 1.25, abs=1e-6)
    cal_fit = fit_face_shape(qd, rig, error_model=model, pupils_3d=pupils, ipd_method="pupils_calibrated")
    assert cal_fit.ipd_method == "pupils_calibrated" and cal_fit.ipd_mm == pytest.approx(62.0 - 1.25, abs=1e-6)
    # asked for the calibrated estimate without a model: the raw pupil distance; no pupils: the eyeballs
    assert fit_face_shape(q, rig, pupils_3d=pupils, ipd_method="pupils_calibrated").ipd_method == "pupils"
    assert fit_face_shape(q, rig).ipd_method == IPD_FALLBACK
    with pytest.raises(ValueError, match="no detector error model"):
        fit_face_shape(q, rig, method="calibrated")


def test_build_error_model_recovers_offset_and_spread(rig, cal):
    """Calibration captures whose detections sit at a fixed offset plus noise: the measured model
    has that offset, a whitening of that spread, and fits new captures."""
    from avatarbooth.nodes.landmark_detector.error_model import ErrorModel, build_error_model

    true_model = _fake_model(rig, seed=26)
    rng = np.random.default_rng(27)
    samples = []
    for _ in range(30):
        q, truth = synthetic_landmarks(rig, rng, cal, noise_px=0.0)
        noise = rng.normal(scale=0.0015, size=(68, 3))
        qd = q + (true_model.offset + noise) @ truth["R"].T
        samples.append({"q": qd, "truth_landmarks": q, "truth_weights": truth["weights"], "pupils_3d": None, "ipd_mm": 62.0})
    model, report = build_error_model(samples, rig, "fake", prior_sds=(0.2,))
    assert np.abs(model.offset - true_model.offset).max() < 0.0015
    sd = 0.001 / np.array([np.diag(L).mean() for L in model.whitening])  # ≈ σ for an isotropic Σ
    assert np.all((sd > 0.0008) & (sd < 0.0025))
    assert report["n"] == 30 and model.matches(rig)
    assert ErrorModel.from_json(model.to_json()).offset == pytest.approx(model.offset, abs=1e-6)


def test_stored_dlib_model_matches_the_rig(rig):
    """The shipped dlib model was measured against the rig's landmark vertices; the node uses it."""
    from avatarbooth.nodes.landmark_detector.error_model import load_error_model, model_path

    assert model_path("dlib").is_file(), "the dlib error model ships with the package"
    m = load_error_model("dlib", rig)
    assert m is not None, "the rig's landmark vertices changed since the model was measured: rebuild it with fit-face-model"
    assert m.offset.shape == (68, 3) and m.whitening.shape == (68, 3, 3) and m.n_captures >= 20
    rng = np.random.default_rng(28)
    q, truth = synthetic_landmarks(rig, rng, station_calibration(), noise_px=0.0)
    qd = q + m.offset @ truth["R"].T
    fit = fit_face_shape(qd, rig, detector="dlib")
    assert fit.method == "calibrated" and fit.converged
    # noise-free detections at the modelled positions: exact without the prior, and the MAP
    # prior (toward 0.5) keeps the fit well under the trivial guess's error
    import copy

    flat = copy.deepcopy(m)
    flat.prior_sd, flat.held = float("inf"), []
    assert np.abs(fit_face_shape(qd, rig, error_model=flat).weights - truth["weights"]).max() < 1e-3
    rmse = np.sqrt(np.mean((fit.weights - truth["weights"]) ** 2))
    assert rmse < 0.6 * np.sqrt(np.mean((0.5 - truth["weights"]) ** 2))


def test_model_of_other_landmark_vertices_falls_back_to_eq2(rig, cal, tmp_path, monkeypatch):
    from avatarbooth.nodes.landmark_detector import error_model as em

    model = _fake_model(rig)
    model.landmark_vertices = model.landmark_vertices[::-1].copy()   # another rig's correspondence
    monkeypatch.setattr(em, "MODEL_DIR", tmp_path)
    (tmp_path / "detector_model_fake.json").write_text(__import__("json").dumps(model.to_json()))
    q, _ = synthetic_landmarks(rig, np.random.default_rng(29), cal, noise_px=0.0)
    with pytest.warns(UserWarning, match="fit-face-model"):
        fit = fit_face_shape(q, rig, detector="fake")
    assert fit.method == "eq2"


def test_reprojection_method(rig, cal):
    """The image-space fit: exact Jacobian; noise-free 2-D points give the truth."""
    rng = np.random.default_rng(30)
    q, truth = synthetic_landmarks(rig, rng, cal, noise_px=0.0)
    P2 = np.stack([c.project(q) for c in (cal.c1, cal.c2)])
    cams = [(np.asarray(c.K, float), np.asarray(c.R, float), np.asarray(c.t, float).ravel()) for c in (cal.c1, cal.c2)]
    F0 = rig.face_landmarks(np.zeros(15)).astype(float)
    B = rig.landmark_basis
    om = np.where(rig.landmark_inner, 1.0, 0.5)
    x = np.concatenate([rng.uniform(0, 1, 15), rng.normal(scale=0.05, size=3),
                        truth["t"] + rng.normal(scale=0.01, size=3)])
    f, J = reprojection_residuals(x, P2, cams, F0, B, om)
    h = 1e-7
    Jn = np.stack([(reprojection_residuals(x + h * e, P2, cams, F0, B, om, False)
                    - reprojection_residuals(x - h * e, P2, cams, F0, B, om, False)) / (2 * h) for e in np.eye(len(x))], 1)
    assert np.abs(J - Jn).max() < 1e-5 * max(1.0, np.abs(J).max())
    fit = fit_face_shape(q, rig, method="reprojection", points_2d=P2, calibration=cal)
    assert fit.method == "reprojection" and np.abs(fit.weights - truth["weights"]).max() < 1e-3
    with pytest.raises(ValueError, match="points_2d"):
        fit_face_shape(q, rig, method="reprojection")
