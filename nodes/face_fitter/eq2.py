"""Eq. 2 of paper §5.2 and its minimiser.

    E(w, R, t) = Σ_i ‖ S_i · (q_i − (R · M_i(w) + t)) ‖²,   0 ≤ w_k ≤ 1          (Eq. 2)

q_i are the triangulated landmarks (station frame, metres), M_i(w) = F0_i + Σ_k w_k (F_k − F0)_i
the rig's landmark vertices (§4.2), S_i = diag(1, 1, 1) for the inner landmarks and
diag(0.5, 0.5, 0) for the outer contour 0–16. The paper applies S_i in the cameras' frame; we
apply it in the station frame, whose z axis is the stereo pair's common viewing axis to within
the toe-in (≈ 4°). Levenberg–Marquardt with the exact Jacobian (∂M_i/∂w_k is the rig's constant
``landmark_basis``; the rotation's derivative comes from ``cv2.Rodrigues``), bounds by an active
set, stop at a relative decrease or step below 1e-10 or 50 iterations (the paper's Ceres
settings). Design notes and measurements: docs/FACE_FIT.md.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
import numpy as np


#: which IPD estimate becomes ``ipd_mm`` ("far_pd", "pupils", "eyeballs", "landmarks" or
#: "landmarks_rig"); docs/FACE_FIT.md. "far_pd" (the headset's IPD: the triangulated pupils with
#: the eyes' vergence toward the cameras undone, ipd.far_pd_mm) needs the triangulated pupils
#: (landmark stage, MediaPipe iris model) and the fixation point (from the calibration); without
#: the point it is "pupils", without pupils IPD_FALLBACK.
IPD_METHOD = "far_pd"
IPD_FALLBACK = "eyeballs"
#: z weight of the inner landmarks; 1.0 is the paper's Eq. 2 (see landmark_scales)
DEPTH_WEIGHT = 1.0
IPD_METHODS = ("far_pd", "pupils_calibrated", "pupils", "eyeballs", "landmarks", "landmarks_rig")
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
    ipd_mm_far_pd: float = math.nan
    #: one standard deviation of ipd_mm from the stereo geometry (ipd.far_pd_uncertainty_mm);
    #: NaN for the estimates without pupils
    ipd_uncertainty_mm: float = math.nan
    cost: float = 0.0
    converged: bool = True
    ipd_method: str = IPD_METHOD
    residuals_mm: np.ndarray | None = None
    method: str = "eq2"
    timings_ms: dict = field(default_factory=dict)
    #: (68, 2) what the weights could not fit: each landmark's frontal (x, y) residual in the rig
    #: frame, metres (:func:`.fit.frontal_landmark_offsets`), or None
    landmark_offsets: np.ndarray | None = None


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


