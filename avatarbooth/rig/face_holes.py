"""Body skin that shows through the head's openings (eye sockets, nostrils, mouth corners, a band
under the lower lip): the rig keeps it in the body part with body-texture UVs, so a consumer would
see the template's toned skin as pale rims inside the photo's face. These triangles are drawn with
the face texture instead, their vertices given the face layout's projection (§4.1) as texture
coordinates — the same texels the head skin around them shows."""
from __future__ import annotations

import weakref

import numpy as np

_CACHE: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def layout_camera(rig):
    """The rig's face-texture layout as a pinhole camera (rig.json "face_layout": a virtual camera
    ``distance`` in front of ``origin`` with focal ``focal`` px, principal point (cx, cy)), or None."""
    from avatarbooth.cameras import Camera

    lay = (getattr(rig, "meta", None) or {}).get("face_layout")
    if not lay:
        return None
    size = rig.face_texture_size
    K = np.array([[lay["focal"], 0, lay["cx"]], [0, lay["focal"], lay["cy"]], [0, 0, 1.0]])
    R = np.diag([1.0, -1.0, -1.0])
    centre = np.asarray(lay["origin"], float) + [0, 0, lay["distance"]]
    return Camera((size, size), K, np.zeros(5), R, -R @ centre, "layout")


def face_hole_triangles(rig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The body-part triangles inside the face in the layout (mask > 0.3, within the hull of the jaw
    and brows, above the chin; on the mid identity the layout was made on): those it sees where the
    head part does not cover it, and those whose corners all project there where the head part does not cover the layout.

    Returns (indices into ``rig.parts["body"].triangles`` (T,), their vertices (global ids, (n,)),
    the face-texture pixels of those vertices (n, 2)); empty arrays for a rig without a layout.
    Cached per rig."""
    try:
        if rig in _CACHE:
            return _CACHE[rig]
    except TypeError:
        pass
    out = _face_hole_triangles(rig)
    try:
        _CACHE[rig] = out
    except TypeError:
        pass
    return out


def _face_hole_triangles(rig):
    import cv2

    from avatarbooth.render import rasterize_attributes

    empty = (np.zeros(0, int), np.zeros(0, int), np.zeros((0, 2)))
    cam = layout_camera(rig)
    if cam is None or "body" not in rig.parts or "head" not in rig.parts:
        return empty
    body_t = np.asarray(rig.parts["body"].triangles)
    head_t = np.asarray(rig.parts["head"].triangles)
    # the layout is designed on the mid identity (every face weight 0.5, head size included)
    neutral = np.asarray(rig.face_mesh(np.full(len(rig.face_names), 0.5)), np.float64)
    # where the head part covers the layout (its own z-buffer) ...
    _, head_depth = rasterize_attributes(cam, neutral, head_t, None)
    covered = head_depth < 0.999 * 100.0
    # ... and which body triangle is in front at every layout pixel (body alone: the body part also
    # holds a copy of the face skin that coincides with the head part at w = 0)
    verts = neutral[body_t.reshape(-1)]
    ids = np.repeat(np.arange(len(body_t)) + 1, 3).astype(np.float64) / (len(body_t) + 1)
    attr, _ = rasterize_attributes(cam, verts, np.arange(len(verts)).reshape(-1, 3), ids[:, None])
    tid = np.round(attr[..., 0] * (len(body_t) + 1)).astype(int) - 1
    hull = np.zeros(covered.shape, np.uint8)  # the face proper: inside the jaw line and brows
    cv2.fillConvexPoly(hull, cv2.convexHull(np.round(rig.p_ref[:27]).astype(np.int32)), 1)
    inside = (rig.face_mask() > 0.3) & (hull > 0)
    seen = inside & ~covered & (tid >= 0)
    picked = np.unique(tid[seen])
    # and the slivers the layout sees edge-on (between the lids and the eyeball, inside the lips):
    # every body triangle whose corners all project inside the face; those coinciding with the
    # head skin show the same texels as the head skin there
    corners = cam.project(verts).reshape(-1, 3, 2)
    ij = np.clip(np.round(corners).astype(int), 0, inside.shape[0] - 1)
    within = inside[ij[..., 1], ij[..., 0]].all(axis=1)
    picked = np.union1d(picked, np.nonzero(within)[0])
    # only skin above the chin (landmark 8): the neck below a small neutral head is also in view
    chin_y = float(neutral[rig.landmark_vertices[8], 1])
    picked = picked[(neutral[body_t[picked], 1] > chin_y + 0.002).all(axis=1)]
    src = np.unique(body_t[picked])
    return picked, src, cam.project(neutral[src])
