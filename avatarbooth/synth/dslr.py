"""The DSLR photos of a synthetic capture (paper §3): the subject rendered into each calibrated
camera under soft-box shading, with sensor noise, written as JPEG.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from avatarbooth.cameras import Camera
from avatarbooth.render import Z_FAR, Roi, lambert_shading, projected_roi, render_depth, render_textured
from avatarbooth.synth.subject import Subject
from .textures import render_mesh

#: the DSLRs' JPEG quality (a Canon's "fine" setting)
JPEG_QUALITY = 92

# ---------------------------------------------------------------------------- DSLR images


@dataclass(frozen=True)
class SoftBoxes:
    """The capture's lights: the four soft boxes of paper §3.1 as two area lights at face height
    (±45°), a side light when asked for, and ambient: directions (L, 3) toward the lights,
    intensities (L,), ambient, and the side light's strength F (0: none)."""

    directions: np.ndarray
    intensities: np.ndarray
    ambient: float
    side_light: float = 0.0


def soft_box_lights(rng: np.random.Generator, side_light: float = 0.0) -> SoftBoxes:
    """The capture's lights: soft-box intensities 0.45 ± 8 %, ambient 0.36 ± 0.03 (drawn from
    ``rng``). ``side_light`` in [0, 0.9] adds a hard light 80° to the subject's left (a window or
    a spotlight beside the booth) of ``0.9 side_light`` while the soft boxes and the ambient dim
    by ``1 - 0.6 side_light`` and ``1 - 0.7 side_light``."""
    lights = np.array([[np.sin(np.pi / 4), 0.1, np.cos(np.pi / 4)], [-np.sin(np.pi / 4), 0.1, np.cos(np.pi / 4)]])
    inten = 0.45 * (1 + rng.uniform(-0.08, 0.08, 2))
    ambient = 0.36 + rng.uniform(-0.03, 0.03)
    if side_light:
        side = np.radians(80.0)
        lights = np.vstack([lights, [np.sin(side), 0.1, np.cos(side)]])
        inten = np.append(inten * (1.0 - 0.6 * side_light), 0.9 * side_light)
        ambient = ambient * (1.0 - 0.7 * side_light)
    return SoftBoxes(lights, inten, float(ambient), float(side_light))


def soft_box_shading(subject: Subject, rig, normals: np.ndarray, rng: np.random.Generator,
                     photo_lit: np.ndarray | None = None, side_light: float = 0.0,
                     boxes: SoftBoxes | None = None) -> np.ndarray:
    """(V,) Lambert shading by the four soft boxes of paper §3.1 (two each side at ±45°, 50 cm
    from the subject, approximated as two area lights at face height) plus an ambient term;
    ``boxes`` (:func:`soft_box_lights`) or drawn from ``rng`` with ``side_light``.

    ``photo_lit`` (V,) in [0, 1] marks the vertices textured by the face photo
    (:func:`photo_lit_weight`): the photo already shows its skin under a studio's soft frontal
    light, so there the shading is the soft boxes' level on a frontal normal (the face is lit
    once, as a real subject in the booth is), blending into Lambert shading over the mask's feather.

    With a side light (:func:`soft_box_lights`) the face photo is shaded by the lights too (its
    own soft light stays under it): strong side light for the landmarks.
    """
    boxes = boxes or soft_box_lights(rng, side_light)
    lights, inten, ambient = boxes.directions, boxes.intensities, boxes.ambient
    if boxes.side_light:
        photo_lit = None
    shade = lambert_shading(normals, lights, inten, ambient)
    if photo_lit is None:
        return shade
    front = float(lambert_shading(np.array([[0.0, 0.0, 1.0]]), lights, inten, ambient)[0])
    a = np.clip(np.asarray(photo_lit, np.float64), 0.0, 1.0)
    return (a * front + (1.0 - a) * shade).astype(shade.dtype)


def photo_lit_weight(rig, mask: np.ndarray) -> np.ndarray:
    """(V,) how much each vertex shows the face photo: the synthesis face mask (S, S) in [0, 1]
    sampled at the face-textured vertices' texture coordinates; 1 on the eyeballs, 0 elsewhere."""
    import cv2

    out = np.zeros(len(rig.neutral))
    uv = np.asarray(rig.uv, np.float64)
    size = mask.shape[0]
    m = cv2.GaussianBlur(np.asarray(mask, np.float32), (0, 0), 2.0)
    for part in rig.parts.values():
        s = part.vertices
        if part.material == "eye":
            out[s] = 1.0
        elif part.material == "face":
            px = np.clip(np.round(uv[s] * size - 0.5).astype(int), 0, size - 1)
            out[s] = m[px[:, 1], px[:, 0]]
    return out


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


def dslr_roi(camera: Camera, subject: Subject, rig, hair_verts: np.ndarray | None = None) -> Roi:
    """The head region of a DSLR image: the head's projection grown by 35 % and extended down
    to include the neck and upper shoulders; grown to hold the hair's projection too
    (``hair_verts`` (n, 3), a style hanging past the shoulders)."""
    head = subject.verts[rig.parts["head"].vertices]
    roi = projected_roi(camera, head, margin=0.35)
    extra = int(0.45 * roi.h)
    roi = Roi(roi.x0, roi.y0, roi.w, roi.h + extra)
    if hair_verts is not None and len(hair_verts):
        h = projected_roi(camera, hair_verts, margin=0.02)
        x0, y0 = min(roi.x0, h.x0), min(roi.y0, h.y0)
        x1, y1 = max(roi.x0 + roi.w, h.x0 + h.w), max(roi.y0 + roi.h, h.y0 + h.h)
        roi = Roi(x0, y0, x1 - x0, y1 - y0)
    return roi.clip(camera)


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
                     quality: int = JPEG_QUALITY, hair=None, hair_shade: np.ndarray | None = None
                     ) -> tuple[bytes, dict]:
    """Render one DSLR photo: textured head region over a flat backdrop, the subject's hair
    (``hair``: :class:`avatarbooth.synth.hair.SubjectHair` with cards, shaded by ``hair_shade``
    (n,)), lens blur, sensor noise (read σ ≈ 1.5 DN plus shot noise), JPEG. Returns (JPEG bytes,
    info)."""
    import cv2

    has_hair = hair is not None and hair.verts is not None
    roi = dslr_roi(camera, subject, rig, hair.verts if has_hair else None)
    verts, tris, px, sh = render_mesh(rig, subject, atlas_px, shade)
    verts = behind_face_bias(camera, verts, rig)
    img, mask = render_textured(camera, verts, tris, px, atlas, sh, roi, background=backdrop)
    hair_px = 0
    if has_hair:
        from .hair import composite_hair

        depth = render_depth(camera, verts, tris, roi)
        depth[~np.isfinite(depth)] = Z_FAR
        img, covered = composite_hair(camera, roi, hair, hair_shade, img, depth.astype(np.float32))
        mask |= covered
        hair_px = int(covered.sum())
    img = cv2.GaussianBlur(img, (0, 0), 0.6 * camera.image_size[0] / 3456 + 0.2)
    img = add_sensor_noise(img, rng)
    w, h = camera.image_size
    full = np.empty((h, w, 3), np.uint8)
    full[:] = np.clip(backdrop + 0.5, 0, 255).astype(np.uint8)
    full[roi.slices] = img
    ok, buf = cv2.imencode(".jpg", full, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes(), {"roi": [roi.x0, roi.y0, roi.w, roi.h], "coverage": float(mask.mean()),
                           "hair_pixels": hair_px}
