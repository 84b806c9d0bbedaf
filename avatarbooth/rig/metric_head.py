"""The avatar's face shapes at the size the face fit measured (paper §5.2, §5.3.1, §4.4).

The face fit finds the identity weights w on the 2.00 m rig, in metres: M(w) is the subject's
metric head. The avatar is then scaled to the subject's height (§4.4, s = height / 2 m, about
0.75) and ``head_size`` re-set so that the head keeps its metric *size*
(:func:`avatarbooth.gltf.identity.bake_identity`). But ``head_size`` is a uniform scale of the
neutral head only: the other face shapes' deltas (the chin's height, the jaw's bones, the face's
width and length) stayed shrunk by s, and the baked face drifted back toward the neutral
proportions. On 6 London captures its jaw (landmarks 0–16) came out 3.6 % wider over the eye
width than the fitted M(w)'s, the upper-lip-to-chin height 6 % and the inner-lip-to-chin 7 %
shorter (mean head points' RMS from the fit up to 4 mm): the short chin and wide-looking jaw
of the renders. The bake now adds back what the scale took on the head, (1 − s) β S with
S = Σ_{k ≠ head_size} w_k (F_k − F0) and β the head-size shape's own per-vertex weight (1 on the
head, fading down the neck; :func:`restored_face_shapes`), and re-sets ``head_size`` with S at
full size. (Replacing the head by M(w) outright, blended by β, folded the neck where the 2.00 m
rig's neck and the scaled one part by centimetres; S unweighted folded the neck and shoulders
of extreme faces on a short body, the shapes reaching below the head.)
"""
from __future__ import annotations

import numpy as np


def restored_face_shapes(rig, face_weights: np.ndarray, scale: float, basis: np.ndarray | None = None) -> np.ndarray:
    """(V, 3) m: (1 − s) β Σ_k w_k (F_k − F0) over every face shape but the uniform ``head_size``
    — what the avatar's uniform scale ``scale`` (s) takes from the face shapes on the head (β the
    rig's ``head_weight`` (V,): 1 on the head, fading down the neck).

    face_weights (15,) the fit's; ``basis`` the exporter's (19, V·3) stack of the face and body
    deltas (face first), or None for the rig's ``face_deltas``."""
    w = np.asarray(face_weights, np.float64).copy()
    w[list(rig.face_names).index("head_size")] = 0.0
    if basis is not None:
        d = (w.astype(np.float32) @ np.asarray(basis)[:len(w)]).reshape(-1, 3).astype(np.float64)
    else:
        d = np.tensordot(w, np.asarray(rig.face_deltas, np.float64), 1)
    # on the head only, fading down the neck as the head's own size does (the head-size shape's
    # per-vertex weight): the shapes reach into the neck, whose scale is the body's
    return (1.0 - float(scale)) * np.asarray(rig.head_weight, np.float64)[:, None] * d


def metric_shapes_displacement(rig, face_weights: np.ndarray, scale: float, offsets: np.ndarray | None = None,
                               basis: np.ndarray | None = None) -> np.ndarray:
    """(V, 3) m: the face shapes' departure from the mid identity in a baked avatar whose face
    shapes keep their metric size — the part the exporter's unfolding may damp:
    :func:`avatarbooth.gltf.geometry.identity_displacement` at the avatar's ``scale`` plus
    :func:`restored_face_shapes`, so that the avatar less it is the scaled mid identity; plus the
    landmark ``offsets`` (V, 3) m if any. face_weights (15,) the baked ones."""
    from avatarbooth.gltf.geometry import identity_displacement

    return identity_displacement(rig, face_weights, scale, offsets) + restored_face_shapes(rig, face_weights, scale, basis)
