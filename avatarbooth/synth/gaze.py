"""Where the synthetic subject looks, and the shape of its eyes (truth for the far PD).

A real subject in the booth fixates the cameras about 2 m away, so each eye turns inward about
its centre of rotation; a headset needs the distance between those centres (the far PD, the
pupils' distance with the gaze at infinity). The synthesizer therefore turns each rendered
eyeball about its centre so that its pupil lies on the line from the centre to a fixation point
between the two DSLRs (``gaze="camera"``), or straight ahead of the head (``gaze="parallel"``),
and records the centres' distance as the IPD truth. :class:`EyeModel` changes the eye itself
(eyeball radius, iris size, a corneal bulge in front of the pupil) so that an IPD estimator can
be checked on eyes other than the rig's.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

GAZES = ("camera", "parallel")


@dataclass(frozen=True)
class EyeModel:
    """Changes to the rig's eyes.

    Attributes:
        eyeball_scale: eyeball radius factor about its centre (1 = the rig's).
        iris_scale: apparent iris (and pupil) diameter factor: the eyeball's texture is
            magnified about the pupil by this much.
        cornea_bulge_mm: how far the cornea bulges in front of the eyeball sphere at the pupil,
            mm, falling to 0 at ``cornea_half_angle_deg`` from the gaze axis.
        cornea_half_angle_deg: angular radius of the corneal cap.
    """

    eyeball_scale: float = 1.0
    iris_scale: float = 1.0
    cornea_bulge_mm: float = 0.0
    cornea_half_angle_deg: float = 40.0

    def is_default(self) -> bool:
        return self == EyeModel()

    def to_json(self) -> dict:
        return {"eyeball_scale": self.eyeball_scale, "iris_scale": self.iris_scale,
                "cornea_bulge_mm": self.cornea_bulge_mm, "cornea_half_angle_deg": self.cornea_half_angle_deg}


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(3, 3) the smallest rotation taking direction a to direction b (Rodrigues' formula)."""
    a = np.asarray(a, np.float64) / np.linalg.norm(a)
    b = np.asarray(b, np.float64) / np.linalg.norm(b)
    v, c = np.cross(a, b), float(a @ b)
    if np.linalg.norm(v) < 1e-12:
        return np.eye(3)
    K = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + K + K @ K * (1.0 / (1.0 + c))


def head_rotation_of(rig, face_verts: np.ndarray, shown_verts: np.ndarray) -> np.ndarray:
    """(3, 3) rotation of the shown head against the unposed face mesh (Kabsch on the head part's
    vertices; the head is rigid and metric in the synthetic subject)."""
    sel = rig.parts["head"].vertices
    A = np.asarray(face_verts, np.float64)[sel]
    B = np.asarray(shown_verts, np.float64)[sel]
    A, B = A - A.mean(0), B - B.mean(0)
    U, _, Vt = np.linalg.svd(A.T @ B)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    return Vt.T @ D @ U.T


def gaze_directions(centres: np.ndarray, gaze: str, target: np.ndarray, head_rotation: np.ndarray) -> np.ndarray:
    """(2, 3) unit gaze directions of the eyes with ``centres`` (2, 3): toward ``target`` (3,)
    for "camera", the head's forward axis (+z of the rig turned by ``head_rotation``) for
    "parallel"."""
    if gaze == "camera":
        d = np.asarray(target, np.float64)[None, :] - np.asarray(centres, np.float64)
        return d / np.linalg.norm(d, axis=1, keepdims=True)
    if gaze == "parallel":
        f = np.asarray(head_rotation, np.float64) @ np.array([0.0, 0.0, 1.0])
        return np.tile(f / np.linalg.norm(f), (2, 1))
    raise ValueError(f"gaze must be one of {', '.join(GAZES)}, got {gaze!r}")


def pose_eyes(rig, shown_verts: np.ndarray, centres: np.ndarray, pupils: np.ndarray, directions: np.ndarray,
              eye_model: EyeModel = EyeModel()) -> tuple[np.ndarray, np.ndarray]:
    """Turn each eyeball about its centre so that its pupil looks along ``directions``, then
    apply ``eye_model``'s radius and corneal bulge.

    Args:
        shown_verts: (V, 3) the subject's vertices, station metres; centres: (2, 3) eyeball
            centres [right, left]; pupils: (2, 3) the pupils as rendered on the unturned eyeballs;
            directions: (2, 3) unit gaze directions.
    Returns: (new vertices (V, 3), the turned pupils (2, 3) metres, the two (3, 3) turns).
    """
    X = np.array(shown_verts, np.float64, copy=True)
    out = np.zeros((2, 3))
    turns = []
    cos_cap = np.cos(np.radians(eye_model.cornea_half_angle_deg))
    for k, name in enumerate(("right", "left")):
        sel = np.asarray(rig.eye_vertices[name])
        c = np.asarray(centres[k], np.float64)
        p0 = np.asarray(pupils[k], np.float64) - c
        d = np.asarray(directions[k], np.float64)
        Q = rotation_between(p0, d)
        turns.append(Q)
        V = (X[sel] - c) @ Q.T * eye_model.eyeball_scale
        if eye_model.cornea_bulge_mm:
            r = np.linalg.norm(V, axis=1, keepdims=True)
            cosa = (V @ d)[:, None] / np.maximum(r, 1e-12)
            bump = np.clip((cosa - cos_cap) / (1.0 - cos_cap), 0.0, 1.0) ** 2
            V = V * (1.0 + eye_model.cornea_bulge_mm * 1e-3 * bump / np.maximum(r, 1e-12))
        X[sel] = c + V
        out[k] = c + d * (np.linalg.norm(p0) * eye_model.eyeball_scale + eye_model.cornea_bulge_mm * 1e-3)
    return X, out, turns


def magnify_iris_px(eye_px: dict[str, np.ndarray], pupils_px: np.ndarray, iris_scale: float) -> dict[str, np.ndarray]:
    """The eyeballs' texture pixels magnified about each pupil pixel by ``iris_scale`` (the
    iris then looks that much larger; the pupil pixel stays where it was)."""
    if iris_scale == 1.0:
        return eye_px
    out = dict(eye_px)
    for k, name in enumerate(("eye_right", "eye_left")):
        p = np.asarray(pupils_px[k], np.float64)
        out[name] = p + (np.asarray(eye_px[name], np.float64) - p) / float(iris_scale)
    return out


def look(rig, subject, face_verts: np.ndarray, pupils: np.ndarray, calibration, gaze: str, eye_model: EyeModel,
         rng: np.random.Generator):
    """The subject (:class:`~avatarbooth.synth.subject.Subject`) with its eyeballs turned to
    ``gaze`` and shaped by ``eye_model``; returns (subject, the pupils as now rendered (2, 3),
    the fixation point (3,) or None for "parallel", {"turns": each eye's (3, 3) turn,
    "gaze_unposed": its gaze direction} in the rig frame). The fixation point is a random point between
    the two DSLRs' centres (the subject is asked to look at the cameras).

    Args:
        face_verts: (V, 3) the unposed face mesh; pupils: (2, 3) the pupils rendered on the
            unturned eyeballs (station metres); calibration: the station's Calibration.
    """
    import dataclasses

    c1, c2 = (np.asarray(calibration.cameras[n].center, np.float64) for n in ("c1", "c2"))
    target = c1 + float(rng.uniform(0.0, 1.0)) * (c2 - c1)
    R_head = head_rotation_of(rig, face_verts, subject.verts)
    dirs = gaze_directions(subject.pupils, gaze, target, R_head)
    verts, turned, turns = pose_eyes(rig, subject.verts, subject.pupils, pupils, dirs, eye_model)
    # the turns and gaze in the unposed (rig) frame: R_head^T Q R_head, R_head^T d
    rig_frame = {"turns": [R_head.T @ Q @ R_head for Q in turns], "gaze_unposed": [R_head.T @ d for d in dirs]}
    return dataclasses.replace(subject, verts=verts), turned, (target if gaze == "camera" else None), rig_frame


#: angular radius about the gaze axis within which the eyeball's texture turns with it (the iris,
#: ≈ 30° on a 12 mm eyeball, and a rim of sclera), and beyond which it stays (lids, corners)
IRIS_FOLLOWS_DEG = (32.0, 42.0)


def turned_eyeballs(rig, face_verts: np.ndarray, turns: dict) -> dict[str, np.ndarray]:
    """{"eye_right", "eye_left"} -> (n, 3) the unposed eyeball vertices turned by each eye's turn
    about its centre (where each vertex ends up, in the rig frame)."""
    F = np.asarray(face_verts, np.float64)
    centres = rig.eye_centers(F)
    return {name: centres[k] + (F[rig.parts[name].vertices] - centres[k]) @ np.asarray(turns["turns"][k]).T
            for k, name in enumerate(("eye_right", "eye_left"))}


def iris_follows_gaze(rig, face_verts: np.ndarray, eye_px: dict[str, np.ndarray], turns: dict,
                      static_px: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The eyeballs' texture pixels once turned. Near the gaze axis (the iris) a vertex keeps its
    own pixel, so the iris turns with the eyeball; far from it the vertex, now at Q·v, shows the
    skin in front of Q·v (``static_px``: the layout lookup at :func:`turned_eyeballs`), so the
    photo's lids and eye corners painted on the eyeball stay where the lids are. A linear blend
    between the radii of :data:`IRIS_FOLLOWS_DEG`."""
    F = np.asarray(face_verts, np.float64)
    centres = rig.eye_centers(F)
    c0, c1 = np.cos(np.radians(IRIS_FOLLOWS_DEG))
    out = dict(eye_px)
    for k, name in enumerate(("eye_right", "eye_left")):
        V = (F[rig.parts[name].vertices] - centres[k]) @ np.asarray(turns["turns"][k]).T
        d = np.asarray(turns["gaze_unposed"][k], np.float64)
        cosb = (V @ d) / np.maximum(np.linalg.norm(V, axis=1), 1e-12)
        w = np.clip((cosb - c1) / (c0 - c1), 0.0, 1.0)[:, None]
        out[name] = w * np.asarray(eye_px[name], np.float64) + (1 - w) * np.asarray(static_px[name], np.float64)
    return out
