"""Moving-least-squares image deformation (Schaefer, McPhail & Warren 2006; the paper's [44],
§5.1): the exact per-point closed forms and, for fixed rest points p, the precomputed linear
operator on the deformed points q used by the fast warp."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MLS_KINDS = ("affine", "similarity", "rigid")


_EPS_D2 = 1e-8  # px²: floor of the squared distance in the weights (v on a control point)


def _perp(x: np.ndarray) -> np.ndarray:
    """(x, y)⊥ = (−y, x), Schaefer et al.'s perpendicular operator, on the last axis."""
    return np.stack([-x[..., 1], x[..., 0]], axis=-1)


def _mls_frame(v: np.ndarray, p: np.ndarray, alpha: float):
    """Weights w_i = |p_i − v|^(−2α), their sum, the weighted centroid p* and p̂_i = p_i − p*.

    v: (G, 2), p: (N, 2). Returns w (G, N), W (G,), p_star (G, 2), p_hat (G, N, 2).
    """
    d2 = np.square(v[:, None, :] - p[None, :, :]).sum(-1)
    w = 1.0 / np.maximum(d2, _EPS_D2) ** alpha
    W = w.sum(1)
    p_star = (w @ p) / W[:, None]
    p_hat = p[None, :, :] - p_star[:, None, :]
    return w, W, p_star, p_hat


def mls_deform_points(v: np.ndarray, p: np.ndarray, q: np.ndarray, kind: str = "affine",
                      alpha: float = 1.0, chunk: int = 8192) -> np.ndarray:
    """Moving-least-squares deformation f(v) evaluated point by point, directly from the closed
    forms of Schaefer et al. 2006 (affine Eq. 5, similarity Eq. 6–7, rigid Eq. 8). This is the
    exact reference the fast grid warp is tested against.

    v: (G, 2) positions to deform; p: (N, 2) control points at rest; q: (N, 2) their deformed
    positions; alpha: weight falloff. Returns (G, 2) float64: f(v), in q's units.
    """
    if kind not in MLS_KINDS:
        raise ValueError(f"MLS kind must be one of {MLS_KINDS}, got {kind!r}")
    v = np.asarray(v, np.float64).reshape(-1, 2)
    p = np.asarray(p, np.float64)
    q = np.asarray(q, np.float64)
    out = np.empty_like(v)
    for s in range(0, len(v), chunk):
        vc = v[s:s + chunk]
        w, W, p_star, p_hat = _mls_frame(vc, p, alpha)
        q_star = (w @ q) / W[:, None]
        q_hat = q[None, :, :] - q_star[:, None, :]
        v_hat = vc - p_star
        if kind == "affine":
            M = np.einsum("gn,gni,gnj->gij", w, p_hat, p_hat)
            R = np.einsum("gn,gni,gnj->gij", w, p_hat, q_hat)
            f = np.einsum("gi,gij,gjk->gk", v_hat, np.linalg.inv(M), R) + q_star
        else:
            # A_i = w_i [p̂_i; −p̂_i⊥] [v̂; −v̂⊥]ᵀ; f⃗ = Σ q̂_i A_i
            left = np.stack([p_hat, -_perp(p_hat)], axis=-2)            # (g, N, 2, 2) rows
            right = np.stack([v_hat, -_perp(v_hat)], axis=-2)           # (g, 2, 2) rows
            A = w[..., None, None] * np.einsum("gnij,gkj->gnik", left, right)
            f_vec = np.einsum("gni,gnij->gj", q_hat, A)
            if kind == "similarity":
                mu = np.einsum("gn,gni,gni->g", w, p_hat, p_hat)
                f = f_vec / mu[:, None] + q_star
            else:
                norm = np.linalg.norm(f_vec, axis=1, keepdims=True)
                f = np.linalg.norm(v_hat, axis=1, keepdims=True) * f_vec / np.maximum(norm, 1e-300) + q_star
        out[s:s + chunk] = f
    return out


@dataclass
class MLSOperator:
    """MLS with fixed rest points p, as a linear operator on the deformed points q.

    For affine MLS f(v) = Σ_j A_j(v) q_j with scalar A_j(v) = (v − p*) M⁻¹ w_j p̂_jᵀ + w_j/W
    (M = Σ w p̂ᵀp̂; the q* term drops because Σ w_j p̂_j = 0). For similarity f(v) =
    Σ_j q_j (A_j/μ_s) + Σ_j (w_j/W) q_j with Schaefer's 2×2 A_j (Σ_j A_j = 0 for the same
    reason); rigid normalises the first sum to length |v − p*|. Everything that depends on p and
    v only is precomputed here, once per rig.

    Attributes: kind; centroid (G, N) w/W; affine (G, N) A (affine only); rot (G, 2N, 2) the
    A_j/μ_s stacked (similarity/rigid); v_hat_norm (G,) |v − p*| (rigid).
    """

    kind: str
    centroid: np.ndarray
    affine: np.ndarray | None = None
    rot: np.ndarray | None = None
    v_hat_norm: np.ndarray | None = None

    @classmethod
    def build(cls, v: np.ndarray, p: np.ndarray, kind: str = "affine", alpha: float = 1.0,
              chunk: int = 2048) -> "MLSOperator":
        """Precompute the operator for positions v (G, 2) and rest control points p (N, 2)."""
        if kind not in MLS_KINDS:
            raise ValueError(f"MLS kind must be one of {MLS_KINDS}, got {kind!r}")
        v = np.asarray(v, np.float64).reshape(-1, 2)
        p = np.asarray(p, np.float64)
        G, N = len(v), len(p)
        centroid = np.empty((G, N))
        affine = np.empty((G, N)) if kind == "affine" else None
        rot = np.empty((G, 2 * N, 2), np.float32) if kind != "affine" else None
        v_hat_norm = np.empty(G) if kind == "rigid" else None
        for s in range(0, G, chunk):
            sl = slice(s, s + chunk)
            w, W, p_star, p_hat = _mls_frame(v[sl], p, alpha)
            v_hat = v[sl] - p_star
            centroid[sl] = w / W[:, None]
            if kind == "affine":
                M = np.einsum("gn,gni,gnj->gij", w, p_hat, p_hat)
                a = np.einsum("gi,gij->gj", v_hat, np.linalg.inv(M))
                affine[sl] = w * np.einsum("gj,gnj->gn", a, p_hat) + centroid[sl]
            else:
                left = np.stack([p_hat, -_perp(p_hat)], axis=-2)
                right = np.stack([v_hat, -_perp(v_hat)], axis=-2)
                A = w[..., None, None] * np.einsum("gnij,gkj->gnik", left, right)
                if kind == "similarity":
                    A /= np.einsum("gn,gni,gni->g", w, p_hat, p_hat)[:, None, None, None]
                else:  # rigid: only the direction matters; scale for float32 range
                    A /= np.abs(A).reshape(len(A), -1).max(1)[:, None, None, None] + 1e-300
                    v_hat_norm[sl] = np.linalg.norm(v_hat, axis=1)
                rot[sl] = A.reshape(len(A), 2 * N, 2)
        return cls(kind, centroid, affine, rot, v_hat_norm)

    def apply(self, q: np.ndarray) -> np.ndarray:
        """f(v) at all precomputed positions for deformed points q (N, 2). Returns (G, 2) float64."""
        q = np.asarray(q, np.float64)
        if self.kind == "affine":
            import cv2

            return cv2.gemm(self.affine, np.ascontiguousarray(q), 1.0, None, 0.0)  # faster than numpy for (G, N)·(N, 2)
        f_vec = np.einsum("m,gmj->gj", q.reshape(-1).astype(np.float32), self.rot).astype(np.float64)
        if self.kind == "rigid":
            norm = np.linalg.norm(f_vec, axis=1, keepdims=True)
            f_vec = self.v_hat_norm[:, None] * f_vec / np.maximum(norm, 1e-300)
        return f_vec + self.centroid @ q
