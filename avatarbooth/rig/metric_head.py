"""The avatar's head as the face fit measured it (paper §5.2, §5.3.1, §4.4).

The face fit finds the identity weights w on the 2.00 m rig, in metres: M(w) is the subject's
metric head. The avatar is then scaled down to the subject's height (§4.4, s = height / 2 m, about
0.75) and ``head_size`` re-set so that the head keeps its metric *size*
(:func:`avatarbooth.gltf.identity.bake_identity`). But ``head_size`` is a uniform scale of the
neutral head only: the other face shapes' deltas (the chin's height, the jaw's bones, the face's
width and length) stay shrunk by s. The baked face therefore drifts back toward the neutral
proportions: on the 20 London captures its nose-top-to-chin height was 3 % shorter than the
fitted M(w)'s, the upper-lip-to-chin 8 % and the inner-lip-to-chin 12 % shorter, the jaw at
landmarks 4–12 4 % narrower over the eye width — the short chin and wide-looking jaw of the
renders. :func:`metric_head` puts the fitted M(w) itself back on the head, translated onto the
baked one, blended into the scaled body by the rig's per-vertex head weight (1 on the head,
fading down the neck), so the face shapes keep the size the fit measured.
"""
from __future__ import annotations

import numpy as np


def metric_head(rig, vertices: np.ndarray, face_weights_fit: np.ndarray) -> tuple[np.ndarray, float]:
    """The baked avatar's vertices with the head replaced by the face fit's metric M(w).

    Args:
        rig: the template rig (``neutral``, ``face_deltas``, ``head_weight``, ``landmark_vertices``,
            ``eye_vertices``).
        vertices: (V, 3) metres, the baked avatar (scaled to the subject's height).
        face_weights_fit: (15,) the face fit's weights (its own ``head_size``, not the
            compensated one): M(w) on the 2.00 m rig is the metric head it measured.
    Returns:
        ((V, 3) float64 metres: v + β (M(w) + τ − v), β the rig's ``head_weight`` (V,) in [0, 1]
        and τ (3,) the translation that puts M(w)'s 68 landmark vertices on the baked ones'
        centroid; the RMS distance, metres, of the result's centred 68 landmarks and two eyeball
        centres from M(w)'s — what is left of the head's departure from the fit).
    """
    v = np.asarray(vertices, np.float64).copy()
    beta = np.asarray(rig.head_weight, np.float64)
    idx = np.nonzero(beta > 0)[0]       # the head and the neck's top: the rest keeps the body's scale
    w = np.asarray(face_weights_fit, np.float64)
    M = np.asarray(rig.neutral, np.float64)[idx] + np.tensordot(w, np.asarray(rig.face_deltas)[:, idx], 1)
    lv = np.asarray(rig.landmark_vertices)
    pos = np.searchsorted(idx, lv)      # the landmark vertices all lie on the head (β = 1)
    tau = (v[lv] - M[pos]).mean(0)
    v[idx] += beta[idx, None] * (M + tau - v[idx])
    sides = [np.searchsorted(idx, rig.eye_vertices[k]) for k in ("right", "left")]
    fitted = np.concatenate([M[pos], [M[e].mean(0) for e in sides]])
    got = np.concatenate([v[lv], [v[idx[e]].mean(0) for e in sides]])
    d = (got - got.mean(0)) - (fitted - fitted.mean(0))
    return v, float(np.sqrt((d ** 2).sum(1).mean()))
