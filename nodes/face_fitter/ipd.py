"""Interpupillary distance estimates (paper §5.2, last paragraph); docs/FACE_FIT.md compares them.
"""
from __future__ import annotations

import numpy as np

from .eq2 import LEFT_EYE, RIGHT_EYE


def ipd_from_landmarks_mm(q: np.ndarray) -> float:
    """The paper's IPD (§5.2): distance between the mean 3-D landmarks of the two eyes, mm."""
    return 1000.0 * float(np.linalg.norm(q[RIGHT_EYE].mean(0) - q[LEFT_EYE].mean(0)))


def eye_centers_of_weights(rig, w: np.ndarray) -> np.ndarray:
    """(2, 3) eyeball centres [right, left] of the rig at weights w (rig frame), blending only the
    eyeball vertices when the rig exposes them."""
    w = np.asarray(w, np.float32)
    idx = getattr(rig, "eye_vertices", None)
    if isinstance(idx, dict) and "left" in idx and "right" in idx:
        sel = np.concatenate([np.asarray(idx["right"]), np.asarray(idx["left"])])
        verts = np.array(rig.neutral, np.float32, copy=True)
        verts[sel] += np.tensordot(w, rig.face_deltas[:, sel], 1)
        return np.asarray(rig.eye_centers(verts), np.float64)
    return np.asarray(rig.eye_centers(rig.face_mesh(w)), np.float64)


def ipd_from_eyeballs_mm(rig, w: np.ndarray) -> float:
    """IPD as the distance between the fitted rig's eyeball centres, mm."""
    c = eye_centers_of_weights(rig, w)
    return 1000.0 * float(np.linalg.norm(c[0] - c[1]))




# ------------------------------------------------------------------ far PD (the headset's IPD)

#: distance from an eye's centre of rotation to the entrance pupil (the pupil as a camera sees
#: it through the cornea), metres: the centre of rotation lies ≈ 13.5 mm behind the corneal apex
#: (Fry & Hill 1962) and the entrance pupil ≈ 3.0 mm behind it (Gullstrand's schematic eye), so
#: ≈ 10.5 mm. An error of 2 mm here changes the far PD by 2·0.002·sin θ ≈ 0.06 mm at 2 m.
PUPIL_TO_ROTATION_CENTRE_M = 0.0105


def fixation_point(calibration) -> np.ndarray:
    """(3,) the point the subject fixates, station metres: the midpoint of the two DSLRs' centres
    (the subject is asked to look at the cameras; the point's height does not change the
    horizontal vergence). ``calibration``: a :class:`avatarbooth.cameras.Calibration` or its dict."""
    from avatarbooth.cameras import Calibration

    cal = calibration if isinstance(calibration, Calibration) else Calibration.from_dict(calibration)
    return 0.5 * (np.asarray(cal.c1.center, np.float64) + np.asarray(cal.c2.center, np.float64))


def rotation_centres_of_fixating_pupils(pupils: np.ndarray, target: np.ndarray,
                                        pupil_radius_m: float = PUPIL_TO_ROTATION_CENTRE_M,
                                        iterations: int = 4) -> np.ndarray:
    """(2, 3) the eyes' centres of rotation C_k behind pupils P_k that fixate ``target`` T.

    Each eye turns about its centre of rotation so that its visual axis passes through T; the
    entrance pupil sits ``pupil_radius_m`` = r in front of the centre along that axis:

        P_k = C_k + r · (T − C_k) / ‖T − C_k‖,

    solved for C_k by fixed-point iteration from C_k = P_k (r ≪ ‖T − C_k‖: the contraction factor
    is r / ‖T − C‖ ≈ 0.005 at 2 m, so 4 iterations are exact to far below a micrometre).

    Args:
        pupils: (2, 3) triangulated pupil centres [right, left], station metres.
        target: (3,) fixation point, station metres.
    Returns: (2, 3) float64 metres.
    """
    P = np.asarray(pupils, np.float64).reshape(2, 3)
    T = np.asarray(target, np.float64).reshape(3)
    C = P.copy()
    for _ in range(int(iterations)):
        d = T - C
        C = P - pupil_radius_m * d / np.linalg.norm(d, axis=1, keepdims=True)
    return C


def far_pd_mm(pupils: np.ndarray, target: np.ndarray, left_right_axis: np.ndarray,
              pupil_radius_m: float = PUPIL_TO_ROTATION_CENTRE_M) -> float:
    """The far PD, mm: the distance between the eyes' centres of rotation along the head's
    left-right axis, which equals the pupils' distance with the gaze at infinity (eyes parallel)
    and is what a headset's lens separation must match.

    In the booth the subject fixates the cameras ≈ 2 m away, so each eye is turned inward by
    θ_k = atan(x_k / D) (x_k ≈ 32 mm the eye's lateral offset from the target, D the distance)
    and its pupil sits r·sin θ_k ≈ 0.17 mm nasal of where it would be with the gaze at infinity:
    the triangulated pupils' distance is short of the far PD by ≈ 2 r sin θ (≈ 0.34 mm at 2 m,
    ≈ 0.67 mm at 1 m). Undoing the vergence exactly (:func:`rotation_centres_of_fixating_pupils`)
    rather than adding that constant keeps the correction right for any head position and
    camera distance. The distance is measured along ``left_right_axis`` (the fitted head's +x in
    the station frame): triangulation noise in depth (≈ 8× the lateral noise with the DSLRs'
    vertical baseline) then does not inflate it.

    The photographed pupil is the entrance pupil, on the visual axis to within angle κ (≈ 5°,
    the pupil centre's decentration); κ displaces both pupils alike at near and far fixation and
    no photo shows it, so this model, like an optician's pupillometer, leaves it out.

    Args:
        pupils: (2, 3) triangulated pupils [right, left], station metres; target: (3,) the
            fixation point; left_right_axis: (3,) unit vector.
    """
    C = rotation_centres_of_fixating_pupils(pupils, target, pupil_radius_m)
    axis = np.asarray(left_right_axis, np.float64).reshape(3)
    return 1000.0 * abs(float((C[1] - C[0]) @ (axis / np.linalg.norm(axis))))


#: the iris model's pupil-centre noise, px of the 18 MP DSLR photos: the triangulated pupils' IPD
#: erred by ±0.40 mm (sd) against the rendered pupils on 40 held-out synthetic captures
#: (docs/FACE_FIT.md), which :func:`far_pd_uncertainty_mm` reproduces at 2.5 px (Z ≈ 1.9 m,
#: f ≈ 12,786 px, two views)
PUPIL_PIXEL_SIGMA = 2.5
#: spread of the distance from the centre of rotation to the entrance pupil between people, m
PUPIL_RADIUS_SIGMA_M = 0.001


def far_pd_uncertainty_mm(pupils: np.ndarray, cameras, target: np.ndarray | None = None,
                          pixel_sigma: float = PUPIL_PIXEL_SIGMA,
                          radius_sigma_m: float = PUPIL_RADIUS_SIGMA_M) -> float:
    """One standard deviation of :func:`far_pd_mm`, mm, from the stereo geometry.

    A pupil found with ``pixel_sigma`` px of noise in a camera at depth Z_k (the pupil's depth in
    that camera) with focal length f_k is off laterally by σ_k = pixel_sigma · Z_k / f_k; the
    triangulation from both views averages them, σ_X = (Σ_k σ_k⁻²)^(−1/2) (lateral noise; the
    depth noise does not enter the IPD measured along the head axis). The IPD is a difference of
    two pupils: σ² = σ_X,right² + σ_X,left²; the vergence correction 2 r sin θ adds
    (2 sin θ · σ_r)² for the spread σ_r of the pupil-to-rotation-centre distance r.

    Args:
        pupils: (2, 3) station metres; cameras: the DSLR :class:`~avatarbooth.cameras.Camera`\\ s;
        target: (3,) the fixation point (None: no vergence term).
    """
    P = np.asarray(pupils, np.float64).reshape(2, 3)
    var = 0.0
    for X in P:
        inv = 0.0
        for cam in cameras:
            z = float(cam.to_camera(X[None])[0, 2])
            inv += (cam.focal_px / (pixel_sigma * max(z, 1e-6))) ** 2
        var += 1.0 / inv
    if target is not None:
        d = float(np.linalg.norm(np.asarray(target, np.float64) - P.mean(0)))
        half = 0.5 * float(np.linalg.norm(P[1] - P[0]))
        var += (2.0 * np.sin(np.arctan2(half, d)) * radius_sigma_m) ** 2
    return 1000.0 * float(np.sqrt(var))
