"""The landmark detector's measured error model in the rig's frame, for the face fit (paper §5.2).

Paper §5.2: "a correspondence is manually established between 68 detected landmarks and vertices
on the face base mesh". Measured on rendered synthetic captures (``avatarbooth synth --faces
faces_london``), the rig's landmark vertices are not where the detector fires: the triangulated
dlib landmarks sit on average 3.1 mm (inner points) and 22 mm (jaw, mostly in depth) away from
them (60 captures, seeds 21 + 31), and the pattern is the same in both cameras and across subjects (e.g. the outer brow and
lip points 2–6 mm toward the midline, the chin 20 mm in front of its vertex). This module
re-establishes the correspondence against the detector, as data:

- ``offset`` (68, 3): the mean of ``R_trueᵀ (q_i − (R_true M_i(w_true) + t_true))`` over the
  calibration captures, i.e. where the triangulated detection lies relative to the rig's
  landmark vertex, in the rig frame (metres). The fit uses ``M_i(w) + offset_i`` — a constant
  shift, so ``∂M/∂w`` stays the rig's exact ``landmark_basis``.
- ``whitening`` (68, 3, 3): ``L_i = σ0 · Σ_i^{-1/2}`` from the per-landmark 3×3 covariance of the
  same residuals (σ0 = 1 mm): the measured detector variance as per-landmark weights. It
  replaces Eq. 2's fixed S_i (the jaw's depth, σ ≈ 16 mm, and the triangulated depth of the
  inner points, σ ≈ 4 mm vs 1.3 mm in x-y, are weighted by what was measured). The two cameras'
  2-D errors are 96 % correlated (same detector, near-identical views), so the triangulated
  depth is better than the 8× baseline amplification of independent errors suggests; a 3-D fit
  with this covariance models that, an image-space fit with independent errors does not.
- ``prior_sd``: the standard deviation (in weight units) of the Gaussian prior toward 0.5 (MAP),
  chosen on the calibration captures; ``held`` names weights the detector cannot recover there
  (their fitted value is uncorrelated or anti-correlated with the truth): they stay at 0.5.
- ``ipd_pupils_bias_mm``: the mean error of the triangulated-pupil IPD against truth.json on the
  same captures (+1.40 mm). Not a measurement error: the synth renders the photo's iris, not the
  eyeball centre its truth names (face_fitter's docstring); used only by the opt-in
  ``ipd_method="pupils_calibrated"``.

``rig_correspondence_proposal_dlib.json`` beside this module is the same correspondence as rig
data for the rig's owner: for each landmark the point of the w = 0.5 head (or eyeball) surface
nearest ``vertex + offset``, as a triangle's three vertices and barycentric weights (and the
nearest single vertex). With the paper's Eq. 2 unchanged it lowers the held-out weight RMSE
from 0.320 to 0.273 (nearest vertex: 0.280).

Built by :func:`build_error_model` (``avatarbooth stage fit-face-model CAPTURE_DIR... --out FILE``)
from captures with ``truth.json``; stored as JSON beside this module
(``detector_model_<backend>.json``), tied to the rig's landmark vertices it was measured against.
"""
from __future__ import annotations

import json
import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

MODEL_DIR = Path(__file__).resolve().parent
SIGMA0_M = 0.001  # the whitening's reference: a residual of 1 mm at σ = 1 mm has weight 1


def model_path(backend: str) -> Path:
    return MODEL_DIR / f"detector_model_{backend}.json"


@dataclass
class ErrorModel:
    """Measured detector error model (see the module docstring). Arrays in metres, rig frame."""

    backend: str
    landmark_vertices: np.ndarray        # (68,) the rig vertices it was measured against
    offset: np.ndarray                   # (68, 3)
    whitening: np.ndarray                # (68, 3, 3)
    prior_sd: float                      # weight units; inf = no prior
    held: list = field(default_factory=list)   # weight names held at 0.5
    ipd_pupils_bias_mm: float = 0.0
    n_captures: int = 0
    provenance: dict = field(default_factory=dict)

    def matches(self, rig) -> bool:
        """True when the model was measured against this rig's landmark vertices."""
        lv = np.asarray(getattr(rig, "landmark_vertices", []), np.int64)
        return lv.shape == self.landmark_vertices.shape and bool(np.all(lv == self.landmark_vertices))

    def to_json(self) -> dict:
        return {"backend": self.backend, "landmark_vertices": self.landmark_vertices.tolist(),
                "offset_m": np.round(self.offset, 7).tolist(), "whitening": np.round(self.whitening, 5).tolist(),
                "prior_sd": None if not math.isfinite(self.prior_sd) else self.prior_sd, "held": list(self.held),
                "ipd_pupils_bias_mm": self.ipd_pupils_bias_mm, "n_captures": self.n_captures,
                "provenance": self.provenance}

    @classmethod
    def from_json(cls, d: dict) -> "ErrorModel":
        return cls(backend=d["backend"], landmark_vertices=np.asarray(d["landmark_vertices"], np.int64),
                   offset=np.asarray(d["offset_m"], np.float64), whitening=np.asarray(d["whitening"], np.float64),
                   prior_sd=math.inf if d.get("prior_sd") is None else float(d["prior_sd"]),
                   held=list(d.get("held") or []), ipd_pupils_bias_mm=float(d.get("ipd_pupils_bias_mm", 0.0)),
                   n_captures=int(d.get("n_captures", 0)), provenance=dict(d.get("provenance") or {}))


_cache: dict = {}
_warned: set = set()


def load_error_model(backend: str | None, rig=None) -> ErrorModel | None:
    """The stored model of ``backend`` ("dlib", "mediapipe"), or None when there is none or it was
    measured against other landmark vertices than ``rig``'s (then the fit falls back to Eq. 2)."""
    if not backend:
        return None
    path = model_path(backend)
    key = (str(path), path.stat().st_mtime if path.is_file() else None)
    if key not in _cache:
        _cache[key] = ErrorModel.from_json(json.loads(path.read_text())) if path.is_file() else None
    m = _cache[key]
    if m is not None and rig is not None and not m.matches(rig):
        if key not in _warned:
            _warned.add(key)
            warnings.warn(f"{path.name} was measured against other rig landmark vertices than this rig's "
                          f"({getattr(rig, 'version', '?')}): the face fit falls back to the paper's Eq. 2 (less accurate); "
                          f"rebuild it with `avatarbooth stage fit-face-model CAPTURE_DIR... --backend {backend}`", stacklevel=2)
        return None
    return m


def head_frame_residuals(q: np.ndarray, truth_landmarks: np.ndarray, rig_landmarks_true: np.ndarray,
                         inner: np.ndarray) -> np.ndarray:
    """(68, 3) detected-minus-true landmark offsets in the rig frame: the true head pose (R, t) from
    the rig's landmarks at the true weights onto the truth landmarks (Kabsch, inner points), then
    ``Rᵀ (q − truth)``."""
    from avatarbooth.nodes.face_fitter.eq2 import rigid_init

    R, _ = rigid_init(rig_landmarks_true[inner], truth_landmarks[inner])
    return (np.asarray(q, float) - np.asarray(truth_landmarks, float)) @ R


#: a sample of one landmark whose squared Mahalanobis distance exceeds this (χ²₃ at 99.9 %) is a
#: detection failure (e.g. the mouth found 100 px off in one photo only: 10 cm in depth), left out
#: of the mean and covariance
OUTLIER_CHI2 = 16.27


def robust_mean_cov(X: np.ndarray, floor_m: float = 2e-4, rounds: int = 5) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean (3,), covariance (3, 3) and inlier mask (N,) of samples X (N, 3), leaving out samples
    beyond :data:`OUTLIER_CHI2` (re-estimated ``rounds`` times; starts from median/MAD)."""
    med = np.median(X, 0)
    mad = 1.4826 * np.median(np.abs(X - med), 0) + floor_m
    keep = np.all(np.abs(X - med) <= 4.0 * mad, axis=1)
    for _ in range(rounds):
        mu = X[keep].mean(0)
        C = np.cov(X[keep].T, bias=True) + floor_m ** 2 * np.eye(3)
        d2 = np.einsum("ni,ij,nj->n", X - mu, np.linalg.inv(C), X - mu)
        new = d2 <= OUTLIER_CHI2
        if np.array_equal(new, keep) or new.sum() < 5:
            break
        keep = new
    return mu, C, keep


def whitening_from_covariances(C: np.ndarray) -> np.ndarray:
    """(68, 3, 3) L_i = σ0 Σ_i^{-1/2} (upper Cholesky factor of σ0² Σ_i⁻¹) from covariances (68, 3, 3)."""
    return np.stack([SIGMA0_M * np.linalg.cholesky(np.linalg.inv(c)).T for c in C])


def offset_and_whitening(O: np.ndarray, floor_m: float = 2e-4) -> tuple[np.ndarray, np.ndarray, float]:
    """Robust per-landmark offset (68, 3), whitening (68, 3, 3) and the fraction of samples left
    out, from head-frame residuals O (N, 68, 3); ``floor_m`` keeps a nearly noiseless axis from
    dominating."""
    stats = [robust_mean_cov(O[:, i], floor_m) for i in range(O.shape[1])]
    out = 1.0 - float(np.mean([k.mean() for _, _, k in stats]))
    return np.stack([m for m, _, _ in stats]), whitening_from_covariances(np.stack([c for _, c, _ in stats])), out


def build_error_model(samples: list[dict], rig, backend: str, prior_sds=(0.5, 0.289, 0.2, 0.144, 0.1),
                      provenance: dict | None = None) -> tuple[ErrorModel, dict]:
    """Measure the error model from calibration captures.

    Args:
        samples: per capture {"q": (68, 3) triangulated detections, "truth_landmarks": (68, 3),
            "truth_weights": (15,), "pupils_3d": (2, 3) or None, "ipd_mm": truth IPD}.
        rig: the template rig.
        prior_sds: candidate prior standard deviations; the one with the lowest mean weight RMSE on
            ``samples`` is kept.
    Returns:
        (model, report) — the report gives the per-candidate RMSE and per-weight correlations.
    """
    from avatarbooth.nodes.face_fitter.fit import fit_face_shape

    inner = np.asarray(rig.landmark_inner, bool)
    O = np.array([head_frame_residuals(s["q"], s["truth_landmarks"], rig.face_landmarks(s["truth_weights"]), inner)
                  for s in samples])
    offset, L, outliers = offset_and_whitening(O)
    model = ErrorModel(backend=backend, landmark_vertices=np.asarray(rig.landmark_vertices, np.int64),
                       offset=offset, whitening=L, prior_sd=math.inf,
                       n_captures=len(samples), provenance=dict(provenance or {}))
    T = np.array([s["truth_weights"] for s in samples])
    report: dict = {"n": len(samples), "outlier_fraction": round(outliers, 4), "offset_mm_inner": round(1000 * float(np.linalg.norm(model.offset[17:], axis=1).mean()), 3),
                    "offset_mm_jaw": round(1000 * float(np.linalg.norm(model.offset[:17], axis=1).mean()), 3),
                    "sd_mm_inner_xyz": np.round(1000 * np.sqrt((O[:, 17:].std(0) ** 2).mean(0)), 3).tolist(),
                    "trivial_rmse": round(float(np.sqrt(((T - 0.5) ** 2).mean(1)).mean()), 4)}

    def rmse_with(m):
        W = np.array([fit_face_shape(s["q"], rig, error_model=m).weights for s in samples])
        return W, float(np.sqrt(((W - T) ** 2).mean(1)).mean())

    # weights the detector cannot recover (correlation with the truth ≤ 0.1 without a prior): held
    W, _ = rmse_with(model)
    corr = [float(np.corrcoef(W[:, k], T[:, k])[0, 1]) if W[:, k].std() > 1e-9 else 0.0 for k in range(T.shape[1])]
    report["correlation"] = dict(zip(rig.face_names, np.round(corr, 3).tolist()))
    model.held = [n for n, c in zip(rig.face_names, corr) if c <= 0.1]
    cand = {}
    for sd in (math.inf, *prior_sds):
        model.prior_sd = sd
        cand[str(sd)] = rmse_with(model)[1]
    best = min(cand, key=cand.get)
    model.prior_sd = float(best)
    report["rmse_by_prior_sd"] = {k: round(v, 4) for k, v in cand.items()}
    pe = [1000 * float(np.linalg.norm(s["pupils_3d"][1] - s["pupils_3d"][0])) - s["ipd_mm"] for s in samples
          if s.get("pupils_3d") is not None and np.all(np.isfinite(s["pupils_3d"]))]
    if pe:
        model.ipd_pupils_bias_mm = round(float(np.mean(pe)), 3)
        report["ipd_pupils_error_mm"] = {"mean": round(float(np.mean(pe)), 3), "sd": round(float(np.std(pe)), 3)}
    return model, report
