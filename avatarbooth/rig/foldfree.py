"""Identity and body shapes that do not fold the mesh (paper §4.2, §4.4, §5.3.1).

- `harmonic_head_weight`: the weight of the uniform head scale (`head_size`), spread smoothly
  over the neck so a large or small head does not fold the throat under the chin.
- `fold_free_factors`: MakeHuman's body targets are authored one at a time; combined at their
  extremes (the female macro with the bust, waist and hips targets) small triangles of the male
  base (crotch, nipples, toes) flip or stretch into slivers. The deltas are damped there, per
  vertex, until no probe of the shapes' weight box fails the exporter's geometry check
  (`avatarbooth.gltf.geometry.mesh_flaws`, with a margin).
"""
from __future__ import annotations

import numpy as np


def vertex_adjacency(tris: np.ndarray, n_vertices: int):
    """Row-normalised sparse (V, V) matrix averaging each vertex's edge neighbours."""
    from scipy import sparse

    t = np.asarray(tris, np.int64)
    i = np.concatenate([t[:, 0], t[:, 1], t[:, 2], t[:, 1], t[:, 2], t[:, 0]])
    j = np.concatenate([t[:, 1], t[:, 2], t[:, 0], t[:, 0], t[:, 1], t[:, 2]])
    A = sparse.csr_matrix((np.ones(len(i)), (i, j)), shape=(n_vertices, n_vertices))
    A.data[:] = 1.0
    deg = np.asarray(A.sum(1)).ravel()
    return sparse.diags(1.0 / np.maximum(deg, 1)) @ A


def harmonic_head_weight(skin_head_weight: np.ndarray, tris: np.ndarray, *, inner: float = 0.9,
                         outer: float = 0.02, iters: int = 400) -> np.ndarray:
    """(V,) weight a_v of the uniform head scale (`head_size`, §5.3.1), smooth over the neck.

    The head bone's skin weight jumps from ~0.1 to ~0.6 across the few rows of quads under the
    chin; a scale weighted by it shears those rows (at head scale 1.5 or 0.5 the triangles under
    the chin fold into a spike). Here a_v = 1 where the skin weight ≥ `inner`, 0 where it is ≤
    `outer`, and in between the discrete harmonic interpolation (Jacobi iterations of the
    neighbour average), which spreads the transition evenly over the whole neck.
    skin_head_weight (V,) in [0, 1]; tris (T, 3) of the welded skin surface.
    """
    h = np.asarray(skin_head_weight, np.float64)
    avg = vertex_adjacency(tris, len(h))
    fixed_one, fixed_zero = h >= inner, h <= outer
    a = np.clip((h - outer) / (inner - outer), 0.0, 1.0)
    for _ in range(iters):
        a = avg @ a
        a[fixed_one] = 1.0
        a[fixed_zero] = 0.0
    return a


def fold_free_factors(neutral: np.ndarray, deltas: np.ndarray, tris: np.ndarray, template: np.ndarray,
                      probes: np.ndarray, *, welded: np.ndarray | None = None,
                      damped: np.ndarray | None = None, step: float = 0.75,
                      smooth_iters: int = 3, max_rounds: int = 40, normal_deg: float = 55.0,
                      edge_ratio: float = 2.8, log=None) -> tuple[np.ndarray, dict]:
    """Per-vertex damping f (V,) so that N + Σ_k w_k f D_k folds no triangle for any probe w.

    neutral (V, 3), deltas (K, V, 3) metres; tris (T, 3); template (V, 3) the reference mesh of
    the check; probes (P, K); welded (V,) optional group id per vertex (vertices split at UV seams
    share one factor). The margins (55°, 2.8×) keep the exported avatars clear of the 60° / 3×
    limits. Returns f and {"rounds", "failing_before", "damped_vertices", "min_factor"}.
    """
    from avatarbooth.gltf.geometry import mesh_flaws

    V = len(neutral)
    K = len(deltas)
    D = np.asarray(deltas, np.float64).reshape(K, V * 3)
    N = np.asarray(neutral, np.float64).reshape(-1)
    tris = np.asarray(tris, np.int64)
    damp = np.ones(K, bool) if damped is None else np.asarray(damped, bool)
    _, group = np.unique(np.arange(V) if welded is None else np.asarray(welded, np.int64), return_inverse=True)
    group = group.reshape(-1)
    n_groups = int(group.max()) + 1
    avg = vertex_adjacency(tris, V)
    f = np.ones(V)
    stats = {"rounds": 0, "failing_before": 0, "damped_vertices": 0, "min_factor": 1.0}
    for rnd in range(max_rounds):
        bad_v = np.zeros(V, bool)
        n_bad = 0
        fD = D.reshape(K, V, 3).copy()
        fD[damp] *= f[None, :, None]
        fD = fD.reshape(K, V * 3)
        for w in probes:
            m = (N + w @ fD).reshape(V, 3)
            rep = mesh_flaws(m, template, tris, 1.0, max_normal_deg=normal_deg, max_edge_ratio=edge_ratio)
            bad = np.union1d(rep.flipped, rep.stretched)
            if len(bad):
                n_bad += len(bad)
                bad_v[tris[bad].ravel()] = True
        if rnd == 0:
            stats["failing_before"] = int(n_bad)
        if log:
            log(f"fold-free round {rnd}: {n_bad} failing triangle-probes, {int(bad_v.sum())} vertices")
        if not bad_v.any():
            break
        # damp the failing vertices (and their UV-seam twins), then spread the damping
        g_bad = np.zeros(n_groups, bool)
        g_bad[group[bad_v]] = True
        hit = g_bad[group]
        target = np.where(hit, f * step, f)
        for _ in range(smooth_iters):
            target = np.minimum(target, avg @ target)
        # one factor per welded group
        g_min = np.full(n_groups, np.inf)
        np.minimum.at(g_min, group, target)
        f = g_min[group]
        stats["rounds"] = rnd + 1
    else:
        raise ValueError(f"identity shapes still fold after {max_rounds} damping rounds")
    stats["damped_vertices"] = int((f < 1 - 1e-9).sum())
    stats["min_factor"] = round(float(f.min()), 4)
    return f, stats


def body_probes(n_body: int, n_face: int, head_size_index: int, mid: float = 0.5,
                head_sizes=(0.5, 1.0)) -> np.ndarray:
    """(2^n_body · len(head_sizes), n_face + n_body): every corner of the body-shape box, the
    face at `mid` with `head_size` at each of `head_sizes` (a short subject's head is re-set
    toward 1 to keep it metric after the scale-down, §5.3.1, and meets the body shapes at the neck)."""
    corners = np.array(np.meshgrid(*[[0.0, 1.0]] * n_body, indexing="ij")).reshape(n_body, -1).T
    rows = []
    for hs in head_sizes:
        face = np.full((len(corners), n_face), mid)
        face[:, head_size_index] = hs
        rows.append(np.concatenate([face, corners], 1))
    return np.concatenate(rows)
