"""Face weights that give a synthetic head the face photo's proportions (§4.2 identity shapes):
the rig's 68 landmark vertices, seen from the front, fitted to the photo's 68 landmarks up to a
similarity, so the rendered subject is the photographed person's shape and not a random one."""
from __future__ import annotations

import numpy as np

#: weights that do not shape the face's proportions in a frontal view (metric size, set apart)
FREE_OF_FIT = ("head_size",)


def detector_landmark_model(rig) -> tuple[np.ndarray, np.ndarray]:
    """Where dlib's 68 points sit on the rig, frontal x, y: (68, 2) at w = 0 and the (15, 68, 2)
    change per weight — the rig's landmark vertices plus the detector's measured offsets (the
    landmark stage's error model), else the bare landmark vertices."""
    from avatarbooth.nodes.landmark_detector.error_model import load_error_model

    model = load_error_model("dlib", rig)
    if model is None:
        lv, offset = np.asarray(rig.landmark_vertices), np.zeros((68, 3))
    else:
        lv, offset = np.asarray(model.landmark_vertices), np.asarray(model.offset, np.float64)
    base = np.asarray(rig.neutral, np.float64)[lv] + offset
    B = np.asarray(rig.face_deltas, np.float64)[:, lv]
    return base[:, :2], B[:, :, :2]


def photo_face_weights(rig, photo_points: np.ndarray, iterations: int = 6, prior: float = 0.05) -> np.ndarray:
    """Face weights w (15,) in [0, 1] whose frontal landmark layout (x, y of the rig's landmark
    vertices) best matches ``photo_points`` (68, 2) image px (y down) after a similarity, with a
    weak pull ``prior`` toward 0.5; ``head_size`` stays 0.5 (it is set from the metric head height)."""
    from scipy.optimize import lsq_linear

    from avatarbooth.likeness.metrics import similarity_transform

    names = list(rig.face_names)
    fit = [i for i, n in enumerate(names) if n not in FREE_OF_FIT]
    p = np.asarray(photo_points, np.float64) * np.array([1.0, -1.0])      # y up like the rig
    base, B = detector_landmark_model(rig)
    w = np.full(len(names), 0.5)
    for _ in range(iterations):
        m = base + np.tensordot(w, B, 1)
        s, R, t = similarity_transform(p, m)                               # photo → rig frame
        target = (s * (R @ p.T)).T + t
        fixed = base + np.tensordot(np.where(np.isin(np.arange(len(names)), fit), 0.0, w), B, 1)
        A = B[fit].reshape(len(fit), -1).T                                 # (136, k)
        y = (target - fixed).ravel()
        scale = float(np.linalg.norm(A, axis=0).mean())
        A_aug = np.vstack([A, prior * scale * np.eye(len(fit))])
        y_aug = np.concatenate([y, prior * scale * np.full(len(fit), 0.5)])
        w[fit] = lsq_linear(A_aug, y_aug, bounds=(0.0, 1.0)).x
    return w
