"""The customised avatar as game-engine-ready .glb (glTF 2.0) and .vrm (VRM 1.0) (paper §4,
§5.3.1 height scaling and head-size compensation). DESIGN.md "Outputs": per capture
OUT/<capture_id>/avatar.glb, avatar.vrm, avatar.json (sidecar), each written atomically, and
face.jpg (the face thumbnail the .vrm carries, for the console and `avatars` to show beside the
photo).
"""
from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
import numpy as np

from avatarbooth.recording import now_iso, write_bytes_atomic


EXPORT_BUDGET_S = 0.15
MAX_FILE_BYTES = 8 * 1024 * 1024


class ExportError(ValueError):
    """Bad input for one capture's export; the message names the capture and the problem."""


# ---------------------------------------------------------------------------------------------
# templates (static parts, once per rig)

_TEMPLATES: dict = {}


def get_template(rig):
    """The rig's ExportTemplate, built on first use and cached for the process."""
    from avatarbooth.gltf.template import ExportTemplate

    key = (id(rig), getattr(rig, "version", ""))
    t = _TEMPLATES.get(key)
    if t is None:
        t = _TEMPLATES[key] = ExportTemplate(rig)
    return t


_BODY_SKIN: dict = {}


def toned_body_image(tpl, skin_tone, jpeg_quality: int = 90) -> tuple[bytes, str] | None:
    """The template's body texture with its skin (neck, ears, back of the head) toned to the
    subject's ``skin_tone`` (3,) BGR, as JPEG (bytes, mime); None without a tone or skin."""
    import cv2

    from avatarbooth.nodes.texture_builder.tone import body_skin_mask, tone_body_texture
    from avatarbooth.rig.textures import SKIN

    if skin_tone is None or not np.all(np.isfinite(np.asarray(skin_tone, float))):
        return None
    key = id(tpl)
    if key not in _BODY_SKIN:  # once per template: the decoded texture and where it shows skin
        body = cv2.imdecode(np.frombuffer(tpl.body_image, np.uint8), cv2.IMREAD_COLOR)
        skin = body_skin_mask(body, SKIN).astype(np.uint8) if body is not None else None
        _BODY_SKIN[key] = (body, skin) if skin is not None and skin.any() else None
    entry = _BODY_SKIN[key]
    if entry is None:
        return None
    ok, jpg = cv2.imencode(".jpg", tone_body_texture(entry[0], entry[1], SKIN, skin_tone),
                           [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
    return (jpg.tobytes(), "image/jpeg") if ok else None


# ---------------------------------------------------------------------------------------------
# input checks

def _weights_vector(values, names, what: str, capture_id: str) -> np.ndarray:
    if isinstance(values, dict):
        unknown = sorted(set(values) - set(names))
        missing = [n for n in names if n not in values]
        if unknown or missing:
            raise ExportError(f"capture {capture_id}: {what} weights do not match the rig "
                              f"(missing {missing}, unknown {unknown}); re-run that stage with this rig")
        values = [values[n] for n in names]
    arr = np.asarray(values, np.float64).reshape(-1)
    if arr.shape != (len(names),):
        raise ExportError(f"capture {capture_id}: {what} weights have {arr.size} values, the rig has "
                          f"{len(names)} ({', '.join(names)})")
    if not np.all(np.isfinite(arr)):
        raise ExportError(f"capture {capture_id}: {what} weights contain NaN or inf")
    return arr


def _check_texture(face_texture, size: int, capture_id: str) -> np.ndarray:
    if isinstance(face_texture, (bytes, bytearray, memoryview)):
        import cv2

        from avatarbooth.imagesize import check_image_header

        check_image_header(bytes(face_texture), 4 * size * size, f"capture {capture_id}: the face texture", ExportError)
        img = cv2.imdecode(np.frombuffer(bytes(face_texture), np.uint8), cv2.IMREAD_COLOR)
        if img is None:
            raise ExportError(f"capture {capture_id}: the face texture is not a readable PNG/JPEG")
        face_texture = img
    tex = np.asarray(face_texture)
    if tex.dtype != np.uint8 or tex.shape != (size, size, 3):
        raise ExportError(f"capture {capture_id}: face texture is {tex.dtype} {tuple(tex.shape)}, expected "
                          f"uint8 ({size}, {size}, 3) BGR in the rig's layout; rebuild it with the texture stage")
    return tex


def _capture_dir(out_dir, capture_id: str) -> tuple[Path, Path]:
    """(capture folder, OUT root): `out_dir` may be OUT or OUT/<capture_id> already."""
    out = Path(out_dir)
    if out.name == capture_id:
        return out, out.parent
    return out / capture_id, out


def _glb_chunks(doc: dict, binary: bytes) -> list:
    from avatarbooth.gltf.glb import glb_chunks

    return glb_chunks(doc, binary)


# ---------------------------------------------------------------------------------------------
# the stage function

@dataclass
class ExportResult:
    files: dict            # {"glb", "vrm", "json"} paths (str)
    sidecar: dict
    sizes: dict            # bytes per file
    timings_ms: dict


def export_avatar(rig, capture_id, face_weights, body_weights, height_m, ipd_mm, face_texture, out_dir,
                  helmet=True, extras=None, **opts) -> dict:
    """Write OUT/<capture_id>/avatar.glb, avatar.vrm, avatar.json; returns {"glb", "vrm", "json"} paths.

    face_weights (15,) or {name: w}: the face fit's identity weights (its `head_size` is re-set
    so the head keeps its metric size after scaling, §5.3.1); body_weights (4,) or {name: v};
    height_m: top of head over the floor (metres); ipd_mm; face_texture (1024, 1024, 3) uint8 BGR;
    out_dir: OUT (or OUT/<capture_id>); helmet: the paper's astronaut helmet (off: the face's skin
    tone is carried onto the bare head, option `skin_tone` (3,) BGR, and it gets hair, eyebrows
    and eyelashes, option `hair`: {"style": NAME | "none", "hair_class", "hair_rgb", "eyebrow_rgb",
    "iris_rgb"} from the texture stage and the operator); extras: dict stored in the
    sidecar (subject, uncertainties, qa...). Other options: `vrm_meta` (relax the VRM permissions
    explicitly), `update_index` (default True), `jpeg_quality` (face texture, default 90).
    """
    return export_avatar_full(rig, capture_id, face_weights, body_weights, height_m, ipd_mm, face_texture,
                              out_dir, helmet=helmet, extras=extras, **opts).files


def bake_avatar(rig, face_weights, body_weights, height_m: float, tpl, landmark_offsets=None, capture_id: str = ""):
    """The avatar's bind-pose mesh as exported: the identity baked (paper §4.2, §4.4, §5.3.1),
    the face fit's landmark offsets spread over the face, the closed lips' slit shut
    (avatarbooth.rig.lip_seam) and the face shapes unfolded where they fold (:func:`unfold_face`).
    Returns (BakedIdentity with those vertices, the Unfolded record, (V, 3) metres: how far the
    last two moved each vertex — the texture builder's head is the mesh before them)."""
    from avatarbooth.gltf.identity import bake_identity
    from avatarbooth.rig.lip_seam import close_lip_seam, lip_seam

    baked = bake_identity(rig, face_weights, body_weights, height_m, basis=tpl.basis, skin_mask=tpl.skin_mask,
                          sole_mask=tpl.sole_mask, mapping=tpl.mapping)
    off = None
    if landmark_offsets is not None and np.asarray(landmark_offsets).size == 136:
        from avatarbooth.rig.face_offsets import spread_landmark_offsets

        # metric offsets on the metric head (the bake keeps the head's size)
        off, _ = spread_landmark_offsets(rig, np.asarray(landmark_offsets, np.float64), pin_eyes=True)
        baked.vertices = (np.asarray(baked.vertices, np.float64) + off).astype(np.asarray(baked.vertices).dtype)
    before = np.array(baked.vertices, np.float64)
    # the closed mouth's slit between the lips shut (the teeth showed through it as white dashes),
    # and shut again where the unfolding damped the lips' shapes open
    seam = lip_seam(rig)
    baked.vertices = close_lip_seam(baked.vertices, np.asarray(baked.vertices)[rig.landmark_vertices], seam)
    unfolded = unfold_face(rig, baked, off, capture_id, tpl.basis)
    if unfolded.damped:
        baked.vertices = close_lip_seam(baked.vertices, np.asarray(baked.vertices)[rig.landmark_vertices], seam)
    return baked, unfolded, np.asarray(baked.vertices, np.float64) - before


def unfold_face(rig, baked, offsets, capture_id: str, basis=None):
    """Damp the face shapes where their combination folds the mesh (``geometry.unfold_identity``)
    and check every moving triangle against the geometry limits (normal within 60° of the
    template's, edge ≤ 3× its length): ``baked.vertices`` replaced; returns the ``Unfolded``
    record, with ``left`` (the triangles still past the limits: a head size at the end of its
    range, whose shape folds the lips or the throat on its own) and ``detail`` (a message naming
    them, for the sidecar and the log; ``avatarbooth validate`` reports such a file as an error)."""
    from avatarbooth.gltf.geometry import MAX_EDGE_RATIO, MAX_NORMAL_DEG, fold_check, unfold_identity

    check = fold_check(rig)
    from avatarbooth.rig.metric_head import metric_shapes_displacement

    # the bake keeps the face shapes at their metric size (rig.metric_head): they may be damped too
    from avatarbooth.rig.lip_seam import lip_seam

    res = unfold_identity(baked.vertices, lambda: metric_shapes_displacement(rig, baked.face_weights, baked.scale, offsets, basis),
                          check, baked.scale, tie=lip_seam(rig).rows)
    baked.vertices = res.vertices
    # the triangles that did not move passed the damping's tighter margins: only the moved ones
    # can be past the limits (all of them when the margins were not tighter)
    left = check.failing(np.asarray(baked.vertices, np.float64), baked.scale, rows=res.moved if res.settled else None)
    res.left, res.detail = int(len(left)), ""
    if len(left):
        extremes = [n for n, x in zip(rig.face_names, baked.face_weights) if x <= 0.02 or x >= 0.98]
        res.detail = (f"capture {capture_id}: the face shapes fold {len(left)} triangles of the mesh (normal "
                      f"> {MAX_NORMAL_DEG:.0f}° from the template's or an edge > {MAX_EDGE_RATIO:.0f}× its length) "
                      f"even with the face weights damped there (weights at 0 or 1: {', '.join(extremes) or 'none'}; "
                      f"head size {baked.face_weights[list(rig.face_names).index('head_size')]:.2f}) — retake with the "
                      "face frontal and neutral, or export with the generic face")
    return res


def export_avatar_full(rig, capture_id, face_weights, body_weights, height_m, ipd_mm, face_texture, out_dir,
                       helmet=True, extras=None, *, skin_tone=None, vrm_meta=None, update_index=True,
                       jpeg_quality=90, template=None, hair=None, landmark_offsets=None) -> ExportResult:
    """`export_avatar` returning the sidecar, file sizes and timings as well.

    ``landmark_offsets`` (68, 2) metres: the face fit's frontal landmark residuals
    (FaceShape.landmark_offsets), spread over the face beyond the weights' shapes
    (:func:`avatarbooth.rig.face_offsets.spread_landmark_offsets`, the eyes kept)."""
    import cv2

    from avatarbooth.gltf import vrm as vrm_ext
    from avatarbooth.gltf.identity import bare_head_texture, measure_avatar

    capture_id = str(capture_id)
    if not capture_id or "/" in capture_id or capture_id in (".", ".."):
        raise ExportError(f"capture id {capture_id!r} cannot name a folder")
    t_tpl = time.perf_counter()
    tpl = template or get_template(rig)   # one-off per rig (the node builds it at setup)
    t0 = time.perf_counter()
    w = _weights_vector(face_weights, list(rig.face_names), "face", capture_id)
    v = _weights_vector(body_weights, list(rig.body_names), "body", capture_id)
    tex = _check_texture(face_texture, int(rig.face_texture_size), capture_id)
    try:
        height_m = float(height_m)
        ipd_mm = float(ipd_mm)
    except (TypeError, ValueError):
        raise ExportError(f"capture {capture_id}: height {height_m!r} / IPD {ipd_mm!r} are not numbers") from None
    if not (0.5 <= height_m <= 2.5):
        raise ExportError(f"capture {capture_id}: height {height_m:.3f} m is outside 0.5–2.5 m; check the body fit")
    if not (40.0 <= ipd_mm <= 85.0):
        raise ExportError(f"capture {capture_id}: IPD {ipd_mm:.1f} mm is outside 40–85 mm; check the face fit")
    timings = {"template_ms": (t0 - t_tpl) * 1e3}

    baked, unfolded, moved = bake_avatar(rig, w, v, height_m, tpl, landmark_offsets, capture_id)
    meas = measure_avatar(rig, baked.vertices, baked.joints, tpl.skin_mask, tpl.sole_mask)
    t1 = time.perf_counter()
    timings["bake_ms"] = (t1 - t0) * 1e3

    if not helmet:
        tex = bare_head_texture(tex, tpl.bare_head_keep, skin_tone)
    ok, jpg = cv2.imencode(".jpg", tex, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
    if not ok:
        raise ExportError(f"capture {capture_id}: could not encode the face texture")
    face_image = jpg.tobytes()
    from avatarbooth.gltf.thumbnail import face_thumbnail

    thumb = face_thumbnail(tex, rig.p_ref)
    body_image = toned_body_image(tpl, skin_tone, jpeg_quality)
    t2 = time.perf_counter()
    timings["texture_ms"] = (t2 - t1) * 1e3

    face_names, body_names = list(rig.face_names), list(rig.body_names)
    face_w = {n: float(x) for n, x in zip(face_names, baked.face_weights)}
    body_w = {n: float(x) for n, x in zip(body_names, baked.body_weights)}
    asset_extras = {
        "capture_id": capture_id,
        "rig_version": str(rig.version),
        "height_m": round(meas["height_m"], 6),
        "ipd_mm": ipd_mm,
        "face_weights": face_w,
        "body_weights": body_w,
        "eye_height_m": round(meas["eye_height_m"], 6),
        "shoulder_width_m": round(meas["shoulder_width_m"], 6),
        "helmet": bool(helmet),
        "scale": baked.scale,
        "head_size_fit": baked.head_size_fit,
    }
    if unfolded.failing_before:
        asset_extras["unfolded"] = {"triangles": unfolded.failing_before, "vertices_damped": unfolded.damped,
                                    "min_factor": round(unfolded.min_factor, 4), "folded_left": unfolded.left}
        if unfolded.left:
            asset_extras["unfolded"]["detail"] = unfolded.detail
    eyes = np.asarray(meas["eye_centers_m"])
    head_j = baked.joints[list(rig.joint_names).index("Head")]
    look_offset = np.float32(eyes.mean(0) - head_j)

    subject = str((extras or {}).get("subject", "") or "")

    def vrm_builder(morph_nodes, first_person):
        return vrm_ext.vrmc_vrm(rig.joint_names, morph_nodes, first_person, look_offset, capture_id,
                                str(rig.version), vrm_meta, subject=subject)

    proxies, hair_record, normals = [], None, None
    if not helmet:   # the bare head gets hair, eyebrows and eyelashes (with the helmet nothing changes)
        from .hair import hair_proxies

        try:
            normals = tpl.vertex_normals(baked.vertices)
            proxies, hair_record = hair_proxies(rig, baked, hair, capture_id, normals)
        except ValueError as exc:
            raise ExportError(f"capture {capture_id}: {exc}") from None
        asset_extras["hair"] = hair_record
        timings["hair_ms"] = (time.perf_counter() - t2) * 1e3
    glb_doc, vrm_doc, binary, vrm_binary = tpl.build(baked, face_image, "image/jpeg", helmet=helmet,
                                                     asset_extras=asset_extras, vrm_builder=vrm_builder,
                                                     thumbnail=thumb, body_image=body_image, proxies=proxies,
                                                     normals=normals, uv_shift=tpl.texel_shift(moved))
    t3 = time.perf_counter()
    timings["build_ms"] = (t3 - t2) * 1e3

    cap_dir, root = _capture_dir(out_dir, capture_id)
    cap_dir.mkdir(parents=True, exist_ok=True)
    paths = {"glb": cap_dir / "avatar.glb", "vrm": cap_dir / "avatar.vrm", "json": cap_dir / "avatar.json",
             "face": cap_dir / "face.jpg"}
    chunks = {"glb": _glb_chunks(glb_doc, binary), "vrm": _glb_chunks(vrm_doc, vrm_binary), "face": [thumb]}
    for k, c in chunks.items():
        n = sum(len(x) for x in c)
        if n > MAX_FILE_BYTES:
            raise ExportError(f"capture {capture_id}: {paths[k].name} would be {n / 1e6:.1f} MB, over the 8 MB limit")
    written = []
    try:
        sizes = {}
        for k, c in chunks.items():
            sizes[k] = write_bytes_atomic(paths[k], c)
            written.append(paths[k])
    except OSError as exc:      # a full or read-only output folder: no half avatar (glb without vrm) stays
        for p in written:
            p.unlink(missing_ok=True)
        raise ExportError(f"capture {capture_id}: the output folder {cap_dir} cannot take the avatar "
                          f"({os.strerror(exc.errno or 0)}); nothing of it was kept — free space there and reprocess") from None
    extras = dict(extras or {})
    sidecar = {
        **asset_extras,
        "measurements": {
            "height_m": meas["height_m"], "height_uncertainty_m": extras.get("height_uncertainty_m"),
            "ipd_mm": ipd_mm, "ipd_uncertainty_mm": extras.get("ipd_uncertainty_mm"),
            "eye_height_m": meas["eye_height_m"],
            "shoulder_width_m": meas["shoulder_width_m"],
            "definitions": {
                "height_m": "top of the head (skin, not helmet) over the soles, bind pose",
                "eye_height_m": "mean height of the two eyeball centres over the soles",
                "shoulder_width_m": "distance between the upper-arm joints (CMU LeftArm-RightArm)",
                "ipd_mm": "interpupillary distance from the face fit (paper §6.2)",
            },
        },
        "head": {"head_size_fit": baked.head_size_fit, "head_size": baked.head_size,
                 "head_scale_metric": baked.head_scale_metric, "clamped": baked.head_size_clamped,
                 "method": "landmarks",
                 "rms_to_fit_mm": round(baked.head_rms_m * 1e3, 3),
                 "note": "head_size re-set so the scaled head matches the fitted 68 landmarks + eyeball "
                         "centres in least squares (paper §5.3.1), the other face shapes kept at their "
                         "metric size (rig.metric_head); rms_to_fit_mm is the residual"},
        "subject": extras.get("subject", ""),
        "files": {"glb": "avatar.glb", "vrm": "avatar.vrm", "face": "face.jpg"},
        "sizes_bytes": dict(sizes),
        "exported_at": now_iso(),
        "extras": extras,
    }
    js = json.dumps(sidecar, indent=1, default=_json_default, allow_nan=False).encode()
    try:
        sizes["json"] = write_bytes_atomic(paths["json"], [js])    # last: its presence marks a whole avatar
    except OSError as exc:
        for p in written:
            p.unlink(missing_ok=True)
        raise ExportError(f"capture {capture_id}: the output folder {cap_dir} cannot take avatar.json "
                          f"({os.strerror(exc.errno or 0)}); nothing of the avatar was kept — free space there and reprocess") from None
    t4 = time.perf_counter()
    timings["write_ms"] = (t4 - t3) * 1e3
    if update_index:
        from .index import update_index_file   # index.py reads the sidecars this module writes

        update_index_file(root, cap_dir.name)
    timings["index_ms"] = (time.perf_counter() - t4) * 1e3
    timings["export_ms"] = (time.perf_counter() - t0) * 1e3
    return ExportResult({k: str(p) for k, p in paths.items()}, sidecar, sizes, timings)


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"{type(o).__name__} is not JSON serialisable")


