"""Face fitter node: the 15 face identity weights from the 3-D landmarks (paper §5.2, Eq. 2).

    E(w, R, t) = Σ_i ‖ S_i · (q_i − (R · M_i(w) + t)) ‖²,   0 ≤ w_k ≤ 1          (Eq. 2)

q_i are the triangulated landmarks (station frame, metres), M_i(w) = F0_i + Σ_k w_k (F_k − F0)_i
the rig's landmark vertices (§4.2), S_i = diag(1, 1, 1) for the inner landmarks and
diag(0.5, 0.5, 0) for the outer contour 0–16, whose triangulated depth drifts because the
detected contour slides along the chin with the viewpoint. The paper applies S_i in "the camera
coordinate system established during the setup calibration"; we apply it in the station frame,
whose z axis (toward the cameras) is the stereo pair's common viewing axis to within the toe-in
of the cameras (≈ 4°), so "x-y" there is the paper's image-plane distance.

Minimised by Levenberg–Marquardt with the exact Jacobian: ∂M_i/∂w_k is the rig's constant
``landmark_basis``, the rotation is an axis-angle vector whose exact derivative comes from
``cv2.Rodrigues``; bounds by an active set (a weight on a bound whose gradient points outward is
held) and projection of the step; stop at a relative cost decrease or step below 1e-10, or 50
iterations (the paper's Ceres settings). The rigid transform compensates head pose and the
rig/station offset; it is not an output (§5.2).

Two methods (``fit_face_shape(method=...)``):

- ``"eq2"``: Eq. 2 exactly as above, on the rig's landmark vertices — exact for landmarks that
  *are* those vertices (synthetic truth, tests; used when no detector is named).
- ``"calibrated"`` (default for detected landmarks: the landmark stage names its backend and the
  backend's measured error model is stored, :mod:`avatarbooth.nodes.landmarks.error_model`):
  each landmark is ``M_i(w) + offset_i`` (the correspondence re-established against the
  detector: where its triangulated detections sit relative to the rig's vertex, rig frame), the
  weight of each landmark is its measured 3×3 inverse covariance (instead of S_i), a Gaussian
  prior toward 0.5 of measured strength makes it MAP, and two rounds of Cauchy reweighting
  (scale :data:`ROBUST_C` σ) discount a detection that failed in one photo. ∂M/∂w is still the
  constant ``landmark_basis``; the fit takes 2–5 ms.

Measured on rendered captures (``avatarbooth synth --faces faces_london``, 18 MP, dlib): model
from seeds 21 + 31 (60 captures), held-out seed 11 (24 captures; trivial guess w = 0.5: RMSE
0.287): weights RMSE — Eq. 2 on the rig vertices 0.320; the same with the image-space
(reprojection, both views) fit 0.330; offsets only 0.246; + MAP 0.217 (the default); the
image-space fit with the offsets 0.242; a full 204×204 covariance overfits (0.08 in-sample,
0.24 held out); a per-weight "effective basis" regressed on the truth 0.211 (not adopted: the
gain is within the noise of 60 calibration captures). What limits it: the detector's error is
correlated across landmarks (the same residual magnitudes drawn independently per landmark give
RMSE 0.095) and between the two photos (96 %), so it neither averages out over landmarks nor
over views; jittering dlib's face box changes the points by 2–5 px against an error of 8–12 px.

IPD (§5.2 last paragraph), the estimates, each kept in the output:
``ipd_mm_landmarks`` the paper's, the distance between the means of the two eyes' six 3-D
landmarks; ``ipd_mm_eyeballs`` the distance between the fitted rig's eyeball centres;
``ipd_mm_landmarks_rig`` the paper's corrected by the fitted rig's own gap between eye-landmark
means and eyeball centres; ``ipd_mm_pupils`` the distance between the pupil centres found by the
MediaPipe iris model in both photos and triangulated (landmark stage), measured along the fitted
head's left-right axis; ``ipd_mm_pupils_calibrated`` the same less its mean error against the
synthetic truth measured with the error model (+1.40 mm on the 60 calibration captures).
:data:`IPD_METHOD` names the one reported as ``ipd_mm``: "pupils" (falling back to "eyeballs"
without pupils). Held-out seed 11 (24 captures), mean |error| / max against truth.json:
pupils_calibrated 0.98 / 2.2 mm, pupils 1.29 / 3.1, eyeballs (calibrated fit) 1.36 / 6.3,
landmarks 2.05 / 4.9. "pupils" is the default although "pupils_calibrated" scores better there,
because the difference is the synthesizer's, not a measurement error: truth.json's IPD is the
distance between the rig's eyeball centres, but the synth renders each iris where the face
photo had it (the photo's iris warped into the layout, ``synth.capture.eyeball_layout_px``),
0.6–0.7 mm outward of the eyeball centre on average and −1 to +3.3 mm in IPD per photo (the
photo explains 53 % of the error variance). Against the pupils the synth actually renders, the
triangulated pupils' IPD errs by +0.01 ± 0.40 mm (mean |error| 0.31 mm, 40 held-out captures);
the calibrated estimate would subtract a synthetic artefact from real subjects' IPD. (Without
rendering, from rig landmarks with 1 px noise, eyeballs: 0.09 mm.) Averaging the iris model
over 8 jittered eye crops did not help (sd 1.10 → 1.06 mm).
"""
from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from avatarbooth.runtime import Node

#: which IPD estimate becomes ``ipd_mm`` ("pupils", "eyeballs", "landmarks" or "landmarks_rig");
#: see the module docstring. "pupils" needs the triangulated pupils (landmark stage, MediaPipe
#: iris model); without them IPD_FALLBACK is used.
IPD_METHOD = "pupils"
IPD_FALLBACK = "eyeballs"
#: z weight of the inner landmarks; 1.0 is the paper's Eq. 2 (see landmark_scales)
DEPTH_WEIGHT = 1.0
IPD_METHODS = ("pupils_calibrated", "pupils", "eyeballs", "landmarks", "landmarks_rig")
RIGHT_EYE, LEFT_EYE = slice(36, 42), slice(42, 48)
#: scale (in σ of the measured per-landmark error) of the Cauchy weights of the calibrated fit
ROBUST_C = 3.0
OUTER_SCALE = (0.5, 0.5, 0.0)


@dataclass
class FaceFit:
    """Result of :func:`fit_face_shape`.

    weights (15,) in [0, 1]; rotation (3, 3) and translation (3,) map rig to station
    (q ≈ R M(w) + t); ipd_mm (the estimate named by ipd_method) and each estimate in mm; rms_mm the RMS of the weighted
    residuals S_i(q_i − R M_i − t) over the 68 points; iterations of LM; cost = E (m²).
    """

    weights: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    ipd_mm: float
    ipd_mm_landmarks: float
    ipd_mm_eyeballs: float
    ipd_mm_landmarks_rig: float
    rms_mm: float
    iterations: int
    ipd_mm_pupils: float = math.nan
    ipd_mm_pupils_calibrated: float = math.nan
    cost: float = 0.0
    converged: bool = True
    ipd_method: str = IPD_METHOD
    residuals_mm: np.ndarray | None = None
    method: str = "eq2"
    timings_ms: dict = field(default_factory=dict)


def landmark_scales(inner: np.ndarray, depth_weight: float = 1.0) -> np.ndarray:
    """(68, 3) diagonals of S_i (Eq. 2): (1, 1, 1) inner, (0.5, 0.5, 0) for the outer contour.

    ``depth_weight`` < 1 scales the z (depth) component of the inner landmarks as well — an
    option beyond the paper: with the station's vertical 0.25 m baseline at 2 m, a triangulated
    point's depth is ≈ 8× less certain than its x-y (Z/b), so 1/8 is the inverse-σ weight.
    """
    inner = np.asarray(inner, bool)
    S = np.where(inner[:, None], 1.0, np.array(OUTER_SCALE)[None, :])
    S[inner, 2] *= float(depth_weight)
    return S


def rodrigues(r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Axis-angle (3,) -> R (3, 3) and dR/dr as (3, 3, 3): dR[j] = ∂R/∂r_j (exact, OpenCV)."""
    import cv2

    R, J = cv2.Rodrigues(np.asarray(r, np.float64).reshape(3, 1))
    return R, J.reshape(3, 3, 3)  # J is 3×9: row j = ∂vec(R)/∂r_j, row-major 3×3


def eq2_residuals(x: np.ndarray, q: np.ndarray, F0: np.ndarray, B: np.ndarray, S: np.ndarray,
                  jacobian: bool = True):
    """Residuals of Eq. 2, f = vec(S ⊙ (q − (R M(w) + t))), and their exact Jacobian.

    Args:
        x: (n + 6,) parameters [w (n), r (3) axis-angle, t (3) metres].
        q: (68, 3) landmarks; F0: (68, 3) rig landmarks at w = 0; B: (n, 68, 3) landmark_basis;
        S: (68, 3) diagonals of S_i.
    Returns:
        f (204,) and, when asked, J (204, n + 6).
    """
    n = B.shape[0]
    w, r, t = x[:n], x[n:n + 3], x[n + 3:]
    M = F0 + np.tensordot(w, B, 1)
    R, dR = rodrigues(r)
    f = (S * (q - (M @ R.T + t))).ravel()
    if not jacobian:
        return f
    Jw = -(S[None] * (B @ R.T))                    # (n, 68, 3): ∂f/∂w_k = −S R B_k
    Jr = -(S[None] * np.einsum("jab,ib->jia", dR, M))  # (3, 68, 3): ∂f/∂r_j = −S (∂R/∂r_j) M
    Jt = -(S[None] * np.eye(3)[:, None, :])        # (3, 68, 3): ∂f/∂t_j = −S e_j
    J = np.concatenate([Jw, Jr, Jt]).reshape(n + 6, -1).T
    return f, J


def rigid_init(A: np.ndarray, Bp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Kabsch: R, t minimising Σ‖B_i − (R A_i + t)‖² over (N, 3) point sets."""
    ca, cb = A.mean(0), Bp.mean(0)
    U, _, Vt = np.linalg.svd((A - ca).T @ (Bp - cb))
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    R = Vt.T @ np.diag([1, 1, d]) @ U.T
    return R, cb - R @ ca


def levenberg_marquardt_bounded(fun, x0: np.ndarray, lower: np.ndarray, upper: np.ndarray,
                                tol: float = 1e-10, max_iter: int = 50) -> tuple[np.ndarray, int, float, bool]:
    """Minimise ½‖f(x)‖² with lower ≤ x ≤ upper by Levenberg–Marquardt (Marquardt's diagonal
    scaling; an active set holds a variable on its bound when the gradient pushes it outward;
    steps are projected onto the box). ``fun(x) -> (f, J)``.

    Stops when the relative cost decrease of an accepted step (Ceres' function tolerance) or the
    relative step length falls below ``tol``, the cost is ~0, or after ``max_iter`` iterations.
    Returns (x, iterations, cost, converged).
    """
    x = np.clip(np.asarray(x0, float), lower, upper)
    f, J = fun(x)
    cost = 0.5 * float(f @ f)
    lam = 1e-4
    converged = False
    it = 0
    for it in range(1, max_iter + 1):
        g = J.T @ f
        H = J.T @ J
        at_lo = (x <= lower) & (g > 0)
        at_hi = (x >= upper) & (g < 0)
        free = ~(at_lo | at_hi)
        Hf = H[np.ix_(free, free)]
        d = np.diag(Hf).copy()
        d[d <= 0] = 1e-12
        accepted = False
        while True:
            try:
                step = np.linalg.solve(Hf + lam * np.diag(d), -g[free])
            except np.linalg.LinAlgError:
                lam *= 10
                continue
            x_new = x.copy()
            x_new[free] += step
            x_new = np.clip(x_new, lower, upper)
            f_new, J_new = fun(x_new)
            cost_new = 0.5 * float(f_new @ f_new)
            if cost_new <= cost:
                accepted = True
                break
            lam *= 10
            if lam > 1e12:
                break
        if not accepted:
            converged = True  # no descent possible: a (constrained) minimum to machine precision
            break
        dx = float(np.linalg.norm(x_new - x))
        decrease = cost - cost_new
        x, f, J, cost = x_new, f_new, J_new, cost_new
        lam = max(lam / 10, 1e-12)
        if decrease <= tol * max(cost + decrease, 1e-300) or dx <= tol * (float(np.linalg.norm(x)) + tol) or cost < 1e-28:
            converged = True
            break
    return x, it, cost, converged


def ipd_from_landmarks_mm(q: np.ndarray) -> float:
    """The paper's IPD (§5.2): distance between the mean 3-D landmarks of the two eyes, mm."""
    return 1000.0 * float(np.linalg.norm(q[RIGHT_EYE].mean(0) - q[LEFT_EYE].mean(0)))


def eye_centers_of_weights(rig, w: np.ndarray) -> np.ndarray:
    """(2, 3) eyeball centres [right, left] of the rig at weights w (rig frame), blending only the
    eyeball vertices when the rig exposes them."""
    w = np.asarray(w, np.float32)
    idx = getattr(rig, "eye_vertices", None)
    if isinstance(idx, dict) and "left" in idx and "right" in idx:
        sel = np.concatenate([np.asarray(idx["right"]), np.asarray(idx["left"])])
        verts = np.array(rig.neutral, np.float32, copy=True)
        verts[sel] += np.tensordot(w, rig.face_deltas[:, sel], 1)
        return np.asarray(rig.eye_centers(verts), np.float64)
    return np.asarray(rig.eye_centers(rig.face_mesh(w)), np.float64)


def ipd_from_eyeballs_mm(rig, w: np.ndarray) -> float:
    """IPD as the distance between the fitted rig's eyeball centres, mm."""
    c = eye_centers_of_weights(rig, w)
    return 1000.0 * float(np.linalg.norm(c[0] - c[1]))


def eq2_whitened_residuals(x: np.ndarray, q: np.ndarray, F0: np.ndarray, B: np.ndarray, L: np.ndarray,
                           prior: np.ndarray | None = None, jacobian: bool = True):
    """Eq. 2 with a full 3×3 weight per landmark and a Gaussian prior (MAP):
    f = [vec(L_i (q_i − (R M_i(w) + t))), prior_k (w_k − 0.5)], and the exact Jacobian.

    Args:
        x: (n + 6,) [w, r (axis-angle), t]; q (68, 3); F0 (68, 3); B (n, 68, 3);
        L: (68, 3, 3) per-landmark weight matrices (station frame); S_i of Eq. 2 is the diagonal case.
        prior: (n,) weights of the prior rows (0 = none), or None.
    Returns:
        f (204 [+ n],) and, when asked, J.
    """
    n = B.shape[0]
    w, r, t = x[:n], x[n:n + 3], x[n + 3:]
    M = F0 + np.tensordot(w, B, 1)
    R, dR = rodrigues(r)
    f = np.einsum("iab,ib->ia", L, q - (M @ R.T + t)).ravel()
    if prior is not None:
        f = np.concatenate([f, prior * (w - 0.5)])
    if not jacobian:
        return f
    dX = np.concatenate([B @ R.T, np.einsum("jab,ib->jia", dR, M), np.broadcast_to(np.eye(3)[:, None, :], (3, len(F0), 3))])
    J = -np.einsum("iab,jib->jia", L, dX).reshape(n + 6, -1).T
    if prior is not None:
        J = np.vstack([J, np.hstack([np.diag(prior), np.zeros((n, 6))])])
    return f, J


def reprojection_residuals(x: np.ndarray, points: np.ndarray, cameras: list, F0: np.ndarray, B: np.ndarray,
                           weights: np.ndarray, jacobian: bool = True):
    """Image-space alternative to Eq. 2: f = vec(ω_i (π_k(R M_i(w) + t) − p_k,i)) over both cameras,
    and the exact Jacobian through the pinhole projection.

    Args:
        x: (n + 6,) [w, r, t]; points: (K, N, 2) undistorted detections, pixels;
        cameras: K tuples (K (3, 3), R (3, 3), t (3,)); F0 (N, 3); B (n, N, 3);
        weights: (N,) ω_i (1/σ, px⁻¹ up to a common scale).
    Returns:
        f (K·N·2,) and, when asked, J (K·N·2, n + 6).
    """
    n = B.shape[0]
    w, r, t = x[:n], x[n:n + 3], x[n + 3:]
    M = F0 + np.tensordot(w, B, 1)
    R, dR = rodrigues(r)
    X = M @ R.T + t
    if jacobian:
        dX = np.concatenate([B @ R.T, np.einsum("jab,ib->jia", dR, M), np.broadcast_to(np.eye(3)[:, None, :], (3, len(F0), 3))])
    fs, Js = [], []
    for k, (K, Rc, tc) in enumerate(cameras):
        h = (X @ Rc.T + tc) @ K.T
        uv = h[:, :2] / h[:, 2:3]
        fs.append((weights[:, None] * (uv - points[k])).ravel())
        if jacobian:
            D = (K[None, :2, :] - uv[:, :, None] * K[None, 2:3, :]) / h[:, 2, None, None] @ Rc  # (N, 2, 3): ∂uv/∂X
            Js.append((np.einsum("iab,jib->jia", D, dX) * weights[None, :, None]).reshape(n + 6, -1).T)
    f = np.concatenate(fs)
    return (f, np.vstack(Js)) if jacobian else f


def undistorted_points(camera, points: np.ndarray) -> np.ndarray:
    """(N, 2) pixel points with the camera's lens distortion removed (same K)."""
    dist = np.asarray(getattr(camera, "dist", np.zeros(5)), np.float64)
    if not np.any(dist):
        return np.asarray(points, np.float64)
    import cv2

    return cv2.undistortPoints(np.asarray(points, np.float64).reshape(-1, 1, 2), np.asarray(camera.K, np.float64),
                               dist, P=np.asarray(camera.K, np.float64)).reshape(-1, 2)


def fit_face_shape(landmarks_3d: np.ndarray, rig, *, tol: float = 1e-10, max_iter: int = 50,
                   init_weights: float = 0.5, ipd_method: str | None = None,
                   depth_weight: float | None = None, pupils_3d: np.ndarray | None = None,
                   points_2d: np.ndarray | None = None, calibration=None, detector: str | None = None,
                   error_model=None, method: str | None = None, robust_rounds: int = 2) -> FaceFit:
    """Fit the face identity weights to the 3-D landmarks (paper §5.2, Eq. 2).

    Two methods (``method``):

    - ``"eq2"``: the paper's Eq. 2 on the rig's landmark vertices with S_i (exact for landmarks
      that are the rig's vertices, e.g. synthetic truth);
    - ``"calibrated"`` (the default when the detector's measured error model is available,
      :mod:`avatarbooth.nodes.landmarks.error_model`): Eq. 2 with the correspondence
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
            the "pupils" IPD (the default when present, else "eyeballs").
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
    from avatarbooth.nodes.landmarks.error_model import SIGMA0_M, load_error_model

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
                         "`avatarbooth fit-face-model`, or use method='eq2'")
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
    ipd_pupils = math.nan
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
    method_ipd = ipd_method or IPD_METHOD
    if method_ipd not in IPD_METHODS:
        raise ValueError(f"ipd_method must be one of {', '.join(IPD_METHODS)}, got {method_ipd!r}")
    if method_ipd == "pupils_calibrated" and method_ipd not in estimates:
        method_ipd = "pupils"
    if method_ipd == "pupils" and "pupils" not in estimates:
        method_ipd = IPD_FALLBACK
    t_end = time.perf_counter()
    return FaceFit(
        weights=w, rotation=R, translation=t,
        ipd_mm=estimates[method_ipd], ipd_mm_landmarks=ipd_lm, ipd_mm_eyeballs=ipd_eye, ipd_mm_landmarks_rig=ipd_lm_rig,
        ipd_mm_pupils=ipd_pupils, ipd_mm_pupils_calibrated=estimates.get("pupils_calibrated", math.nan),
        rms_mm=float(np.sqrt(np.mean(res_mm ** 2))), iterations=int(iters), cost=float(cost), converged=converged,
        ipd_method=method_ipd, residuals_mm=res_mm, method=method,
        timings_ms={"fit_ms": round(1000 * (t_fit - t0), 3), "total_ms": round(1000 * (t_end - t0), 3)},
    )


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


def load_rig_or_none():
    """The template rig, or None when avatarbooth.rig is not installed in this checkout."""
    try:
        from avatarbooth.rig import load_rig
    except ImportError:
        return None
    return load_rig()


# ----------------------------------------------------------------------------- node

def face_shape_message(fit: FaceFit, rig):
    from avatarbooth.messages import FaceShape

    return FaceShape(
        weights={name: float(v) for name, v in zip(rig.face_names, fit.weights)},
        rotation=np.asarray(fit.rotation, np.float64), translation=np.asarray(fit.translation, np.float64),
        ipd_mm=float(fit.ipd_mm), ipd_mm_landmarks=float(fit.ipd_mm_landmarks), ipd_mm_eyeballs=float(fit.ipd_mm_eyeballs),
        rms_mm=float(fit.rms_mm), iterations=int(fit.iterations), timings_ms=dict(fit.timings_ms),
        ipd_method=str(fit.ipd_method), ipd_mm_pupils=float(fit.ipd_mm_pupils),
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


class FaceFitter(Node):
    """FaceLandmarks -> FaceShape. Parameters: ``tolerance`` (1e-10), ``max_iterations`` (50),
    ``ipd_method`` (pupils|eyeballs|landmarks|landmarks_rig), ``depth_weight`` (z weight of the inner
    landmarks), ``max_rms_mm`` (QA advice above it; default 25)."""

    name = "face_fitter"
    inputs = ["FaceLandmarks"]
    outputs = ["FaceShape"]

    def setup(self):
        from avatarbooth.rig import load_rig

        self.rig = load_rig()

    def process(self, inputs, ctx):
        from avatarbooth.runtime import StageFailure

        lm = inputs["FaceLandmarks"]
        q = np.asarray(lm.landmarks_3d, np.float64)
        if not np.all(np.isfinite(q)):
            raise StageFailure("the 3-D landmarks hold NaN/inf (triangulation failed) — check the calibration and capture again")
        pupils = (lm.faces or {}).get("pupils") or {}
        # the error model of the detector that found these landmarks (none named: the paper's Eq. 2)
        detector = self.params.get("detector") or (getattr(lm, "timings_ms", None) or {}).get("backend")
        fit = fit_face_shape(q, self.rig, tol=float(self.params.get("tolerance", 1e-10)),
                             max_iter=int(self.params.get("max_iterations", 50)),
                             ipd_method=self.params.get("ipd_method"), depth_weight=self.params.get("depth_weight"),
                             pupils_3d=pupils.get("points_3d"), detector=detector, method=self.params.get("method"))
        ctx.log(f"IPD {fit.ipd_mm:.1f} mm ({fit.ipd_method}), face fit {fit.method}", ipd_mm_pupils=fit.ipd_mm_pupils,
                ipd_mm_eyeballs=fit.ipd_mm_eyeballs, ipd_mm_landmarks=fit.ipd_mm_landmarks)
        msg = face_shape_message(fit, self.rig)
        msg.qa = [fit_quality_check(fit.rms_mm, float(self.params.get("max_rms_mm", 25.0)))]
        return [msg]


# ----------------------------------------------------------------------------- command

def fit_capture(folder, backend: str | None = None, limits: dict | None = None, rig=None, **fit_opts) -> dict:
    """Landmarks + face fit of one capture folder: the fit-face report, plus its errors against
    truth.json when the folder has one (synthetic captures)."""
    from avatarbooth.nodes.landmark_detector import detect_stereo_landmarks
    from avatarbooth.recording import read_capture

    cap = read_capture(folder)
    rig = rig or load_rig_or_none()
    if rig is None:
        raise RuntimeError("the template rig (avatarbooth.rig) is not installed; build it with `avatarbooth rig build`")
    t0 = time.perf_counter()
    lm = detect_stereo_landmarks(cap.c1_jpeg, cap.c2_jpeg, cap.calibration, backend, limits,
                                 names=(f"{cap.folder}/c1.jpg", f"{cap.folder}/c2.jpg"))
    t1 = time.perf_counter()
    fit = fit_face_shape(lm.landmarks_3d, rig, pupils_3d=lm.pupils_3d, detector=lm.backend, points_2d=lm.points_2d,
                         calibration=cap.calibration, **fit_opts)
    t2 = time.perf_counter()
    out = {
        "capture": str(cap.folder), "capture_id": cap.capture_id, "best_camera": lm.best_camera,
        "weights": {k: round(float(v), 5) for k, v in zip(rig.face_names, fit.weights)},
        "rotation": np.round(fit.rotation, 6).tolist(), "translation": np.round(fit.translation, 6).tolist(),
        "ipd_mm": round(fit.ipd_mm, 3), "ipd_method": fit.ipd_method,
        "ipd_mm_landmarks": round(fit.ipd_mm_landmarks, 3), "ipd_mm_eyeballs": round(fit.ipd_mm_eyeballs, 3),
        "ipd_mm_landmarks_rig": round(fit.ipd_mm_landmarks_rig, 3),
        "ipd_mm_pupils": None if math.isnan(fit.ipd_mm_pupils) else round(fit.ipd_mm_pupils, 3),
        "ipd_mm_pupils_calibrated": None if math.isnan(fit.ipd_mm_pupils_calibrated) else round(fit.ipd_mm_pupils_calibrated, 3),
        "method": fit.method,
        "pupils": lm.pupils_dict(),
        "rms_mm": round(fit.rms_mm, 4), "iterations": fit.iterations,
        "reprojection_px": np.round(lm.reprojection_px, 3).tolist(),
        "reprojection_px_median": round(float(np.median(lm.reprojection_px)), 3),
        "qa": lm.qa, "view_angles_deg": lm.view_angles_deg, "head_pose_deg": lm.head_pose_deg, "backend": lm.backend,
        "timings_ms": {"landmarks": lm.timings_ms, "landmarks_ms": round(1000 * (t1 - t0), 2),
                       "face_fit_ms": round(1000 * (t2 - t1), 3)},
    }
    truth = cap.truth or {}
    if truth:
        tr: dict = {}
        made_with = (truth.get("extras") or {}).get("rig_version")
        if made_with is not None:
            tr["rig_version_match"] = made_with == getattr(rig, "version", None)
            if not tr["rig_version_match"]:
                print(f"fit-face: {cap.folder} was made with rig {made_with}, this rig is {getattr(rig, 'version', '?')}: "
                      "its weight truth does not apply (run `avatarbooth synth` again)", file=sys.stderr)
        if truth.get("ipd_mm") is not None:
            tr["ipd_mm"] = truth["ipd_mm"]
            tr["ipd_error_mm"] = {"landmarks": round(fit.ipd_mm_landmarks - truth["ipd_mm"], 3),
                                  "eyeballs": round(fit.ipd_mm_eyeballs - truth["ipd_mm"], 3),
                                  "landmarks_rig": round(fit.ipd_mm_landmarks_rig - truth["ipd_mm"], 3)}
            if not math.isnan(fit.ipd_mm_pupils):
                tr["ipd_error_mm"]["pupils"] = round(fit.ipd_mm_pupils - truth["ipd_mm"], 3)
            if not math.isnan(fit.ipd_mm_pupils_calibrated):
                tr["ipd_error_mm"]["pupils_calibrated"] = round(fit.ipd_mm_pupils_calibrated - truth["ipd_mm"], 3)
        tw = truth.get("face_weights") or {}
        if tw and all(k in tw for k in rig.face_names):
            tv = np.array([tw[k] for k in rig.face_names])
            tr["weights_rmse"] = round(float(np.sqrt(np.mean((fit.weights - tv) ** 2))), 4)
        if truth.get("landmarks_3d") is not None:
            tq = np.asarray(truth["landmarks_3d"], float)
            if tq.shape == (68, 3):
                tr["landmarks_3d_error_mm"] = round(1000 * float(np.mean(np.linalg.norm(lm.landmarks_3d - tq, axis=1))), 3)
                # the avatar's landmark vertices (fitted rig, posed by the fit) against the truth
                fitted = np.asarray(rig.face_landmarks(fit.weights), float) @ fit.rotation.T + fit.translation
                tr["fitted_landmarks_3d_error_mm"] = round(1000 * float(np.mean(np.linalg.norm(fitted - tq, axis=1))), 3)
                tr["landmarks_3d_offset_mm"] = np.round(1000 * (lm.landmarks_3d - tq), 1).tolist()
                # the detector's own accuracy, against the truth landmarks projected into each camera
                cams = (cap.calibration.c1, cap.calibration.c2)
                nmes = []
                for k, cam in enumerate(cams):
                    tp = cam.project(tq)
                    nmes.append(float(np.mean(np.linalg.norm(lm.points_2d[k] - tp, axis=1)) / np.linalg.norm(tp[36] - tp[45])))
                tr["nme_2d"] = {"c1": round(nmes[0], 4), "c2": round(nmes[1], 4)}
        out["truth"] = tr
    return out


def summarise_truth(rows: list[dict]) -> dict:
    """Mean errors over captures with truth: IPD per estimate, weights RMSE, 3-D landmark error."""
    rows = [r for r in rows if r.get("truth")]
    if not rows:
        return {}
    out: dict = {"n": len(rows)}
    ipd = [r["truth"]["ipd_error_mm"] for r in rows if "ipd_error_mm" in r["truth"]]
    if ipd:
        keys = sorted(set().union(*ipd))
        out["ipd_mean_abs_error_mm"] = {k: round(float(np.mean([abs(e[k]) for e in ipd if k in e])), 3) for k in keys}
        out["ipd_mean_error_mm"] = {k: round(float(np.mean([e[k] for e in ipd if k in e])), 3) for k in keys}
        out["ipd_n"] = {k: sum(k in e for e in ipd) for k in keys}
        out["ipd_best_method"] = min(out["ipd_mean_abs_error_mm"], key=out["ipd_mean_abs_error_mm"].get)
    for key in ("weights_rmse", "landmarks_3d_error_mm", "fitted_landmarks_3d_error_mm"):
        vals = [r["truth"][key] for r in rows if key in r["truth"]]
        if vals:
            out[f"mean_{key}"] = round(float(np.mean(vals)), 4)
    offs = [r["truth"]["landmarks_3d_offset_mm"] for r in rows if "landmarks_3d_offset_mm" in r["truth"]]
    if offs:
        # per landmark: the mean offset of the triangulated detections from the truth landmarks
        # (station frame, mm) — a consistent offset says the rig's landmark vertex and the
        # detector's convention disagree there (a correspondence to revisit, §5.2)
        m = np.mean(np.array(offs), axis=0)
        out["landmark_bias_mm"] = np.round(m, 1).tolist()
        groups = {"jaw": slice(0, 17), "brows": slice(17, 27), "nose": slice(27, 36), "eyes": slice(36, 48),
                  "mouth": slice(48, 68)}
        out["landmark_bias_mm_by_group"] = {g: np.round(m[sl].mean(0), 1).tolist() for g, sl in groups.items()}
        out["landmark_bias_worst"] = [int(i) for i in np.argsort(-np.linalg.norm(m[:, :2], axis=1))[:8]]
    return out


def cmd_fit_face(args) -> int:
    from avatarbooth.nodes.landmarks.backends import LandmarkError
    from avatarbooth.recording import RecordingError, list_captures

    folders = list_captures(args.capture_dir)
    if not folders:
        print(f"avatarbooth fit-face: {args.capture_dir}: no capture folder (capture.json) here", file=sys.stderr)
        return 1
    opts = {}
    if args.depth_weight is not None:
        opts["depth_weight"] = args.depth_weight
    if args.ipd_method:
        opts["ipd_method"] = args.ipd_method
    if args.method:
        opts["method"] = args.method
    rows, failed = [], 0
    for folder in folders:
        try:
            rows.append(fit_capture(folder, args.backend, **opts))
        except (LandmarkError, RecordingError, RuntimeError, ValueError) as exc:
            failed += 1
            if len(folders) == 1:
                print(f"avatarbooth fit-face: {exc}", file=sys.stderr)
                return 1
            rows.append({"capture": str(folder), "error": str(exc)})
    ok = [r for r in rows if "error" not in r]
    if len(folders) == 1:
        result = rows[0]
    else:
        result = {"captures": rows, "failed": failed, "summary": summarise_truth(ok)}
    if args.json:
        print(json.dumps(result))
        return 0
    for out in rows:
        if "error" in out:
            print(f"{out['capture']}: FAILED {out['error']}")
            continue
        print(f"{out['capture']}: best camera {out['best_camera']}, IPD {out['ipd_mm']:.1f} mm ({out['ipd_method']}; "
              f"pupils {out['ipd_mm_pupils']}, landmarks {out['ipd_mm_landmarks']:.1f}, eyeballs {out['ipd_mm_eyeballs']:.1f}, "
              f"landmarks_rig {out['ipd_mm_landmarks_rig']:.1f}), RMS {out['rms_mm']:.2f} mm, {out['iterations']} iterations")
        if len(folders) == 1:
            for k, v in out["weights"].items():
                print(f"  {k:24s} {v:.3f}")
        for item in out["qa"]:
            if not item["ok"]:
                print(f"  QA {item['check']}: {item['advice']}")
        if "truth" in out:
            print(f"  truth: {out['truth']}")
    if len(folders) > 1:
        print(f"summary: {result['summary']}")
    return 0


def cmd_fit_face_model(args) -> int:
    """``avatarbooth fit-face-model DIR... --out FILE``: measure the detector error model
    (nodes/landmarks/error_model.py) on synthetic captures with truth.json."""
    from avatarbooth.nodes.landmark_detector import detect_stereo_landmarks
    from avatarbooth.nodes.landmarks.backends import LandmarkError
    from avatarbooth.nodes.landmarks.error_model import build_error_model, model_path
    from avatarbooth.recording import RecordingError, list_captures, read_capture

    rig = load_rig_or_none()
    if rig is None:
        print("avatarbooth fit-face-model: the template rig is not installed; `avatarbooth rig build`", file=sys.stderr)
        return 1
    samples, skipped = [], []
    for root in args.capture_dirs:
        if not Path(root).is_dir():
            print(f"avatarbooth fit-face-model: {root}: no such folder (pass folders of synthetic captures)", file=sys.stderr)
            return 1
        for folder in list_captures(root):
            try:
                cap = read_capture(folder)
                t = cap.truth or {}
                if not t.get("face_weights") or t.get("landmarks_3d") is None:
                    skipped.append(f"{folder}: no truth.json face weights/landmarks")
                    continue
                if (t.get("extras") or {}).get("rig_version") not in (None, rig.version):
                    print(f"fit-face-model: {folder} was made with rig {t['extras']['rig_version']}, this rig is "
                          f"{rig.version} (used anyway: only the landmark vertices must match)", file=sys.stderr)
                lm = detect_stereo_landmarks(cap.c1_jpeg, cap.c2_jpeg, cap.calibration, args.backend)
            except (LandmarkError, RecordingError) as exc:
                skipped.append(f"{folder}: {exc}")
                continue
            samples.append({"q": lm.landmarks_3d, "truth_landmarks": np.asarray(t["landmarks_3d"], float),
                            "truth_weights": np.array([t["face_weights"][n] for n in rig.face_names], float),
                            "pupils_3d": lm.pupils_3d, "ipd_mm": float(t["ipd_mm"])})
    if len(samples) < 10:
        print(f"avatarbooth fit-face-model: {len(samples)} usable captures (need ≥ 10; e.g. `avatarbooth synth "
              f"--count 40 --faces ../shared/data/faces_london`); skipped: {skipped[:3]}", file=sys.stderr)
        return 1
    model, report = build_error_model(samples, rig, args.backend,
                                      provenance={"captures": [str(c) for c in args.capture_dirs], "rig_version": rig.version,
                                                  "made_by": "avatarbooth fit-face-model"})
    out = Path(args.out) if args.out else model_path(args.backend)
    out.write_text(json.dumps(model.to_json()) + "\n")
    report.update({"out": str(out), "skipped": skipped, "held": model.held, "prior_sd": model.prior_sd,
                   "ipd_pupils_bias_mm": model.ipd_pupils_bias_mm})
    print(json.dumps(report) if args.json else "\n".join(f"{k}: {v}" for k, v in report.items()))
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("fit-face-model", help="measure the landmark detector's error model for the face fit "
                              "on synthetic captures with truth (re-established correspondence, weights, prior)")
    p.add_argument("capture_dirs", nargs="+", metavar="CAPTURE_DIR")
    p.add_argument("--backend", choices=("dlib", "mediapipe"), default="dlib")
    p.add_argument("--out", default=None, help="JSON file (default: nodes/landmarks/detector_model_<backend>.json)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_fit_face_model)

    p = subparsers.add_parser("fit-face", help="landmarks + face shape fit of a capture folder (or a folder of them; paper §5.2)")
    p.add_argument("capture_dir", metavar="CAPTURE_DIR")
    p.add_argument("--backend", choices=("dlib", "mediapipe"), default=None)
    p.add_argument("--depth-weight", type=float, default=None,
                   help=f"z weight of the inner landmarks (default {DEPTH_WEIGHT}; 1 = the paper's Eq. 2)")
    p.add_argument("--method", choices=("eq2", "calibrated", "reprojection"), default=None,
                   help="face fit: the paper's Eq. 2, or calibrated by the detector's measured error model (default when stored)")
    p.add_argument("--ipd-method", choices=IPD_METHODS, default=None,
                   help=f"which IPD estimate is ipd_mm (default {IPD_METHOD})")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_fit_face)
