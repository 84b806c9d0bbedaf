"""The rig's identity shapes on the vertex table: the 14 face shapes and head_size (paper §4.2,
Eq. M(w)) and the 4 body shapes (§4.4), as deltas (K, V, 3) in metres; eyes and helmet follow."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .makehuman import body_height, macro_mesh
from .regions import _quads_to_tris, _rows_of
from .skeleton import bone_ends
from .spec import BODY_NAMES, BODY_TARGETS, DM, FACE_PAIRS, HEAD_SCALE_MID, HEAD_SCALE_SPAN

EYE_PARTS = (("right", "eye_right"), ("left", "eye_left"))


def face_identity_deltas(table, face_d: np.ndarray, face_d_t: np.ndarray, eyes, transport) -> np.ndarray:
    """(15, V, 3) m: the 14 face shapes (``face_d`` (14, N, 3) A-pose dm and ``face_d_t``
    (14, Vm, 3) their T-posed mesh rows, m), the eyeballs following each (``eyes``:
    :class:`~avatarbooth.rig.eyeballs.Eyeballs`), the helmet by ``transport``; row 14, head_size,
    is left zero for :func:`head_size_shape`."""
    sl = table.sl
    face_deltas = np.zeros((len(FACE_PAIRS) + 1, table.n, 3))
    for k in range(len(FACE_PAIRS)):
        face_deltas[k, :sl["tongue"].stop] = face_d_t[k]
        dense_m = face_d[k] * DM
        for side, pn in EYE_PARTS:
            face_deltas[k, sl[pn]] = eyes.delta(side, dense_m)
        transport(face_deltas[k])
    return face_deltas


@dataclass
class HeadSize:
    """head_size (§5.3.1): s(w) = MID + SPAN (w − 0.5), a scale about ``pivot`` (3,) m weighted
    by ``weight`` (V,) in [0, 1] (``weight_hm08`` (N,) on hm08); ``delta`` (V, 3) m per unit w;
    ``neutral`` (V, 3) m: F0 with its head at s(0)."""
    pivot: np.ndarray
    weight_hm08: np.ndarray
    weight: np.ndarray
    delta: np.ndarray
    neutral: np.ndarray


def head_size_shape(b, region, table, f0_a: np.ndarray) -> HeadSize:
    """The uniform head scale about the middle of the neck (the head of the Neck1 bone), inside
    the band where its weight ramps from 0 to 1: a larger head grows away from the throat instead
    of pushing the chin into it (the Head bone's own head lies above the chin). The weight is the
    Head bone's skin weight made harmonic over the neck; teeth, tongue, eyes and helmet scale fully.
    ``b``: BaseBody, ``region``: HeadRegion, ``table``: VertexTable, f0_a (N, 3) F0 A-pose dm."""
    from .foldfree import harmonic_head_weight

    pivot_dm = bone_ends(b.skel, b.base, f0_a, "Neck1")[0]
    pivot = b.to_m(pivot_dm)  # the head and neck are not moved by the T-pose
    a_hm08 = harmonic_head_weight(b.weights[:, b.head_joint], _quads_to_tris(region.quads))
    sl, neutral = table.sl, table.neutral
    a_v = np.zeros(table.n)
    a_v[:sl["tongue"].stop] = a_hm08[table.src_all]
    a_v[sl["teeth"].start:sl["tongue"].stop] = 1.0
    a_v[sl["eye_right"].start:] = 1.0
    a_v = np.clip(a_v, 0, 1)
    delta = HEAD_SCALE_SPAN * a_v[:, None] * (neutral - pivot)
    # F0 has head_size w = 0: the neutral head is scaled by s(0)
    s0 = HEAD_SCALE_MID - 0.5 * HEAD_SCALE_SPAN
    scaled = neutral + (s0 - 1.0) * a_v[:, None] * (neutral - pivot)
    return HeadSize(pivot, a_hm08, a_v, delta, scaled)


def body_identity_deltas(b, table, head_weight_hm08: np.ndarray, eyes, transport) -> np.ndarray:
    """(4, V, 3) m: the three torso targets on B0, and "female" — the gender-0 macro scaled to
    B0's height with its soles on B0's floor, its head kept (1 − head weight, a smooth ramp);
    the helmet by ``transport``, the eyeballs riding with their eyelid rings."""
    sl, src_all = table.sl, table.src_all
    body_idx = b.body_idx
    body_deltas = np.zeros((4, table.n, 3))
    for m, name in enumerate(BODY_NAMES[:3]):
        mesh_t, _ = b.pose(b.a + b.wheel.target(BODY_TARGETS[name]))
        body_deltas[m, :sl["tongue"].stop] = (mesh_t - b.t)[src_all] * DM
    fem_a = macro_mesh(b.wheel, b.base, **{**b.macro, "gender": 0.0})
    fem_t, _ = b.pose(fem_a)
    fb = fem_t[body_idx]
    floor = np.array([-b.offset[0], fb[:, 1].min(), -b.offset[2]])
    fem_t = floor + (fem_t - floor) * (b.height_t_m / body_height(fem_t))
    fem_t[:, 1] += b.t[body_idx, 1].min() - fem_t[body_idx, 1].min()
    keep = 1.0 - head_weight_hm08[src_all]   # the head keeps its fitted shape; the ramp is smooth
    body_deltas[3, :sl["tongue"].stop] = (fem_t - b.t)[src_all] * DM * keep[:, None]
    for m in range(4):
        transport(body_deltas[m])
        for side, pn in EYE_PARTS:
            ring_rows = _rows_of(table.source, eyes.info[side]["ring"], sl)
            body_deltas[m, sl[pn]] = body_deltas[m, ring_rows].mean(0)
    return body_deltas


def damp_folding_body_shapes(neutral: np.ndarray, face_deltas: np.ndarray, body_deltas: np.ndarray,
                             table, n_hm08: int, log=print) -> tuple[np.ndarray, dict]:
    """The body shapes damped per vertex where their extremes fold small triangles of the skin
    (body and head parts) on probe identities (:mod:`avatarbooth.rig.foldfree`). ``neutral``
    (V, 3) m, the deltas (15 | 4, V, 3) m. Returns (damped body deltas (4, V, 3), statistics)."""
    from .foldfree import body_probes, fold_free_factors

    skin_tris = np.concatenate([table.tris["body"], table.tris["head"]])
    shapes = np.concatenate([face_deltas, body_deltas])
    damped = np.r_[np.zeros(len(face_deltas), bool), np.ones(len(body_deltas), bool)]
    f_body, fold_stats = fold_free_factors(neutral, shapes, skin_tris, neutral + 0.5 * face_deltas.sum(0),
                                           body_probes(len(body_deltas), len(face_deltas), len(FACE_PAIRS)),
                                           welded=np.where(table.source >= 0, table.source,
                                                           n_hm08 + np.arange(table.n)),
                                           damped=damped, log=log)
    body_deltas = body_deltas * f_body[None, :, None]
    log(f"fold-free body shapes: {fold_stats}")
    return body_deltas, fold_stats
