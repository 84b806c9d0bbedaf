"""The pupil of a synthetic eye: the centre of the iris as it is painted on the eyeball.

The face photo's iris reaches the eyeball through two piecewise-linear maps (the photo warped
onto the layout by its 68 landmarks, then the layout looked up at each eyeball vertex through
the head skin in front of it, :func:`~avatarbooth.synth.textures.eyeball_layout_px`) and is seen
on a sphere. Both maps are linear only per triangle, so the painted iris is not the photo's
iris moved rigidly: measured with dots painted at the iris model's centre and at its four rim
points (seed 11, head hidden), the painted rim's centre lies 0.3–0.6 mm outward of the painted
centre pixel, and the iris model on the DSLR renders finds the pupil where the rim says
(0.2–0.25 mm outward per eye and view on 20 captures: a +0.45 mm wider triangulated IPD). A
camera, like the iris model, sees the iris's rim (the limbus) and its centre; the truth's pupil
is therefore the centre of the painted rim, not where the photo's centre pixel happened to land.

:func:`painted_iris_centres` maps the photo's four rim points onto the shown eyeballs
(:func:`~avatarbooth.synth.textures.rendered_pupils` does it for any texture pixels) and takes
the point of the eyeball's sphere in the direction of their mean from the eyeball's centre.
"""
from __future__ import annotations

import numpy as np


def photo_iris_rims_px(photo) -> np.ndarray | None:
    """(2, 4, 2) the four rim points of each iris [subject's right, left] in the face photo,
    pixels, from the MediaPipe iris model (the one that places the photo's pupils); None when it
    cannot be loaded."""
    from avatarbooth.nodes.landmark_detector.backends import LandmarkError
    from avatarbooth.nodes.landmark_detector.iris import get_iris_model

    try:
        model = get_iris_model()
    except LandmarkError:
        return None
    p = np.asarray(photo.points, np.float64)
    # a frontal studio photo: MediaPipe's own crop between its corners, the rims the painted-dot
    # measurement above was made with (re-centring the crop on the iris, as the detector does on
    # the DSLR photos, moves these rims; on seed 11 it widened the far-PD errors, mean 0.29 -> 0.40 mm)
    return np.stack([model.iris(photo.image, p[36], p[39], flip=False, recentre=0)[1:5],
                     model.iris(photo.image, p[45], p[42], flip=True, recentre=0)[1:5]])


def rims_layout_px(photo, rig) -> np.ndarray | None:
    """(2, 4, 2) the photo's iris rim points in the face-texture layout (through the warp maps
    the texture was made with, inverted); None where one cannot be placed."""
    from avatarbooth.synth.faces import layout_points_of_photo_points, photo_warp_maps

    rims = photo_iris_rims_px(photo)
    if rims is None:
        return None
    maps = photo_warp_maps(photo.points, rig.p_ref, rig.face_texture_size)
    lay = layout_points_of_photo_points(rims.reshape(8, 2), maps)
    return None if not np.all(np.isfinite(lay)) else lay.reshape(2, 4, 2)


def painted_iris_centres(rig, face_verts: np.ndarray, shown_verts: np.ndarray, eye_px: dict[str, np.ndarray],
                         rims_px: np.ndarray, centres: np.ndarray, pupils: np.ndarray) -> np.ndarray:
    """(2, 3) the centres of the irises as painted on the shown eyeballs, station metres: the mean
    of the four rim points mapped onto the eyeballs, pushed out from the eyeball ``centres`` to
    the distance of the painted ``pupils`` (the sphere the iris is painted on). Where a rim
    point lands on no front-facing eyeball triangle, that eye keeps its ``pupils`` point.

    Args:
        face_verts: (V, 3) unposed face mesh; shown_verts: (V, 3) as rendered; eye_px: the
            eyeballs' texture pixels; rims_px: (2, 4, 2) layout pixels of the rims;
            centres, pupils: (2, 3) eyeball centres and painted pupils, station metres.
    """
    from avatarbooth.synth.textures import rendered_pupils

    out = np.array(pupils, np.float64, copy=True)
    pts = []
    for j in range(4):
        q = rendered_pupils(rig, face_verts, shown_verts, eye_px, rims_px[:, j])
        if q is None:
            return out
        pts.append(q)
    rim = np.mean(pts, axis=0)  # (2, 3)
    for k in range(2):
        c = np.asarray(centres[k], np.float64)
        r = float(np.linalg.norm(out[k] - c))
        d = rim[k] - c
        out[k] = c + r * d / np.linalg.norm(d)
    return out
