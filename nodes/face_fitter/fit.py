"""The face fit as the stage runs it: :func:`fit_face_shape` (Eq. 2, or the calibrated MAP fit
with the detector's measured error model), the FaceShape message and its QA (paper §5.2).
"""
from __future__ import annotations

import math
import time
import numpy as np
from .eq2 import DEPTH_WEIGHT, FaceFit, IPD_FALLBACK, IPD_METHOD, IPD_METHODS, ROBUST_C, eq2_residuals, eq2_whitened_residuals, landmark_scales, levenberg_marquardt_bounded, reprojection_residuals, rigid_init, rodrigues, undistorted_points
from .ipd import far_pd_mm, far_pd_uncertainty_mm, fixation_point, ipd_from_eyeballs_mm, ipd_from_landmarks_mm


def fit_face_shape(landmarks_3d: np.ndarray, rig, *, tol: float = 1e-10, max_iter: int = 50,
                   init_weights: float = 0.5, ipd_method: str | None = None,
                   depth_weight: float | None = None, pupils_3d: np.ndarray | None = None,
                   points_2d: np.ndarray | None = None, calibration=None, detector: str | None = None,
                   error_model=None, method: str | None = None, robust_rounds: int = 2,
                   fixation: np.ndarray | None = None) -> FaceFit:
    """Fit the face identity weights to the 3-D landmarks (paper §5.2, Eq. 2).

    Two methods (``method``):

    - ``"eq2"``: the paper's Eq. 2 on the rig's landmark vertices with S_i (exact for landmarks
      that are the rig's vertices, e.g. synthetic truth);
    - ``"calibrated"`` (the default when the detector's measured error model is available,
      :mod:`avatarbooth.nodes.landmark_detector.error_model`): Eq. 2 with the correspondence
      re-established against the detector (each landmark ``M_i(w) + offset_i``), the measured
      per-landmark 3×3 covariance as weights instead of S_i, a Gaussian prior toward 0.5 of the
      measured strength (MAP), and the weights the detector cannot recover held at 0.5.

    Args:
        landmarks_3d: (68, 3) q_i, station metres.
        rig: the template rig (``landmark_basis``, ``face_landmarks``, ``landmark_inner``,
            ``eye_centers`` ...; CONTRACTS.md).
        tol, max_iter: stopping rule (paper: 1e-10, 50).
        init_weights: starting value of every weight.
        ipd_method: which estimate is ``ipd_mm``: "pupils", "eyeballs", "landmarks" (the
            paper's) or "landmarks_rig" (default :data:`IPD_METHOD`).
        depth_weight: z weight of the inner landmarks in "eq2" (default :data:`DEPTH_WEIGHT`; 1 = Eq. 2).
        pupils_3d: (2, 3) triangulated pupil centres when the landmark stage found them; gives
            the "pupils" IPD and, with the fixation point, the "far_pd" (the default when
            present, else "eyeballs").
        fixation: (3,) the point the subject fixated, station metres (default: between the
            DSLRs of ``calibration``, :func:`.ipd.fixation_point`); the far PD undoes the
            eyes' vergence toward it (:func:`.ipd.far_pd_mm`).
        points_2d, calibration: (2, 68, 2) detections in c1, c2 and the station calibration:
            needed by ``method="reprojection"`` only (measured worse, see the module docstring).
        detector: the backend that found the landmarks ("dlib", "mediapipe"): selects its
            stored error model. None (synthetic truth, tests) = no model.
        error_model: an :class:`ErrorModel` to use instead of the stored one.
        method: "eq2", "calibrated" (default when a model is available), or "reprojection": the
            rig fitted to the 2-D detections of both photos (reprojection error, exact Jacobian
            through the projection; the model's offsets when available; jaw weight 0.5) —
            measured for comparison, not a default.
        robust_rounds: "calibrated" only: refits with Cauchy weights (scale :data:`ROBUST_C` σ)
            on each landmark's Mahalanobis residual (0 = plain least squares).
    Returns:
        FaceFit.
    """
    from avatarbooth.nodes.landmark_detector.error_model import SIGMA0_M, load_error_model

    t0 = time.perf_counter()
    q = np.asarray(landmarks_3d, np.float64)
    if q.shape != (68, 3) or not np.all(np.isfinite(q)):
        raise ValueError(f"landmarks_3d must be 68 finite 3-D points, got shape {q.shape}")
    model = error_model if error_model is not None else load_error_model(detector, rig)
    method = method or ("calibrated" if model is not None else "eq2")
    if method not in ("eq2", "calibrated", "reprojection"):
        raise ValueError(f"method must be eq2, calibrated or reprojection, got {method!r}")
    if method == "reprojection" and (points_2d is None or calibration is None):
        raise ValueError("method='reprojection' needs points_2d (2, 68, 2) and the calibration")
    if method == "calibrated" and model is None:
        raise ValueError(f"no detector error model for {detector!r} and this rig: build one with "
                         "`avatarbooth stage fit-face-model`, or use method='eq2'")
    B = np.asarray(rig.landmark_basis, np.float64)
    n = B.shape[0]
    F0 = np.asarray(rig.face_landmarks(np.zeros(n)), np.float64)
    inner = np.asarray(getattr(rig, "landmark_inner", np.arange(68) >= 17), bool)
    S = landmark_scales(inner, DEPTH_WEIGHT if depth_weight is None else depth_weight)
    F0m = F0 + model.offset if (method != "eq2" and model is not None) else F0
    w0 = np.full(n, float(init_weights))
    lower = np.concatenate([np.zeros(n), np.full(6, -np.inf)])
    upper = np.concatenate([np.ones(n), np.full(6, np.inf)])
    M0 = F0m + np.tensordot(w0, B, 1)
    R0, t_init = rigid_init(M0[inner], q[inner])
    import cv2

    r0 = cv2.Rodrigues(R0)[0].ravel()
    x0 = np.concatenate([w0, r0, t_init])
    if method == "calibrated":
        # the model's weights are in the rig frame: L_i R0ᵀ applies them to station-frame
        # residuals (R0: the initial head pose; the fit moves it by a degree or less)
        L = model.whitening @ R0.T
        prior = np.zeros(n) if not math.isfinite(model.prior_sd) else np.full(n, SIGMA0_M / model.prior_sd)
        held = [rig.face_names.index(h) for h in model.held if h in list(rig.face_names)]
        lower[held] = upper[held] = 0.5
        x0 = np.clip(x0, lower, upper)
        fun = lambda x: eq2_whitened_residuals(x, q, F0m, B, L, prior)  # noqa: E731
    elif method == "reprojection":
        from avatarbooth.cameras import Calibration

        calib = calibration if isinstance(calibration, Calibration) else Calibration.from_dict(calibration)
        cams_o = (calib.c1, calib.c2)
        P2 = np.stack([undistorted_points(c, np.asarray(points_2d, np.float64)[k]) for k, c in enumerate(cams_o)])
        cams = [(np.asarray(c.K, np.float64), np.asarray(c.R, np.float64), np.asarray(c.t, np.float64).ravel()) for c in cams_o]
        omega = np.where(inner, 1.0, 0.5)
        fun = lambda x: reprojection_residuals(x, P2, cams, F0m, B, omega)  # noqa: E731
    else:
        fun = lambda x: eq2_residuals(x, q, F0, B, S)  # noqa: E731
    if method == "calibrated" and robust_rounds:
        # iteratively reweighted: Cauchy weights on each landmark's Mahalanobis residual, so a
        # detection failure in one photo (the mouth 100 px off: ≈10 cm, 15σ in depth) does not
        # pull the shape; the first weights come from the rigid start at w = 0.5
        x, iters = x0, 0
        for _ in range(int(robust_rounds) + 1):
            z = np.linalg.norm(eq2_whitened_residuals(x, q, F0m, B, L, None, jacobian=False).reshape(68, 3), axis=1) / SIGMA0_M
            Lw = L * np.sqrt(1.0 / (1.0 + (z / ROBUST_C) ** 2))[:, None, None]
            x, it2, cost, converged = levenberg_marquardt_bounded(
                lambda x: eq2_whitened_residuals(x, q, F0m, B, Lw, prior), x, lower, upper, tol=tol, max_iter=max_iter)
            iters += it2
    else:
        x, iters, cost, converged = levenberg_marquardt_bounded(fun, x0, lower, upper, tol=tol, max_iter=max_iter)
    t_fit = time.perf_counter()
    w = x[:n]
    R = rodrigues(x[n:n + 3])[0]
    t = x[n + 3:]
    f = eq2_residuals(x, q, F0m, B, S, jacobian=False).reshape(68, 3)
    res_mm = 1000.0 * np.linalg.norm(f, axis=1)
    ipd_lm = ipd_from_landmarks_mm(q)
    ipd_eye = ipd_from_eyeballs_mm(rig, w)
    # the paper's estimate, corrected by the fitted rig's own gap between eye-landmark means and pupils
    ipd_lm_rig = ipd_lm - (ipd_from_landmarks_mm(F0m + np.tensordot(w, B, 1)) - ipd_eye)
    estimates = {"eyeballs": ipd_eye, "landmarks": ipd_lm, "landmarks_rig": ipd_lm_rig}
    ipd_pupils = ipd_sigma = math.nan
    if pupils_3d is not None:
        pq = np.asarray(pupils_3d, np.float64).reshape(2, 3)
        if np.all(np.isfinite(pq)):
            # along the fitted head's left-right axis (the rig's +x in the station frame): pupils
            # looking ahead differ along it only, and triangulation noise in depth (≈8× the
            # lateral noise with the vertical baseline) does not inflate the distance
            ipd_pupils = estimates["pupils"] = 1000.0 * abs(float((pq[1] - pq[0]) @ R[:, 0]))
            if model is not None:
                # less the pupil IPD's mean error measured with the model (error_model.py)
                estimates["pupils_calibrated"] = ipd_pupils - float(model.ipd_pupils_bias_mm)
            if fixation is None and calibration is not None:
                fixation = fixation_point(calibration)
            if fixation is not None:
                estimates["far_pd"] = far_pd_mm(pq, fixation, R[:, 0])
            if calibration is not None:
                from avatarbooth.cameras import Calibration

                cal = calibration if isinstance(calibration, Calibration) else Calibration.from_dict(calibration)
                ipd_sigma = far_pd_uncertainty_mm(pq, (cal.c1, cal.c2), fixation)
    method_ipd = ipd_method or IPD_METHOD
    if method_ipd not in IPD_METHODS:
        raise ValueError(f"ipd_method must be one of {', '.join(IPD_METHODS)}, got {method_ipd!r}")
    if method_ipd == "pupils_calibrated" and method_ipd not in estimates:
        method_ipd = "pupils"
    if method_ipd == "far_pd" and "far_pd" not in estimates:
        method_ipd = "pupils"
    if method_ipd == "pupils" and "pupils" not in estimates:
        method_ipd = IPD_FALLBACK
    offsets = frontal_landmark_offsets(q, F0m + np.tensordot(w, B, 1), R, t)
    t_end = time.perf_counter()
    return FaceFit(
        weights=w, rotation=R, translation=t,
        ipd_mm=estimates[method_ipd], ipd_mm_landmarks=ipd_lm, ipd_mm_eyeballs=ipd_eye, ipd_mm_landmarks_rig=ipd_lm_rig,
        ipd_mm_pupils=ipd_pupils, ipd_mm_pupils_calibrated=estimates.get("pupils_calibrated", math.nan),
        ipd_mm_far_pd=estimates.get("far_pd", math.nan),
        ipd_uncertainty_mm=ipd_sigma if method_ipd in ("far_pd", "pupils", "pupils_calibrated") else math.nan,
        rms_mm=float(np.sqrt(np.mean(res_mm ** 2))), iterations=int(iters), cost=float(cost), converged=converged,
        ipd_method=method_ipd, residuals_mm=res_mm, method=method,
        timings_ms={"fit_ms": round(1000 * (t_fit - t0), 3), "total_ms": round(1000 * (t_end - t0), 3)},
        landmark_offsets=offsets,
    )


#: the largest frontal landmark offset an avatar takes beyond its weights (a detection gone wrong
#: must not pull the face out of shape). 8 mm, not 5: on 8 London captures the brows' offsets were
#: clipped (a third of the 68 on some faces), and the render's shape NME fell 0.0716 -> 0.0699
MAX_LANDMARK_OFFSET_M = 0.008


def frontal_landmark_offsets(q: np.ndarray, model: np.ndarray, R: np.ndarray, t: np.ndarray,
                             max_m: float = MAX_LANDMARK_OFFSET_M) -> np.ndarray:
    """(68, 2) metres: the measured landmarks ``q`` (68, 3, station) brought into the rig frame
    (Rᵀ(q − t)) less the fitted model's landmarks ``model`` (68, 3, rig frame), across the face
    (x, y) only — the face width, jaw line and feature placement the 15 weights could not reach
    (§4.2's shapes are few). Each offset is clipped to ``max_m``; the depth, noisiest in the
    stereo triangulation, is left to the weights."""
    local = (np.asarray(q, np.float64) - np.asarray(t, np.float64)) @ np.asarray(R, np.float64)
    r = (local - np.asarray(model, np.float64))[:, :2]
    n = np.linalg.norm(r, axis=1, keepdims=True)
    return r * np.minimum(1.0, max_m / np.maximum(n, 1e-12))


def fit_with_scipy(landmarks_3d: np.ndarray, rig, init_weights: float = 0.5):
    """The same problem by scipy.optimize.least_squares(method='trf', jac=exact) — a reference
    for tests and the benchmark. Returns (weights, R, t, cost, nfev)."""
    import cv2
    from scipy.optimize import least_squares

    q = np.asarray(landmarks_3d, np.float64)
    B = np.asarray(rig.landmark_basis, np.float64)
    n = B.shape[0]
    F0 = np.asarray(rig.face_landmarks(np.zeros(n)), np.float64)
    inner = np.asarray(getattr(rig, "landmark_inner", np.arange(68) >= 17), bool)
    S = landmark_scales(inner)
    w0 = np.full(n, init_weights)
    R0, t0 = rigid_init((F0 + np.tensordot(w0, B, 1))[inner], q[inner])
    x0 = np.concatenate([w0, cv2.Rodrigues(R0)[0].ravel(), t0])
    lo = np.concatenate([np.zeros(n), np.full(6, -np.inf)])
    hi = np.concatenate([np.ones(n), np.full(6, np.inf)])
    res = least_squares(lambda x: eq2_residuals(x, q, F0, B, S, False), x0,
                        jac=lambda x: eq2_residuals(x, q, F0, B, S)[1], bounds=(lo, hi), method="trf",
                        ftol=1e-10, xtol=1e-10, gtol=1e-10, max_nfev=200)
    return res.x[:n], rodrigues(res.x[n:n + 3])[0], res.x[n + 3:], float(res.cost), int(res.nfev)




def face_shape_message(fit: FaceFit, rig):
    from avatarbooth.messages import FaceShape

    return FaceShape(
        weights={name: float(v) for name, v in zip(rig.face_names, fit.weights)},
        rotation=np.asarray(fit.rotation, np.float64), translation=np.asarray(fit.translation, np.float64),
        ipd_mm=float(fit.ipd_mm), ipd_mm_landmarks=float(fit.ipd_mm_landmarks), ipd_mm_eyeballs=float(fit.ipd_mm_eyeballs),
        rms_mm=float(fit.rms_mm), iterations=int(fit.iterations), timings_ms=dict(fit.timings_ms),
        ipd_method=str(fit.ipd_method), ipd_mm_pupils=float(fit.ipd_mm_pupils),
        ipd_uncertainty_mm=float(fit.ipd_uncertainty_mm),
        landmark_offsets=[] if fit.landmark_offsets is None else np.round(fit.landmark_offsets, 6).tolist(),
    )


def fit_quality_check(rms_mm: float, limit_mm: float) -> dict:
    """QA advice on the residual of Eq. 2 (paper §5.2): ``{check, ok, value, limit, advice}``.

    A large RMS (mm) means the detected landmarks and the rig disagree — a landmark detection
    gone wrong in one photo, a non-neutral expression, or a calibration that is off. It is
    advice, not a failure: only no face, a large second face and no subject fail a capture
    (DESIGN, QA); the avatar is still made and the operator decides on a retake.
    """
    ok = bool(np.isfinite(rms_mm) and rms_mm <= limit_mm)
    advice = "" if ok else (f"the face shape fits the landmarks poorly (RMS {rms_mm:.1f} mm > {limit_mm:.0f} mm): "
                            "check the landmark preview; if points are off the face, capture again")
    return {"check": "face_fit_rms_mm", "ok": ok, "value": round(float(rms_mm), 2), "limit": float(limit_mm),
            "advice": advice}


