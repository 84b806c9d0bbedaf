"""The synthetic subject's hair (paper §7: without the helmet the bare head shows the subject's
hair; the station reads it from the photo and the exporter draws a MakeHuman style).

A synthetic subject wears one of the rig's CC0 MakeHuman styles (``assets/rig/hair``, built by
``avatarbooth rig hair``), so the station's hair classifier, the hair colour and every likeness
measure see hair on synthetic captures as they do on real ones:

- **style**: by default (``--hair auto``) the project's own classifier
  (``nodes/texture_builder/hair.measure_hair``) is run on the SOURCE photo, cropped as the landmark
  stage crops a DSLR photo, and the class is turned into a style exactly as the exporter does
  (``HairAssets.style_for`` with the photo's gender: short hair on a woman is the tied-back
  style). The truth is then "the station recovers the class the source photo shows"; the
  classifier itself is checked against hand labels elsewhere (28/30 on the London set). An
  explicit ``--hair STYLE`` gives every subject that style, ``--hair none`` a bald head;
- **fit**: the style's linear model evaluated with the subject's own face and body weights and
  pushed out of the subject's actual skin by the exporter's code
  (:func:`avatarbooth.rig.hair_fit.fit_hair_to_head`) in the rig's frame, then moved rigidly with
  the head (the subject's head turns and its height change move the head rigidly,
  :mod:`avatarbooth.synth.subject`); a fringe over the eyes is trimmed to the brows
  (:func:`avatarbooth.rig.hair_fit.clear_of_eyes`: the source photo shows both eyes);
- **colour**: the grey cut-out texture tinted as the exporter tints it
  (:func:`avatarbooth.gltf.hair.tint_factor`) to the hair colour the classifier measured in the
  source photo;
- **render**: alpha-tested hair cards in both DSLR photos (:func:`composite_hair`), in K layers
  from the scalp outwards, the nearest opaque texel winning. The depth map sees the hair only
  with ``--hair-depth`` (:func:`hair_depth_triangles`): truth.json's height is the scalp's top and
  the body fitter has no hair model yet, so by default the depth shows the head as before.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: the styles whose front-view silhouette is not their asset class (a ponytail tied back reads as
#: short hair from the front: the classifier's and the hand labels' convention)
FRONT_CLASS = {"ponytail01": "short"}
#: hair layers rendered one by one (the cards from the scalp outwards, split into this many
#: groups): at a pixel the nearest opaque texel of any layer is drawn
HAIR_LAYERS = 6
#: the cut-out's alpha test (8-bit), as the exporter's alphaMode MASK with its cutoff 0.5
ALPHA_CUTOFF = 128
#: the source photos' measurements, once per photo per process
_MEASURED: dict = {}


@dataclass
class SubjectHair:
    """One synthetic subject's hair.

    Attributes:
        style: the MakeHuman style drawn, or None for a bald head.
        hair_class: the class the station should report (bald/short/medium/long/volume).
        rgb: sRGB 0–255 colour the hair is tinted to (measured in the source photo), or None.
        chosen_by: "photo" (the classifier on the source photo) or "operator" (``--hair``).
        verts: (n, 3) float64 station metres, the fitted cards; tris (T, 3) int; uv (n, 2).
        texture: (S, S, 4) uint8 BGRA, the tinted cut-out (BGR sRGB, alpha).
        pushed: hair vertices the fit moved out of the skin.
        lift: (T,) float64 metres, each card triangle's centroid distance from the skin (its layer).
        scores: the classifier's region scores on the source photo (for truth.json).
    """

    style: str | None
    hair_class: str
    rgb: tuple | None
    chosen_by: str
    verts: np.ndarray | None = None
    tris: np.ndarray | None = None
    uv: np.ndarray | None = None
    texture: np.ndarray | None = None
    pushed: int = 0
    scores: dict | None = None
    lift: np.ndarray | None = None

    def to_json(self) -> dict:
        return {"style": self.style or "none", "class": self.hair_class,
                "rgb": None if self.rgb is None else [int(x) for x in self.rgb], "chosen_by": self.chosen_by,
                "vertices": 0 if self.verts is None else int(len(self.verts)), "vertices_pushed_out": int(self.pushed),
                "source_photo_scores": self.scores or {}}


def source_photo_hair(photo):
    """The project's hair measurement (``measure_hair``: class, colours, scores) of a source face
    photo, on the crop the landmark stage would take round its 68 points (``face_crop_box``: 0.6
    of the points' box at the sides and below, 1.0 above). Cached per photo source."""
    source = photo.source
    if source not in _MEASURED:
        from avatarbooth.nodes.landmark_detector.geometry import face_crop_box
        from avatarbooth.nodes.texture_builder.hair import measure_hair

        h, w = photo.image.shape[:2]
        x0, y0, x1, y1 = face_crop_box(np.asarray(photo.points, np.float64), (w, h))
        crop = photo.image[y0:y1, x0:x1]
        _MEASURED[source] = measure_hair(crop, np.asarray(photo.points, np.float64) - [x0, y0])
    return _MEASURED[source]


def choose_hair(photo, assets, requested: str = "auto") -> tuple[str | None, str, tuple | None, str, dict]:
    """(style or None, truth class, sRGB colour or None, chosen_by, source scores) for a subject
    with face photo ``photo``. ``requested``: "auto" (the classifier on the source photo, the
    exporter's class → style rule with the photo's gender), "none" (bald) or a style name.

    An operator's style keeps the photo's colour (its eyebrows' when the photo reads bald); its
    truth class is the style's front-view class (:data:`FRONT_CLASS`, else the asset's class)."""
    m = source_photo_hair(photo)
    rgb = m.hair_rgb or m.eyebrow_rgb
    scores = {k: v for k, v in m.scores.items() if isinstance(v, (int, float))}
    r = (requested or "auto").strip().lower()
    if r == "auto":
        style = assets.style_for(None, m.hair_class, photo.gender)
        return style, (m.hair_class if style else "bald"), (m.hair_rgb if style else None), "photo", scores
    style = assets.style_for(r, None)      # raises ValueError naming the styles for an unknown one
    if style is None:
        return None, "bald", None, "operator", scores
    return style, FRONT_CLASS.get(style, assets.proxies[style].hair_class), rgb, "operator", scores


@dataclass
class _RigFrameHead:
    """What ``fit_hair_to_head`` reads of a baked identity: the skin in the rig's frame with the
    subject's weights (floor offset 0, scale 1: the rig's own frame)."""

    vertices: np.ndarray
    face_weights: np.ndarray
    body_weights: np.ndarray
    floor_offset: float = 0.0
    scale: float = 1.0


def rigid_transform(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares rotation R (3, 3) and translation t (3,) with dst ≈ src @ R.T + t (Kabsch),
    and the RMS residual (metres). src, dst (N, 3)."""
    a, b = np.asarray(src, np.float64), np.asarray(dst, np.float64)
    ca, cb = a.mean(0), b.mean(0)
    U, _, Vt = np.linalg.svd((a - ca).T @ (b - cb))
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    t = cb - ca @ R.T
    res = float(np.sqrt(np.mean(np.sum((a @ R.T + t - b) ** 2, axis=1))))
    return R, t, res


def fit_subject_hair(rig, subject, proxy) -> tuple[np.ndarray, np.ndarray, int, float]:
    """A hair style on a synthetic subject: (verts (n, 3) float64 station metres, the triangles
    kept (T', 3), vertices pushed out of the skin, RMS of the head's rigid move in metres).

    The style is evaluated with the subject's face and body weights and pushed out of the
    subject's skin (face offsets included) in the rig's frame, by the exporter's fit, and a fringe
    over the eyes is trimmed to the brows there (the head facing +z: the source photo shows both
    eyes); the head's rotation and the height change are rigid above the chin, so the same rigid
    move (fitted on the head vertices there) carries the hair onto the subject."""
    from avatarbooth.render import vertex_normals
    from avatarbooth.rig.hair_fit import clear_of_eyes, fit_hair_to_head

    from .subject import metric_head_weight

    U = np.asarray(rig.body_mesh(subject.face_weights, subject.body_weights), np.float64)
    if subject.face_offsets is not None:
        U = U + subject.face_offsets
    head = np.arange(rig.parts["head"].vertices.start, rig.parts["head"].vertices.stop)
    head = head[metric_head_weight(rig, subject.verts)[head] >= 1.0]
    R, t, res = rigid_transform(U[head], subject.verts[head])
    tris = np.concatenate([np.asarray(rig.parts[p].triangles) for p in ("body", "head")])
    normals = vertex_normals(U, tris)
    pos, pushed = fit_hair_to_head(proxy, _RigFrameHead(U.astype(np.float32), subject.face_weights,
                                                        subject.body_weights), normals, rig)
    kept = clear_of_eyes(pos, np.asarray(proxy.tris, np.int64), U[rig.landmark_vertices])
    return np.asarray(pos, np.float64) @ R.T + t, kept, pushed, res


def tinted_texture(png: bytes, rgb, texture_mean_linear: float, white: np.ndarray) -> np.ndarray:
    """(S, S, 4) uint8 BGRA: the proxy's grey cut-out (PNG bytes, grey in RGB, alpha) tinted as the
    exporter tints it (the texture, brightened for light hair, and its linear grey × the
    baseColorFactor: :func:`avatarbooth.gltf.hair.tinted_proxy_texture`), back to sRGB, times
    the capture's white balance ``white`` (3,) BGR."""
    import cv2

    from avatarbooth.gltf.hair import DEFAULT_RGB, linear_to_srgb, srgb_to_linear, tinted_proxy_texture

    png, factor = tinted_proxy_texture(png, rgb if rgb is not None else DEFAULT_RGB["hair"], texture_mean_linear)
    factor = np.asarray(factor[:3])
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None or img.ndim != 3 or img.shape[2] != 4:
        raise ValueError("a hair texture is not an RGBA PNG: rebuild the hair assets (`avatarbooth rig hair`)")
    grey = srgb_to_linear(img[..., 0].astype(np.float64) / 255.0)
    srgb = linear_to_srgb(grey[..., None] * factor[None, None, ::-1]) * 255.0 * np.asarray(white, np.float64)
    return np.dstack([np.clip(srgb + 0.5, 0, 255).astype(np.uint8), img[..., 3]])


def make_subject_hair(rig, subject, photo, requested: str, white: np.ndarray) -> SubjectHair:
    """The subject's :class:`SubjectHair`: chosen (:func:`choose_hair`), fitted
    (:func:`fit_subject_hair`) and tinted (:func:`tinted_texture`); a bald head has no cards.
    Raises ValueError naming the styles for an unknown ``requested`` style."""
    from avatarbooth.rig.hair_fit import load_hair

    assets = load_hair(rig)
    style, cls, rgb, by, scores = choose_hair(photo, assets, requested)
    if style is None:
        return SubjectHair(None, cls, None, by, scores=scores)
    proxy = assets.proxies[style]
    from scipy.spatial import cKDTree

    from avatarbooth.rig.hair_fit import scalp_rows

    verts, tris, pushed, _ = fit_subject_hair(rig, subject, proxy)
    lift, _ = cKDTree(subject.verts[scalp_rows(rig)]).query(verts[tris].mean(1))
    tex = tinted_texture(proxy.png, rgb, assets.texture_mean_linear(style), white)
    return SubjectHair(style, cls, rgb, by, verts, tris, np.asarray(proxy.uv, np.float64), tex, pushed, scores,
                       np.asarray(lift, np.float64))


def hair_shading(hair: SubjectHair, boxes, towards: np.ndarray) -> np.ndarray:
    """(n,) soft-box Lambert shading of the hair cards (two-sided: each vertex normal is turned
    toward the point ``towards`` (3,), the cameras' middle), with the skin's own lights ``boxes``
    (:class:`avatarbooth.synth.dslr.SoftBoxes`)."""
    from avatarbooth.render import lambert_shading, vertex_normals

    n = np.nan_to_num(vertex_normals(hair.verts, hair.tris))   # a vertex of no card: no normal
    flip = np.einsum("nc,nc->n", n, np.asarray(towards, np.float64) - hair.verts) < 0
    n[flip] *= -1.0
    return np.nan_to_num(lambert_shading(n, boxes.directions, boxes.intensities, boxes.ambient), nan=boxes.ambient)


def hair_layers(hair: SubjectHair, layers: int = HAIR_LAYERS) -> list[np.ndarray]:
    """The cards' triangles (T, 3) split into ``layers`` groups by their distance from the skin
    (``hair.lift``): from the scalp outwards, equal counts."""
    order = np.argsort(hair.lift, kind="stable")
    return [hair.tris[np.sort(s)] for s in np.array_split(order, max(1, int(layers))) if len(s)]


def composite_hair(camera, roi, hair: SubjectHair, shade: np.ndarray, img: np.ndarray,
                   subject_depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Draw the alpha-tested hair cards into a rendered ROI image.

    Args:
        camera, roi: the DSLR and the rendered window (:class:`avatarbooth.render.Roi`).
        shade: (n,) per-vertex shading (:func:`hair_shading`), in [0, 2].
        img: (h, w, 3) float32 BGR 0..255, the subject as rendered; subject_depth (h, w) float32
            its camera-frame depth (``Z_FAR`` where empty).
    Returns:
        image (h, w, 3) float32 with the hair and the hair's coverage mask (h, w) bool.
    """
    import cv2

    from avatarbooth.render import Z_FAR, Roi, projected_roi, rasterize_attributes

    # only the hair's own window of the ROI is rasterized
    box = projected_roi(camera, hair.verts, margin=0.01)
    x0, y0 = max(roi.x0, box.x0), max(roi.y0, box.y0)
    x1, y1 = min(roi.x0 + roi.w, box.x0 + box.w), min(roi.y0 + roi.h, box.y0 + box.h)
    out = img.copy()
    covered = np.zeros(subject_depth.shape, bool)
    if x1 <= x0 or y1 <= y0:
        return out, covered
    sub = Roi(x0, y0, x1 - x0, y1 - y0)
    sl = (slice(y0 - roi.y0, y1 - roi.y0), slice(x0 - roi.x0, x1 - roi.x0))
    tex = hair.texture
    th, tw = tex.shape[:2]
    attrs = np.stack([np.clip(hair.uv[:, 0], 0, 1), np.clip(hair.uv[:, 1], 0, 1),
                      np.clip(shade / 2.0, 0, 1)], axis=1)
    best = subject_depth[sl].copy()
    win, cov = out[sl], covered[sl]          # views: written in place
    for tris in hair_layers(hair):
        # a fresh depth buffer (OpenCV round-trips a given one through its projection, moving it a
        # few micrometres): this layer's nearest card, kept where it is in front of what is drawn
        a, d = rasterize_attributes(camera, hair.verts, tris, attrs, sub)
        drawn = (d < Z_FAR * 0.999) & (d < best)
        if not drawn.any():
            continue
        mx = a[..., 0] * tw - 0.5
        my = a[..., 1] * th - 0.5
        texel = cv2.remap(tex, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        take = drawn & (texel[..., 3] >= ALPHA_CUTOFF)
        win[take] = texel[..., :3][take].astype(np.float32) * (2.0 * a[..., 2][take])[:, None]
        best[take] = d[take]
        cov |= take
    return out, covered


def hair_depth_triangles(hair: SubjectHair, min_alpha: int = ALPHA_CUTOFF) -> np.ndarray:
    """(T', 3) the cards the depth sensor sees as a surface at its 5 mm pixels: those whose
    texture is opaque (alpha ≥ ``min_alpha``) at their UV centroid."""
    tex = hair.texture
    th, tw = tex.shape[:2]
    uv = hair.uv[hair.tris].mean(1)
    x = np.clip(np.round(uv[:, 0] * tw - 0.5), 0, tw - 1).astype(int)
    y = np.clip(np.round(uv[:, 1] * th - 0.5), 0, th - 1).astype(int)
    return hair.tris[tex[y, x, 3] >= min_alpha]
