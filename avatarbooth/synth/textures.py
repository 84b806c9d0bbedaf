"""The synthetic subject's textures: the face photo warped into the rig's layout, the pupils as
rendered (the truth the IPD is measured against), the texture atlas the DSLR renders sample.
"""
from __future__ import annotations

import numpy as np
from avatarbooth.synth.faces import (FacePhoto, face_texture_from_photo, iris_model_pupils,
                                    layout_points_of_photo_points, photo_warp_maps)
from avatarbooth.synth.subject import Subject

#: per (photo, rig) face textures and pupils, computed once per process
_TEXTURE_CACHE: dict = {}

def _rig_textures(rig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(I_ref, I_mask, body texture) of the rig, decoded once per process."""
    import cv2

    key = ("rig", id(rig), rig.version)
    if key not in _TEXTURE_CACHE:
        ref = rig.reference_texture()
        mask = rig.face_mask()
        body = cv2.imdecode(np.frombuffer(rig.body_texture_png(), np.uint8), cv2.IMREAD_COLOR)
        _TEXTURE_CACHE[key] = (ref, mask, body)
    return _TEXTURE_CACHE[key]


def _face_texture(photo: FacePhoto, rig) -> tuple[np.ndarray, np.ndarray]:
    """The photo's face texture and skin gain, computed once per (photo, rig) per process."""
    key = ("face", photo.source, id(rig), rig.version)
    if key not in _TEXTURE_CACHE:
        ref, mask, _ = _rig_textures(rig)
        _TEXTURE_CACHE[key] = face_texture_from_photo(photo, skin_over_patches(rig, ref), synthesis_mask(rig, mask),
                                                      rig.p_ref)
    return _TEXTURE_CACHE[key]


def photo_pupils_layout_px(photo: FacePhoto, rig) -> np.ndarray | None:
    """(2, 2) face-texture pixels [subject's right, left] where the photo's pupils land in the
    synthetic face texture (the iris model's pupils, :func:`~avatarbooth.synth.faces.
    iris_model_pupils`, mapped through the exact warp maps of the texture,
    :func:`~avatarbooth.synth.faces.photo_warp_maps`, inverted); None when the pupils cannot be
    found (no iris model, or a pupil outside its eye's landmark box). Cached per photo."""
    key = ("pupils", photo.source, id(rig), rig.version)
    if key not in _TEXTURE_CACHE:
        result = None
        pp = iris_model_pupils(photo.image, photo.points)
        if pp is not None and np.all(np.isfinite(pp)):
            ok = True
            for k, sl in enumerate((slice(36, 42), slice(42, 48))):
                eye = np.asarray(photo.points[sl], np.float64)
                lo, hi = eye.min(0), eye.max(0)
                pad = 0.15 * (hi[0] - lo[0])
                ok &= bool(np.all(pp[k] >= lo - pad) and np.all(pp[k] <= hi + pad))
            if ok:
                maps = photo_warp_maps(photo.points, rig.p_ref, rig.face_texture_size)
                lay = layout_points_of_photo_points(pp, maps)
                if np.all(np.isfinite(lay)):
                    result = lay
        _TEXTURE_CACHE[key] = result
    return _TEXTURE_CACHE[key]


def rendered_pupils(rig, face_verts: np.ndarray, shown_verts: np.ndarray, eye_px: dict[str, np.ndarray],
                    pupils_px: np.ndarray) -> np.ndarray | None:
    """(2, 3) the rendered pupils [subject's right, left] on the shown eyeballs, station frame.

    Each eyeball vertex samples the face texture at ``eye_px`` (:func:`eyeball_layout_px`); the
    renderer interpolates those pixels linearly over each triangle, so the point of the eyeball
    that shows texture pixel ``pupils_px[k]`` is found by barycentric coordinates in the
    forward-facing eyeball triangle (unposed normal and centroid toward +Z of the eye centre)
    whose texture triangle contains it, applied to the shown (posed, scaled) vertices.

    Args:
        face_verts: (V, 3) unposed face mesh (``rig.face_mesh(w)``); shown_verts: (V, 3) the
            subject's vertices as rendered; eye_px: {"eye_right", "eye_left"} -> (n, 2) texture
            pixels of each part's vertices; pupils_px: (2, 2) texture pixels [right, left].
    Returns: (2, 3) float64 metres, or None if a pupil pixel is on no forward-facing triangle.
    """
    F = np.asarray(face_verts, np.float64)
    X = np.asarray(shown_verts, np.float64)
    centres = rig.eye_centers(F)
    out = np.zeros((2, 3))
    for k, name in enumerate(("eye_right", "eye_left")):
        part = rig.parts[name]
        start = part.vertices.start
        tris = np.asarray(part.triangles, np.int64)
        a, b, c = (F[tris[:, i]] for i in range(3))
        n = np.cross(b - a, c - a)
        g = (a + b + c) / 3.0
        front = (np.einsum("ij,ij->i", n, g - centres[k]) > 0) & (g[:, 2] > centres[k][2])
        t = tris[front]
        uv = np.asarray(eye_px[name], np.float64)[t - start]  # (T, 3, 2)
        p = np.asarray(pupils_px[k], np.float64)
        e1, e2, d = uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0], p - uv[:, 0]
        det = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
        with np.errstate(divide="ignore", invalid="ignore"):
            l1 = (d[:, 0] * e2[:, 1] - d[:, 1] * e2[:, 0]) / det
            l2 = (e1[:, 0] * d[:, 1] - e1[:, 1] * d[:, 0]) / det
        bary = np.stack([1 - l1 - l2, l1, l2], 1)
        hit = np.nonzero(np.all(bary >= -1e-9, axis=1) & np.isfinite(det) & (np.abs(det) > 0))[0]
        if not len(hit):
            return None
        j = hit[np.argmax(F[t[hit]].mean(1)[:, 2])]  # the frontmost, should several overlap
        out[k] = bary[j] @ X[t[j]]
    return out


def eyeball_layout_px(rig, face_verts: np.ndarray, eye_verts: dict[str, np.ndarray] | None = None
                      ) -> dict[str, np.ndarray]:
    """Face-texture pixels for the eyeball vertices of one identity, so that the photo's iris
    shows through the eyelids where the photo had it.

    The rig's own eyeball UVs point at its iris discs; a synthetic subject instead gets, for each
    front-facing eyeball vertex, the layout position of the head skin in front of it: the (x, y)
    -> texture map of the head vertices around the eye (linear interpolation over their
    Delaunay triangulation, nearest outside), evaluated at the eyeball vertex's (x, y).

    Args:
        face_verts: (V, 3) the subject's face mesh (unposed, ``rig.face_mesh(w)``).
        eye_verts: {"eye_right", "eye_left"} -> (n, 3) other positions of the eyeball vertices
            (unposed frame) to look the skin up at (default: the face mesh's own).
    Returns: {"eye_left": (n, 2), "eye_right": (n, 2)} texture pixels.
    """
    from scipy.interpolate import LinearNDInterpolator, NearestNDInterpolator

    size = rig.face_texture_size
    head = rig.parts["head"].vertices
    hv = np.asarray(face_verts[head], np.float64)
    huv = np.asarray(rig.uv[head], np.float64) * size - 0.5
    centres = rig.eye_centers(face_verts)
    out = {}
    for name, c in (("eye_right", centres[0]), ("eye_left", centres[1])):
        near = (np.linalg.norm(hv[:, :2] - c[:2], axis=1) < 0.03) & (hv[:, 2] > c[2])
        xy, uv = hv[near, :2], huv[near]
        ev = np.asarray(face_verts[rig.parts[name].vertices] if eye_verts is None else eye_verts[name], np.float64)
        lin = LinearNDInterpolator(xy, uv)(ev[:, :2])
        bad = ~np.all(np.isfinite(lin), axis=1)
        if bad.any():
            lin[bad] = NearestNDInterpolator(xy, uv)(ev[bad, :2])
        out[name] = lin
    return out


def face_holes_in_head(rig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Body-part triangles that the face layout sees inside the face mask (rig 1.0.0 leaves a band
    of chin skin under the lower lip, and the eye sockets, in the body part with body-texture
    UVs): synthetic renders texture them from the face texture like the head skin around them.

    Also the head-part triangles folded over in the layout (under the chin): they would show the
    lips' texels again, so they get plain skin.

    Returns (indices into the body part's triangles, source vertex of each duplicated vertex,
    face-texture pixels of the duplicated vertices), then the same three for the hidden head
    triangles.
    """
    key = ("holes", id(rig), rig.version)
    if key in _TEXTURE_CACHE:
        return _TEXTURE_CACHE[key]
    from avatarbooth.rig.face_holes import face_hole_triangles

    picked, src, px = face_hole_triangles(rig)
    head_t = np.asarray(rig.parts["head"].triangles)
    # head skin whose layout triangle is folded over (under the chin, behind the jaw) shares texels
    # with the lips and chin in front of it: give it plain skin (the painted-over teeth patch)
    uvp = np.asarray(rig.uv, np.float64)[head_t]
    e1, e2 = uvp[:, 1] - uvp[:, 0], uvp[:, 2] - uvp[:, 0]
    area = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    hidden = np.nonzero(np.sign(area) != np.sign(np.median(area)))[0]
    patches = ((getattr(rig, "meta", None) or {}).get("face_layout") or {}).get("patches") or {}
    if "teeth" in patches and len(hidden):
        x, y, w, h = patches["teeth"]
        hsrc = np.unique(head_t[hidden])
        hpx = np.tile([x + w / 2.0, y + h / 2.0], (len(hsrc), 1))
    else:
        hidden, hsrc, hpx = np.zeros(0, int), np.zeros(0, int), np.zeros((0, 2))
    _TEXTURE_CACHE[key] = (picked, src, px, hidden, hsrc, hpx)
    return _TEXTURE_CACHE[key]


def render_mesh(rig, subject: Subject, atlas_px: np.ndarray, shade: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The mesh the DSLRs see: the subject's parts, with the face holes of
    :func:`face_holes_in_head` re-textured from the face texture (their vertices duplicated).

    Returns verts (V', 3), triangles (T, 3), atlas pixels (V', 2), shading (V',)."""
    picked, src, px, hidden, hsrc, hpx = face_holes_in_head(rig)
    V = len(subject.verts)
    tris = [t for n, t in subject.triangles.items() if n not in ("body", "head")]
    extra_src, extra_px = [], []

    def remap_part(part_tris, sel, srcs, pxs):
        if part_tris is None:
            return
        if not len(sel):
            tris.append(part_tris)
            return
        keep = np.ones(len(part_tris), bool)
        keep[sel] = False
        offset = V + sum(len(e) for e in extra_src)
        remap = np.full(V, -1)
        remap[srcs] = offset + np.arange(len(srcs))
        tris.extend([part_tris[keep], remap[part_tris[sel]]])
        extra_src.append(srcs)
        extra_px.append(pxs)

    remap_part(subject.triangles.get("body"), picked, src, px)
    remap_part(subject.triangles.get("head"), hidden, hsrc, hpx)
    if extra_src:
        es = np.concatenate(extra_src)
        verts = np.concatenate([subject.verts, subject.verts[es]])
        uv = np.concatenate([atlas_px, np.concatenate(extra_px)])
        sh = np.concatenate([shade, shade[es]])
    else:
        verts, uv, sh = subject.verts, atlas_px, shade
    return verts, np.concatenate(tris).astype(np.int32), uv, sh


def skin_over_patches(rig, reference: np.ndarray) -> np.ndarray:
    """I_ref with its teeth and tongue patches painted over with the reference skin colour.

    Rig 1.0.0's head UVs below the chin overlap those patches (the neck would show a pink
    tongue stripe); a synthetic subject's mouth is closed, so the patches are not needed, and the
    painted-over teeth patch serves as plain skin for head skin hidden from the layout."""
    patches = ((getattr(rig, "meta", None) or {}).get("face_layout") or {}).get("patches") or {}
    if not patches:
        return reference
    out = reference.copy()
    skin = np.median(reference[: reference.shape[0] // 8].reshape(-1, 3), axis=0)  # the scalp's skin
    for x, y, w, h in patches.values():
        out[int(y):int(y + h), int(x):int(x + w)] = skin
    return out


def synthesis_mask(rig, mask: np.ndarray) -> np.ndarray:
    """I_mask with its eye holes filled (the photo's eyes are wanted on a synthetic head)."""
    import cv2

    fill = np.zeros(mask.shape, np.uint8)
    for sl in (slice(36, 42), slice(42, 48)):
        pts = np.round(rig.p_ref[sl]).astype(np.int32)
        cv2.fillConvexPoly(fill, cv2.convexHull(pts), 255)
    r = max(3, int(0.03 * mask.shape[0]))
    fill = cv2.dilate(fill, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1)))
    fill = cv2.GaussianBlur(fill.astype(np.float32) / 255.0, (0, 0), r / 2.0)
    return np.maximum(mask, fill)


def texture_atlas(rig, face_tex: np.ndarray, skin_gain: np.ndarray,
                  face_uv_px: dict[str, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """One atlas for a single rasterization pass: face texture at (0, 0), body texture to its
    right (tinted by ``skin_gain``), and per-vertex atlas pixel coordinates (V, 2).

    Parts of material "face" and "eye" sample the face texture, "body" the body texture (the rig
    note: eyeball UVs point into the face texture)."""
    _, _, body = _rig_textures(rig)
    fh, fw = face_tex.shape[:2]
    bh, bw = body.shape[:2]
    atlas = np.zeros((max(fh, bh), fw + bw, 3), np.uint8)
    atlas[:fh, :fw] = face_tex
    atlas[:bh, fw:] = np.clip(body.astype(np.float32) * skin_gain.astype(np.float32), 0, 255).astype(np.uint8)
    uv = np.asarray(rig.uv, np.float64)
    px = np.zeros_like(uv)
    for part in rig.parts.values():
        s = part.vertices
        if part.material == "body":
            px[s, 0] = uv[s, 0] * bw - 0.5 + fw
            px[s, 1] = uv[s, 1] * bh - 0.5
        elif face_uv_px is not None and part.name in face_uv_px:
            px[s] = face_uv_px[part.name]
        else:
            px[s, 0] = uv[s, 0] * fw - 0.5
            px[s, 1] = uv[s, 1] * fh - 0.5
    return atlas, px
