"""Geometry the builder adds to MakeHuman's mesh: eyeballs fitted to the helper eyes, the
astronaut helmet, transport of deltas to nearby surfaces, normals, and the conditioning of the
landmark Jacobian of Eq. 2 (paper §4.2, §5.2).
"""
from __future__ import annotations

import numpy as np

from .spec import EYE_LAT, EYE_LON

# ----------------------------------------------------------------------------------------
# geometry helpers
# ----------------------------------------------------------------------------------------

def fit_sphere(p: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares sphere through points p (N, 3) -> (centre (3,), radius)."""
    A = np.c_[2 * p, np.ones(len(p))]
    s = np.linalg.lstsq(A, (p ** 2).sum(1), rcond=None)[0]
    c = s[:3]
    return c, float(np.sqrt(s[3] + c @ c))


def eyeball_from_helper(p: np.ndarray) -> tuple[np.ndarray, float]:
    """Centre and radius of the eyeball for MakeHuman's helper eye points p (72, 3). Targets
    that scale the head unevenly turn the helper sphere into an ellipsoid; the eyeball stays a
    sphere that fits inside it: radius = the smallest principal half-extent."""
    c, _ = fit_sphere(p)
    q = p - c
    _, _, vt = np.linalg.svd(q, full_matrices=False)
    ext = np.abs(q @ vt.T).max(0)
    return c, float(ext.min())


def kabsch(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotation R minimising ||R (a − ā) − (b − b̄)|| for point sets (N, 3)."""
    a0, b0 = a - a.mean(0), b - b.mean(0)
    u, _, vt = np.linalg.svd(a0.T @ b0)
    d = np.sign(np.linalg.det(vt.T @ u.T))
    return vt.T @ np.diag([1, 1, d]) @ u.T


def uv_sphere(centre: np.ndarray, radius: float, n_lat: int = EYE_LAT, n_lon: int = EYE_LON):
    """Sphere with its poles on ±z (front pole = cornea). Returns verts (N, 3), tris (T, 3)
    wound counter-clockwise seen from outside."""
    verts = [[0, 0, 1.0]]
    for i in range(1, n_lat):
        th = np.pi * i / n_lat
        for j in range(n_lon):
            ph = 2 * np.pi * j / n_lon
            verts.append([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)])
    verts.append([0, 0, -1.0])
    verts = np.array(verts)
    tris = []
    last = len(verts) - 1
    for j in range(n_lon):
        tris.append([0, 1 + j, 1 + (j + 1) % n_lon])
    for i in range(n_lat - 2):
        r0, r1 = 1 + i * n_lon, 1 + (i + 1) * n_lon
        for j in range(n_lon):
            a, b = r0 + j, r0 + (j + 1) % n_lon
            c, d = r1 + j, r1 + (j + 1) % n_lon
            tris += [[a, c, d], [a, d, b]]
    r0 = 1 + (n_lat - 2) * n_lon
    for j in range(n_lon):
        tris.append([last, r0 + (j + 1) % n_lon, r0 + j])
    tris = np.array(tris)
    # make the winding outward
    v = verts[tris]
    nrm = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    if (np.einsum("ij,ij->i", nrm, v.mean(1)) < 0).mean() > 0.5:
        tris = tris[:, ::-1]
    return centre + radius * verts, tris.astype(np.int64)


def vertex_normals(verts: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals (V, 3), unit length."""
    v = verts[tris]
    fn = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    n = np.zeros_like(verts)
    for k in range(3):
        np.add.at(n, tris[:, k], fn)
    ln = np.linalg.norm(n, axis=1, keepdims=True)
    ln[ln == 0] = 1
    return n / ln


def knn_transport(src: np.ndarray, dst: np.ndarray, k: int = 8):
    """Inverse-distance weights of the k nearest `src` points for each `dst` point.
    Returns (idx (D, k), w (D, k)) rows summing to 1."""
    from scipy.spatial import cKDTree
    d, i = cKDTree(src).query(dst, k=k)
    w = 1.0 / np.maximum(d, 1e-6) ** 2
    return i, w / w.sum(1, keepdims=True)


# ----------------------------------------------------------------------------------------
# helmet (our own procedural mesh)
# ----------------------------------------------------------------------------------------

def helmet_mesh(head_pts: np.ndarray, centre: np.ndarray, face_front_z: float,
                n_theta: int = 22, n_phi: int = 48, inner_gap: float = 0.008,
                thickness: float = 0.012):
    """Open-face shell (astronaut comm-cap style) around the head: a disk-topology surface
    from the crown down to a rim that runs above the brows, in front of the ears, below the
    ear lobes and round the nape; outer + inner surface + rim strip. Metres.

    head_pts (N, 3): head vertices to envelope; centre (3,): shell centre. The radius along
    each direction is the head's support (max projection of head points within a cone) +
    inner_gap (+ thickness for the outer surface). Returns verts (M, 3), tris (T, 3).
    """
    rel = head_pts - centre
    dirs_all = rel / np.linalg.norm(rel, axis=1, keepdims=True)
    phis = 2 * np.pi * np.arange(n_phi) / n_phi  # 0 = front (+z), increasing toward +x

    def rim(phi):
        a = np.abs(np.angle(np.exp(1j * phi)))  # |azimuth| in [0, pi]
        front, side, back = np.radians(52), np.radians(126), np.radians(114)
        s = 1 / (1 + np.exp(-(a - np.radians(58)) / np.radians(5)))
        th = front + (side - front) * s
        return th + (back - side) * np.clip((a - np.radians(100)) / np.radians(80), 0, 1) * s

    def direction(th, ph):
        return np.stack([np.sin(th) * np.sin(ph), np.cos(th), np.sin(th) * np.cos(ph)], -1)

    rows = []
    for i in range(n_theta + 1):
        f = i / n_theta
        th = f * rim(phis)
        th = np.maximum(th, 1e-3)
        rows.append(direction(th, phis))
    dirs = np.stack(rows)  # (n_theta+1, n_phi, 3)
    d = dirs.reshape(-1, 3)
    cosang = d @ dirs_all.T  # (M, N)
    proj = np.where(cosang > np.cos(np.radians(12)), (rel @ d.T).T, -np.inf)
    support = proj.max(1)
    support = np.where(np.isfinite(support), support, np.nan)
    # fill holes (no head point in the cone) with the mean support
    support = np.where(np.isnan(support), np.nanmean(support), support)
    sup = support.reshape(n_theta + 1, n_phi)
    # smooth along phi and theta (keeps the shell round)
    for _ in range(3):
        sup = 0.5 * sup + 0.25 * (np.roll(sup, 1, 1) + np.roll(sup, -1, 1))
        sup[1:-1] = 0.5 * sup[1:-1] + 0.25 * (sup[:-2] + sup[2:])
    inner = centre + dirs * (sup + inner_gap)[..., None]
    outer = centre + dirs * (sup + inner_gap + thickness)[..., None]
    # the crown row (i = 0) collapses to one point per surface
    n_ring = n_phi
    verts = [outer[0, 0]] + list(outer[1:].reshape(-1, 3)) + [inner[0, 0]] + list(inner[1:].reshape(-1, 3))
    verts = np.array(verts)
    n_side = 1 + n_theta * n_ring

    def idx(surface, i, j):
        base_ = 0 if surface == 0 else n_side
        if i == 0:
            return base_
        return base_ + 1 + (i - 1) * n_ring + (j % n_ring)

    tris = []
    for s in (0, 1):
        for j in range(n_ring):
            a, b = idx(s, 1, j), idx(s, 1, j + 1)
            t = [idx(s, 0, 0), a, b]
            tris.append(t if s == 0 else t[::-1])
        for i in range(1, n_theta):
            for j in range(n_ring):
                a, b = idx(s, i, j), idx(s, i, j + 1)
                c, dd = idx(s, i + 1, j), idx(s, i + 1, j + 1)
                q = [[a, c, dd], [a, dd, b]]
                tris += q if s == 0 else [t[::-1] for t in q]
    for j in range(n_ring):  # rim strip joining outer and inner
        a, b = idx(0, n_theta, j), idx(0, n_theta, j + 1)
        c, dd = idx(1, n_theta, j), idx(1, n_theta, j + 1)
        tris += [[a, c, dd], [a, dd, b]]
    tris = np.array(tris, dtype=np.int64)
    # orient: outer surface normals should point away from the centre
    v = verts[tris]
    nrm = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    n_out = 2 * n_ring + 2 * (n_theta - 1) * n_ring
    if np.einsum("ij,ij->i", nrm[:n_out // 2], v[:n_out // 2].mean(1) - centre).mean() < 0:
        tris = tris[:, ::-1]
    return verts, tris


def landmark_condition(lm: np.ndarray, basis: np.ndarray) -> dict:
    """Condition number of the landmark Jacobian ∂q/∂(w, ω, t): 68·3 rows × (15 + 3 + 3)
    columns at landmark positions lm (68, 3), basis (15, 68, 3) (§5.2). Returns raw and
    column-normalised values."""
    c = lm - lm.mean(0)
    cols = [basis[k].ravel() for k in range(len(basis))]
    for a in np.eye(3):
        cols.append(np.cross(a, c).ravel())
    for a in np.eye(3):
        cols.append(np.tile(a, len(lm)))
    J = np.stack(cols, 1)
    Jn = J / np.linalg.norm(J, axis=0)
    Js = J[:, :len(basis)]
    return {"raw": round(float(np.linalg.cond(J)), 2),
            "normalised": round(float(np.linalg.cond(Jn)), 2),
            "shapes_only_normalised": round(float(np.linalg.cond(Js / np.linalg.norm(Js, axis=0))), 2)}


def _average_split_normals(normals: np.ndarray, source: np.ndarray) -> np.ndarray:
    out = normals.copy()
    m = source >= 0
    acc = np.zeros((source.max() + 1, 3))
    np.add.at(acc, source[m], normals[m])
    acc /= np.maximum(np.linalg.norm(acc, axis=1, keepdims=True), 1e-12)
    out[m] = acc[source[m]]
    return out
