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


def photo_shape_offsets(rig, w: np.ndarray, photo_points: np.ndarray, pupils_px: np.ndarray | None = None,
                        reach_m: float = 0.045, max_offset_m: float = 0.012, max_eye_shift_m: float = 0.003
                        ) -> np.ndarray:
    """Vertex offsets (V, 3) metres that finish what the face weights ``w`` cannot express: the
    frontal (x, y) of the detector's 68 points on ``face_mesh(w)`` are moved onto ``photo_points``
    (68, 2) image px, after the similarity that best maps the photo onto them, so a synthetic
    subject has the photographed person's exact proportions (as a real person has shape beyond
    the rig's 15 identity shapes, §4.2). The fitter's truth stays ``w``; this is the residual.

    The 68 residuals (x, y; z = 0), clipped to ``max_offset_m``, are spread over the head by
    :func:`avatarbooth.rig.face_offsets.spread_landmark_offsets`.

    ``pupils_px`` (2, 2) [right, left], the face-texture pixels of the photo's pupils: each
    eyeball is then also moved across (x, y, at most ``max_eye_shift_m``) so that its front pole
    lies behind the skin point that shows the photo's pupil — the photographed eyes look straight
    ahead out of the lids' opening, and the eyeball turns only to fixate the cameras.
    """
    from avatarbooth.likeness.metrics import similarity_transform
    from avatarbooth.rig.face_offsets import spread_landmark_offsets

    M = np.asarray(rig.face_mesh(w), np.float64)
    base, B = detector_landmark_model(rig)
    m = base + np.tensordot(np.asarray(w, np.float64), B, 1)              # (68, 2) rig frame
    p = np.asarray(photo_points, np.float64) * np.array([1.0, -1.0])
    s, R, t = similarity_transform(p, m)
    r = (s * (R @ p.T)).T + t - m
    norm = np.linalg.norm(r, axis=1, keepdims=True)
    r = r * np.minimum(1.0, max_offset_m / np.maximum(norm, 1e-12))
    out, field = spread_landmark_offsets(rig, r, reach_m)
    for k, side in enumerate(("right", "left")):
        ev = rig.eye_vertices[side]
        shift = field(M[ev].mean(0)[None])[0, :2]
        if pupils_px is not None:
            centre = M[ev].mean(0)[:2] + shift
            xy = pupil_skin_xy(rig, M + out, np.asarray(pupils_px[k], np.float64), M[ev].mean(0))
            if xy is not None:
                d = xy - centre
                shift = shift + d * min(1.0, max_eye_shift_m / max(float(np.linalg.norm(d)), 1e-12))
        out[ev] = np.r_[shift, 0.0]
    return out


def pupil_skin_xy(rig, face_verts: np.ndarray, pupil_px: np.ndarray, eye_centre: np.ndarray) -> np.ndarray | None:
    """(2,) the frontal (x, y) of the skin point that shows face-texture pixel ``pupil_px`` (2,):
    linear interpolation of the head vertices' (x, y) over their texture pixels, among the
    vertices within 3 cm of the eye centre (3,) and in front of it; None outside them."""
    from scipy.interpolate import LinearNDInterpolator

    head = rig.parts["head"].vertices
    hv = np.asarray(face_verts[head], np.float64)
    huv = np.asarray(rig.uv[head], np.float64) * rig.face_texture_size - 0.5
    near = (np.linalg.norm(hv[:, :2] - eye_centre[:2], axis=1) < 0.03) & (hv[:, 2] > eye_centre[2])
    if near.sum() < 4:
        return None
    xy = LinearNDInterpolator(huv[near], hv[near, :2])(pupil_px[None])[0]
    return xy if np.all(np.isfinite(xy)) else None
