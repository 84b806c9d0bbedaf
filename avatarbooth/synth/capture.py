"""Synthetic captures in the recording format, with ground truth (paper §3; DESIGN.md).

One capture = a synthetic subject (:mod:`avatarbooth.synth.subject`) with a real face photo
mapped onto its head (:mod:`avatarbooth.synth.faces`), imaged by a jittered synthetic station
(:mod:`avatarbooth.synth.station`):

- ``c1.jpg`` / ``c2.jpg``: 3456×5184 colour renders (the head region is rendered, textured and
  Lambert-lit by the two soft boxes at ±45°; the rest is a flat backdrop), with lens blur, sensor
  noise and JPEG compression (quality 92);
- ``depth.png``: the subject's depth in front of a wall and the floor, Kinect-v2-like: Gaussian
  noise σ = 1.5 mm · (z / 1 m)², flying pixels at silhouette edges, ≈1 % missing readings,
  nothing beyond 4.5 m; ``background.png``: the same plate alone with fresh noise;
- ``truth.json``: height (top of head over the floor), IPD (the far PD: the distance between the
  eyeballs' centres, which are their centres of rotation; the eyeballs are turned so that the
  pupils fixate a point between the DSLRs or look straight ahead, :mod:`avatarbooth.synth.gaze`;
  the turned pupils' distance is ``ipd_mm_pupils_rendered``, the pupils where the photo had them,
  found by the iris model and mapped through the photo→texture warp and the eyeballs' texture
  coordinates onto the eyeball surfaces, :func:`rendered_pupils`, ``ipd_mm_pupils_photo``), gender, face and body weights, the
  68 landmark vertices.

Every random draw comes from ``numpy.random.default_rng([seed, index])``: a capture depends only
on the seed and its index.
"""
from __future__ import annotations

import datetime as _dt
import time
from dataclasses import dataclass

import numpy as np

from avatarbooth.cameras import Calibration, Camera
from avatarbooth.recording import Capture
from avatarbooth.render import Roi, lambert_shading, projected_roi, render_depth, render_textured, vertex_normals
from avatarbooth.synth.gaze import EyeModel, iris_follows_gaze, look, magnify_iris_px, turned_eyeballs
from avatarbooth.synth.faces import (FacePhoto, face_texture_from_photo, iris_model_pupils,
                                    layout_points_of_photo_points, photo_warp_maps)
from avatarbooth.synth.station import scaled_camera, station_calibration
from avatarbooth.synth.subject import Subject, make_subject

JPEG_QUALITY = 92
KINECT_RANGE_M = (0.5, 4.5)
BASE_TIME = _dt.datetime(2026, 1, 1, 9, 0, 0, tzinfo=_dt.timezone.utc)


@dataclass
class SynthOptions:
    """Knobs of the synthesizer.

    Attributes:
        dslr_scale: resolution factor of the DSLR images (1.0 = the real 18 MP; tests use less).
        wall_m: distance of the back wall from the depth sensor, metres (jittered ±0.2 m).
        missing: fraction of missing depth readings.
        flying: fraction of silhouette-edge pixels that become flying pixels.
        jpeg_quality: JPEG quality of the DSLR images.
        same_station: one jittered station for every capture of a seed (a real booth), instead
            of a freshly jittered station per capture.
        gaze: "camera" (the eyes fixate a point between the DSLRs) or "parallel" (straight
            ahead, the gaze at infinity); :mod:`avatarbooth.synth.gaze`.
        eye_model: eyeball radius, iris size and corneal bulge (:class:`~avatarbooth.synth.gaze.EyeModel`).
        depth_noise: "basic" (Gaussian noise, random dropouts, flying pixels) or "kinect_v2"
            (:mod:`avatarbooth.synth.depth_noise`: holes, wider flying pixels, multipath, floor tilt).
        photo_shape: the subject's face shape follows the face photo's landmarks
            (:func:`avatarbooth.synth.photo_shape.photo_face_weights`, jittered a little) instead
            of uniformly random face weights, so the rendered subject looks like the person.
    """

    dslr_scale: float = 1.0
    wall_m: float = 3.5
    missing: float = 0.01
    flying: float = 0.5
    jpeg_quality: int = JPEG_QUALITY
    same_station: bool = False
    gaze: str = "camera"
    depth_noise: str = "basic"
    eye_model: EyeModel = EyeModel()
    photo_shape: bool = False


# ---------------------------------------------------------------------------- textures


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


def layout_camera(rig) -> Camera | None:
    """The rig's face-texture layout as a pinhole camera (rig.json "face_layout": a virtual camera
    ``distance`` in front of ``origin`` with focal ``focal`` px, principal point (cx, cy))."""
    lay = (getattr(rig, "meta", None) or {}).get("face_layout")
    if not lay:
        return None
    size = rig.face_texture_size
    K = np.array([[lay["focal"], 0, lay["cx"]], [0, lay["focal"], lay["cy"]], [0, 0, 1.0]])
    R = np.diag([1.0, -1.0, -1.0])
    centre = np.asarray(lay["origin"], float) + [0, 0, lay["distance"]]
    return Camera((size, size), K, np.zeros(5), R, -R @ centre, "layout")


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
    from avatarbooth.render import rasterize_attributes

    empty = (np.zeros(0, int), np.zeros(0, int), np.zeros((0, 2))) * 2
    cam = layout_camera(rig)
    if cam is None:
        _TEXTURE_CACHE[key] = empty
        return empty
    body_t = np.asarray(rig.parts["body"].triangles)
    head_t = np.asarray(rig.parts["head"].triangles)
    neutral = np.asarray(rig.neutral, np.float64)
    # where the head part covers the layout (its own z-buffer) ...
    _, head_depth = rasterize_attributes(cam, neutral, head_t, None)
    covered = head_depth < 0.999 * 100.0
    # ... and which body triangle is in front at every layout pixel (body alone: the body part also
    # holds a copy of the face skin that coincides with the head part at w = 0)
    verts = neutral[body_t.reshape(-1)]
    ids = np.repeat(np.arange(len(body_t)) + 1, 3).astype(np.float64) / (len(body_t) + 1)
    attr, _ = rasterize_attributes(cam, verts, np.arange(len(verts)).reshape(-1, 3), ids[:, None])
    tid = np.round(attr[..., 0] * (len(body_t) + 1)).astype(int) - 1
    import cv2

    hull = np.zeros(covered.shape, np.uint8)  # the face proper: inside the jaw line and brows
    cv2.fillConvexPoly(hull, cv2.convexHull(np.round(rig.p_ref[:27]).astype(np.int32)), 1)
    seen = (rig.face_mask() > 0.3) & (hull > 0) & ~covered & (tid >= 0)
    picked = np.unique(tid[seen])
    # only skin above the chin (landmark 8): the neck below a small neutral head is also in view
    chin_y = float(neutral[rig.landmark_vertices[8], 1])
    picked = picked[(neutral[body_t[picked], 1] > chin_y + 0.002).all(axis=1)]
    src = np.unique(body_t[picked])
    px = cam.project(neutral[src])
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


# ---------------------------------------------------------------------------- DSLR images


def soft_box_shading(subject: Subject, rig, normals: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(V,) Lambert shading by the four soft boxes of paper §3.1 (two each side at ±45°, 50 cm
    from the subject, approximated as two area lights at face height) plus an ambient term."""
    head = subject.verts[rig.parts["head"].vertices]
    c = head.mean(axis=0)
    lights = np.array([[np.sin(np.pi / 4), 0.1, np.cos(np.pi / 4)], [-np.sin(np.pi / 4), 0.1, np.cos(np.pi / 4)]])
    inten = 0.45 * (1 + rng.uniform(-0.08, 0.08, 2))
    ambient = 0.36 + rng.uniform(-0.03, 0.03)
    del c
    return lambert_shading(normals, lights, inten, ambient)


def behind_face_bias(camera: Camera, verts: np.ndarray, rig, bias_m: float = 0.015) -> np.ndarray:
    """A depth bias for the rig's body-part triangles inside the head (the back of the skull and
    the mouth cavity, which for some identities pokes through the chin skin): their vertices are
    moved ``bias_m`` farther along their camera rays, so the image positions are unchanged and the
    face-textured head skin wins every depth test it should."""
    hw = np.asarray(getattr(rig, "head_weight", np.zeros(len(rig.neutral))))
    sel = np.zeros(len(verts), bool)
    sel[rig.parts["body"].vertices] = True
    sel[: len(hw)] &= hw > 0.5
    sel[len(hw):] = False  # duplicated face-hole vertices are face skin
    out = np.array(verts, np.float64, copy=True)
    ray = out[sel] - camera.center
    out[sel] += bias_m * ray / np.linalg.norm(ray, axis=1, keepdims=True)
    return out


def dslr_roi(camera: Camera, subject: Subject, rig) -> Roi:
    """The head region of a DSLR image: the head's projection grown by 35 % and extended down
    to include the neck and upper shoulders."""
    head = subject.verts[rig.parts["head"].vertices]
    roi = projected_roi(camera, head, margin=0.35)
    extra = int(0.45 * roi.h)
    return Roi(roi.x0, roi.y0, roi.w, roi.h + extra).clip(camera)


def add_sensor_noise(img: np.ndarray, rng: np.random.Generator, read_dn: float = 1.5, shot_gain: float = 0.08
                     ) -> np.ndarray:
    """Sensor noise on a float32 BGR image in 0..255: Gaussian with σ² = read² + gain · I (read
    and shot noise), then rounded and saturated to uint8. The noise comes from OpenCV's RNG
    seeded from ``rng`` (fast on 18 MP; deterministic for a seed)."""
    import cv2

    cv2.setRNGSeed(int(rng.integers(0, 2**31 - 1)))
    noise = np.empty(img.shape, np.float32)
    cv2.randn(noise, 0.0, 1.0)
    var = cv2.max(img, 0.0)
    var = cv2.add(cv2.multiply(var, shot_gain), read_dn**2)
    noisy = cv2.add(img, cv2.multiply(noise, cv2.sqrt(var)))
    return cv2.convertScaleAbs(cv2.max(noisy, 0.0))  # saturating, rounding conversion to uint8


def render_dslr_jpeg(camera: Camera, subject: Subject, rig, atlas: np.ndarray, atlas_px: np.ndarray,
                     shade: np.ndarray, backdrop: np.ndarray, rng: np.random.Generator,
                     quality: int = JPEG_QUALITY) -> tuple[bytes, dict]:
    """Render one DSLR photo: textured head region over a flat backdrop, lens blur, sensor
    noise (read σ ≈ 1.5 DN plus shot noise), JPEG. Returns (JPEG bytes, info)."""
    import cv2

    roi = dslr_roi(camera, subject, rig)
    verts, tris, px, sh = render_mesh(rig, subject, atlas_px, shade)
    verts = behind_face_bias(camera, verts, rig)
    img, mask = render_textured(camera, verts, tris, px, atlas, sh, roi, background=backdrop)
    img = cv2.GaussianBlur(img, (0, 0), 0.6 * camera.image_size[0] / 3456 + 0.2)
    img = add_sensor_noise(img, rng)
    w, h = camera.image_size
    full = np.empty((h, w, 3), np.uint8)
    full[:] = np.clip(backdrop + 0.5, 0, 255).astype(np.uint8)
    full[roi.slices] = img
    ok, buf = cv2.imencode(".jpg", full, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes(), {"roi": [roi.x0, roi.y0, roi.w, roi.h], "coverage": float(mask.mean())}


# ---------------------------------------------------------------------------- depth


def plate_depth(camera: Camera, wall_z: float, floor_y: float = 0.0) -> np.ndarray:
    """(H, W) float64 camera-frame z (metres) of the empty station: a wall at station
    z = ``wall_z`` (behind the mark, negative) and the floor y = ``floor_y``; inf if neither."""
    w, h = camera.image_size
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(camera.K).T  # z_cam = 1
    d = rays @ camera.R  # station directions (R^T d), per unit camera z
    C = camera.center
    with np.errstate(divide="ignore", invalid="ignore"):
        s_wall = np.where(d[..., 2] < 0, (wall_z - C[2]) / d[..., 2], np.inf)
        s_floor = np.where(d[..., 1] < 0, (floor_y - C[1]) / d[..., 1], np.inf)
    s = np.minimum(s_wall, s_floor)
    s[s <= 0] = np.inf
    return s


def kinect_noise(z: np.ndarray, rng: np.random.Generator, missing: float) -> np.ndarray:
    """Kinect-v2-like readings of a clean depth map z (metres, inf = nothing): Gaussian noise
    σ = 1.5 mm · (z / 1 m)², ``missing`` readings dropped, outside 0.5–4.5 m dropped; returns
    (H, W) uint16 millimetres, 0 = no reading."""
    zz = np.where(np.isfinite(z), z, 0.0)
    noisy = zz + rng.standard_normal(z.shape) * 1.5e-3 * zz**2
    mm = np.round(noisy * 1000.0)
    bad = ~np.isfinite(z) | (zz < KINECT_RANGE_M[0]) | (zz > KINECT_RANGE_M[1]) | (rng.random(z.shape) < missing)
    mm[bad] = 0
    return np.clip(mm, 0, 65535).astype(np.uint16)


def flying_pixels(scene: np.ndarray, subject_mask: np.ndarray, rng: np.random.Generator, fraction: float) -> np.ndarray:
    """Mix fore- and background depth at silhouette edges (the Kinect's flying pixels).

    Args:
        scene: (H, W) clean depth, metres; subject_mask: (H, W) bool.
    Returns: a copy of ``scene`` where ``fraction`` of the edge pixels (both sides of the
    silhouette) hold t·z_fg + (1 − t)·z_bg, t ~ U(0, 1).
    """
    import cv2

    m = subject_mask.astype(np.uint8)
    k = np.ones((3, 3), np.uint8)
    edge = (cv2.dilate(m, k) != cv2.erode(m, k))
    finite = np.where(np.isfinite(scene), scene, 10.0).astype(np.float32)
    fg = cv2.erode(finite, k)   # min filter
    bg = cv2.dilate(finite, k)  # max filter
    pick = edge & (rng.random(scene.shape) < fraction) & (bg < 9.0)
    t = rng.random(scene.shape)
    out = scene.copy()
    out[pick] = (t * fg + (1 - t) * bg)[pick]
    return out


def render_depth_pair(camera: Camera, subject: Subject, rng: np.random.Generator, options: SynthOptions
                      ) -> tuple[np.ndarray, np.ndarray, dict]:
    """(depth, background) uint16 mm maps of the subject before the plate, and the plate alone."""
    wall_z = -(options.wall_m + float(rng.uniform(-0.2, 0.2)) - camera.center[2])
    if options.depth_noise == "kinect_v2":  # holes, flying pixels, multipath, floor tilt
        from avatarbooth.synth.depth_noise import sensor_depth_pair

        return sensor_depth_pair(camera, subject, rng, options.missing, wall_z)
    plate = plate_depth(camera, wall_z)
    tris = np.concatenate(list(subject.triangles.values()))
    body = render_depth(camera, subject.verts, tris).astype(np.float64)
    mask = body < plate
    scene = np.where(mask, body, plate)
    scene = flying_pixels(scene, mask, rng, options.flying)
    depth = kinect_noise(scene, rng, options.missing)
    background = kinect_noise(plate, rng, options.missing)
    return depth, background, {"wall_z_m": round(float(wall_z), 4), "subject_pixels": int(mask.sum())}


# ---------------------------------------------------------------------------- one capture


def synthesize_capture(index: int, seed: int, photos: tuple[FacePhoto, ...], rig,
                       options: SynthOptions | None = None) -> tuple[Capture, dict]:
    """Make capture number ``index`` of the run with ``seed`` (in memory).

    Returns the :class:`Capture` (with truth) and timings in ms.
    """
    options = options or SynthOptions()
    t0 = time.perf_counter()
    rng = np.random.default_rng([int(seed), int(index)])
    order = np.random.default_rng(int(seed)).permutation(len(photos))
    photo = photos[int(order[index % len(photos)])]
    station_rng = np.random.default_rng([int(seed), 1 << 20]) if options.same_station else rng
    calibration = station_calibration(station_rng, serial_tag=f"{seed % 10000:04d}")
    if options.dslr_scale != 1.0:
        calibration = Calibration({k: scaled_camera(c, options.dslr_scale) for k, c in calibration.cameras.items()},
                                  calibration.depth)
    face_weights = None
    if options.photo_shape:
        from avatarbooth.synth.photo_shape import photo_face_weights

        face_weights = photo_face_weights(rig, photo.points)
    subject = make_subject(rig, rng, photo.gender, face_weights=face_weights)
    t_subject = time.perf_counter()

    face_tex, gain = _face_texture(photo, rig)
    face_verts = rig.face_mesh(subject.face_weights)
    eye_px = eyeball_layout_px(rig, face_verts)
    pupils_px = photo_pupils_layout_px(photo, rig)
    if pupils_px is not None:
        eye_px = magnify_iris_px(eye_px, pupils_px, options.eye_model.iris_scale)
    pupils = photo_pupils = None if pupils_px is None else rendered_pupils(rig, face_verts, subject.verts, eye_px, pupils_px)
    target = None
    if pupils is not None:
        subject, pupils, target, turns = look(rig, subject, face_verts, pupils, calibration, options.gaze,
                                              options.eye_model, np.random.default_rng([int(seed), int(index), 2]))
        # the iris turns with the eyeball; the photo's lids and sclera painted around it stay put
        eye_px = iris_follows_gaze(rig, face_verts, eye_px, turns,
                                   eyeball_layout_px(rig, face_verts, turned_eyeballs(rig, face_verts, turns)))
    atlas, atlas_px = texture_atlas(rig, face_tex, gain, eye_px)
    tris = np.concatenate(list(subject.triangles.values()))
    normals = vertex_normals(subject.verts, tris)
    shade = soft_box_shading(subject, rig, normals, rng)
    backdrop = np.array([150, 150, 148], np.float32) * (1 + rng.uniform(-0.08, 0.08))
    white = (1 + rng.uniform(-0.03, 0.03, 3)).astype(np.float32)
    atlas_wb = np.clip(atlas.astype(np.float32) * white, 0, 255).astype(np.uint8)
    jpegs, infos = {}, {}
    for name in ("c1", "c2"):
        jpegs[name], infos[name] = render_dslr_jpeg(calibration.cameras[name], subject, rig, atlas_wb, atlas_px,
                                                    shade, backdrop, rng, options.jpeg_quality)
    t_dslr = time.perf_counter()
    depth, background, dinfo = render_depth_pair(calibration.depth, subject, rng, options)
    t_depth = time.perf_counter()

    capture_id = f"syn-{seed:04d}-{index:03d}"
    meta = {
        "capture_id": capture_id,
        "subject": f"synthetic {photo.name} #{index}",
        "captured_at": (BASE_TIME + _dt.timedelta(seconds=60 * index + seed % 3600)).isoformat(timespec="milliseconds"),
        "serials": {k: c.serial for k, c in calibration.cameras.items()} | {"depth": calibration.depth.serial},
        "notes": f"synthetic capture (avatarbooth synth, seed {seed}, index {index}); face photo: {photo.source}",
    }
    truth = {
        "height_m": round(subject.height_m, 6),
        # the far PD: the eyes' centres of rotation (the eyeball centres), what a headset needs
        "ipd_mm": round(subject.ipd_mm, 4),
        "ipd_source": "rotation_centres",
        "ipd_mm_eyeball_centres": round(subject.ipd_mm, 4),
        "ipd_mm_pupils_rendered": None if pupils is None else round(float(np.linalg.norm(pupils[1] - pupils[0]) * 1e3), 4),
        "ipd_mm_pupils_photo": None if photo_pupils is None else round(float(np.linalg.norm(photo_pupils[1] - photo_pupils[0]) * 1e3), 4),
        "gaze": options.gaze if pupils is not None else "photo",
        "fixation_point_3d": None if target is None else np.round(target, 6).tolist(),
        "eye_model": options.eye_model.to_json(),
        "gender": subject.gender,
        "face_weights": {n: round(float(x), 6) for n, x in zip(rig.face_names, subject.face_weights)},
        "body_weights": {n: round(float(x), 6) for n, x in zip(rig.body_names, subject.body_weights)},
        "landmarks_3d": np.round(subject.verts[rig.landmark_vertices], 6).tolist(),
        "pupils_3d": np.round(subject.pupils if pupils is None else pupils, 6).tolist(),
        "eyeball_centres_3d": np.round(subject.pupils, 6).tolist(),
        "extras": {
            "rig_version": rig.version,
            "face_photo": photo.name,
            "seed": int(seed),
            "index": int(index),
            "dslr_scale": options.dslr_scale,
            "photo_shape": bool(options.photo_shape),
            "subject": subject.params,
            "render": {**{k: v for k, v in infos.items()}, "depth": dinfo},
        },
    }
    capture = Capture(meta, calibration, jpegs["c1"], jpegs["c2"], depth, background, truth)
    timings = {"subject_ms": (t_subject - t0) * 1e3, "dslr_ms": (t_dslr - t_subject) * 1e3,
               "depth_ms": (t_depth - t_dslr) * 1e3, "total_ms": (t_depth - t0) * 1e3}
    return capture, timings
