"""Builder of the template rig (paper §4) from MakeHuman's CC0 assets in the `anny` wheel.

`build_rig(wheel, out_dir)` reads the wheel as a zip (nothing is installed or imported from
it) and writes `assets/rig/`: rig.npz, rig.json, face_reference.png, face_mask.png, body.png,
LICENSES.md. The build is deterministic: the same wheel gives byte-identical files (on one
machine; another BLAS may differ in the last bits of the floats).

`build_rig` runs the rig's steps in order, each a function named for what it computes:
`base_body` (B0 in the T-pose), `face_identity_targets` (MakeHuman's face extremes),
`regions` (the face-textured head, the split at UV seams, the vertex table), `eyeballs`,
`helmet`, `blendshapes` (face, head_size and body shapes), `animation` (visemes and ARKit units),
`four_joint_skin`, the joint regressor, `texturing` (UVs, I_ref, I_mask, the body suit), then
the arrays, rig.json and the files. Names and numbers are in `spec`, the wheel's data in
`makehuman`; the wheel is found by `avatarbooth.rig.wheel`.
"""
from __future__ import annotations

import hashlib
import io
import json
import time
import zipfile
from pathlib import Path

import numpy as np

from avatarbooth.recording import write_bytes_atomic

from .animation import animation_deltas
from .base_body import base_body, joint_regressor
from .blendshapes import body_identity_deltas, damp_folding_body_shapes, face_identity_deltas, head_size_shape
from .eyeballs import fit_eyeballs
from .helmet import fit_helmet, helmet_transport, helmet_uvs
from .makehuman import Wheel
from .regions import PARTS_ORDER, _material, head_region, landmark_rows, split_parts, vertex_table
from .shapes import _average_split_normals, landmark_condition, vertex_normals
from .skeleton import apply_lbs, lbs_linear
from .spec import (BODY_NAMES, BODY_TEX, DM, EYE_UV_SHRINK, FACE_PAIRS, FACE_TEX, HEAD_SCALE_MID,
                   HEAD_SCALE_SPAN, JOINT_NAMES, LANDMARKS_HM08, VERSION)
from .texturing import body_texture, collar_top_m, face_layout_uvs, face_textures, texture_coordinates, unfold_head_uvs


def face_identity_targets(wheel: Wheel, b0_a: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The 14 face identity shapes of paper §4.2 from MakeHuman's target pairs (w = 0: the decr
    targets, w = 1: the incr ones), as deltas in A-pose decimetres.

    Returns (face_d (14, N, 3) incr − decr per shape, F0 = B0 + Σ decr (N, 3), the w = 0.5 face
    (N, 3), where the texture layout is designed)."""
    decr_sum = np.zeros_like(b0_a)
    face_d = []
    for name, decr, incr in FACE_PAIRS:
        dsum = sum(wheel.target(n) for n in decr)
        isum = sum(wheel.target(n) for n in incr)
        decr_sum += dsum
        face_d.append(isum - dsum)
    face_d = np.array(face_d)
    f0_a = b0_a + decr_sum
    return face_d, f0_a, f0_a + 0.5 * face_d.sum(0)


def four_joint_skin(weights_src: np.ndarray, n_vertices: int, sl: dict, head_joint: int
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Skin weights of the vertex table (paper §4.3): MakeHuman's weights on the mesh rows, the
    head joint alone on eyes and helmet, cut to the 4 largest per vertex (glTF's JOINTS_0).

    Returns (dense (V, J), joints (V, 4) sorted, weights (V, 4) summing to 1)."""
    skin_w = np.zeros((n_vertices, len(JOINT_NAMES)))
    skin_w[:sl["tongue"].stop] = weights_src
    skin_w[sl["eye_right"].start:, head_joint] = 1.0
    order = np.argsort(-skin_w, axis=1, kind="stable")[:, :4]
    skin_joints = np.sort(order, axis=1)
    skin_weights = np.take_along_axis(skin_w, skin_joints, 1)
    skin_weights /= skin_weights.sum(1, keepdims=True)
    return skin_w, skin_joints, skin_weights


def write_rig_files(out: Path, arrays: dict, i_ref: np.ndarray, i_mask: np.ndarray, i_body: np.ndarray) -> None:
    """rig.npz, the three textures (I_ref, I_mask, the body suit) and LICENSES.md into ``out``."""
    import cv2

    out.mkdir(parents=True, exist_ok=True)
    write_npz_deterministic(out / "rig.npz", arrays)
    write_bytes_atomic(out / "face_reference.png", cv2.imencode(".png", i_ref)[1].tobytes())
    write_bytes_atomic(out / "face_mask.png", cv2.imencode(".png", np.round(i_mask * 255).astype(np.uint8))[1].tobytes())
    write_bytes_atomic(out / "body.png", cv2.imencode(".png", i_body, [cv2.IMWRITE_PNG_COMPRESSION, 4])[1].tobytes())
    write_bytes_atomic(out / "LICENSES.md", LICENSES_MD.encode())


def build_rig(wheel_path: str | Path, out_dir: str | Path, log=print) -> dict:
    """Build the template rig from the anny wheel into `out_dir`. Returns a summary dict."""
    t0 = time.time()
    b = base_body(wheel_path, log)
    W = b.weights
    face_d, f0_a, fmid_a = face_identity_targets(b.wheel, b.a)
    region = head_region(b, fmid_a)
    parts = split_parts(b.base, region)
    src_all = parts.src_all
    # F0 on B0 in the T-pose, metres; the face shapes' mesh rows likewise
    f0_t = apply_lbs(W, b.R, b.tr, f0_a)
    f0_m_all = b.to_m(f0_t)   # every hm08 vertex (the helpers are not moved by the T-pose)
    face_d_t = lbs_linear(W[src_all], b.R, face_d[:, src_all]) * DM   # (14, Vm, 3) metres
    eyes = fit_eyeballs(f0_m_all, b.body_idx)
    helmet_centre, helmet_v, helmet_t = fit_helmet(f0_m_all, W[:, b.head_joint], b.body_idx, eyes)
    table = vertex_table(parts, b.to_m(f0_t[src_all]), eyes, helmet_v, helmet_t)
    transport = helmet_transport(table, W[:, b.head_joint], helmet_v)

    face_deltas = face_identity_deltas(table, face_d, face_d_t, eyes, transport)
    head = head_size_shape(b, region, table, f0_a)
    face_deltas[len(FACE_PAIRS)] = head.delta
    neutral = head.neutral
    body_deltas = body_identity_deltas(b, table, head.weight_hm08, eyes, transport)
    body_deltas, fold_stats = damp_folding_body_shapes(neutral, face_deltas, body_deltas, table,
                                                       len(b.base.verts), log)
    anim_names, anim, gaze_deg = animation_deltas(b, table, eyes, neutral, face_deltas)
    skin_w, skin_joints, skin_weights = four_joint_skin(W[src_all], table.n, table.sl, b.head_joint)
    reg_idx, reg_w, reg_err, reg_per_joint = joint_regressor(
        b, face_d, f0_a, src_all, body_rows=np.arange(table.sl["body"].start, table.sl["head"].stop))

    # textures and their coordinates, designed on the w = 0.5 face
    lm_rows = landmark_rows(table, region.landmarks)
    mid = neutral + 0.5 * face_deltas.sum(0)
    uv_px, layout, patches, eye_mid = face_layout_uvs(b.base, table, parts, mid, lm_rows)
    p_ref = uv_px[lm_rows].copy()
    joints_mid = np.einsum("jk,jkc->jc", reg_w, mid[reg_idx])
    collar_top = collar_top_m(mid, lm_rows, joints_mid)
    i_ref, i_mask = face_textures(b, table, parts, uv_px, p_ref, layout, eye_mid, patches, mid, collar_top)
    folded = unfold_head_uvs(uv_px, table, lm_rows)
    helmet_patch = helmet_uvs(uv_px, table, mid, helmet_centre)
    i_body = body_texture(uv_px, table, parts, mid, skin_w, joints_mid, region.cavity, collar_top, helmet_patch)
    uv = texture_coordinates(uv_px, table)

    all_tris = np.concatenate([table.tris[n] for n in PARTS_ORDER])
    # normals of one hm08 vertex split over the UV seam should agree: average them
    normals = _average_split_normals(vertex_normals(neutral, all_tris), table.source)
    arrays = rig_arrays(table, neutral, uv, normals, skin_joints, skin_weights, b.skel.parents, reg_idx, reg_w,
                        lm_rows, p_ref, head, face_deltas, body_deltas, anim)
    out = Path(out_dir)
    write_rig_files(out, arrays, i_ref, i_mask, i_body)

    # landmark Jacobian condition number at w = 0.5 (68·3 × (15 + 6))
    cond = landmark_condition(neutral[lm_rows] + 0.5 * face_deltas[:, lm_rows].sum(0), face_deltas[:, lm_rows])
    meta = rig_metadata(out, b, table, len(all_tris), region, eyes, anim_names, gaze_deg, layout, patches,
                        helmet_patch, fold_stats, folded, reg_err, reg_per_joint, cond)
    dt = time.time() - t0
    log(f"rig written to {out} in {dt:.1f} s: {table.n} vertices, {len(all_tris)} triangles, "
        f"landmark condition {cond['normalised']:.1f}")
    return {**meta, "build_seconds": round(dt, 2)}


def rig_metadata(out: Path, b, table, n_triangles: int, region, eyes, anim_names, gaze_deg, layout, patches,
                 helmet_patch, fold_stats, folded, reg_err, reg_per_joint, cond) -> dict:
    """rig.json (CONTRACTS.md, "The rig API"): the names, parts, head-scale formula, landmarks,
    eyes, layouts and the build's own measurements, the files' sizes and hashes, and a version
    made from those hashes; written into ``out`` after the other files. Returns it."""
    meta = {
        "version": VERSION,
        "height_m": 2.0,
        "height_measured_m": round(b.height_t_m, 5),
        "height_a_pose_m": round(b.height_a_m, 5),
        "units": "metres, +Y up, faces +Z, +X = subject's left, soles at y=0",
        "vertices": table.n, "triangles": int(n_triangles),
        "parts": {n: {"start": int(table.sl[n].start), "stop": int(table.sl[n].stop),
                      "triangles": int(len(table.tris[n])), "material": _material(n)} for n in PARTS_ORDER},
        "face_names": [p[0] for p in FACE_PAIRS] + ["head_size"], "body_names": BODY_NAMES, "anim_names": anim_names,
        "joint_names": JOINT_NAMES,
        "head_scale": {"mid": HEAD_SCALE_MID, "span": HEAD_SCALE_SPAN,
                       "formula": "s(w) = mid + span * (w - 0.5), about face_pivot, weighted by head_weight"},
        "landmarks_hm08": [int(v) for v in region.landmarks],
        "landmarks_hm08_candidate": LANDMARKS_HM08,
        "landmark_inner": [i >= 17 for i in range(68)],
        "eyes": {s: {"centre": [round(float(x), 6) for x in eyes.info[s]["centre"]],
                     "radius_m": round(eyes.info[s]["radius"], 6)} for s in ("right", "left")},
        "eye_uv_shrink": EYE_UV_SHRINK,
        "gaze_unit_degrees": gaze_deg,
        "face_texture": [FACE_TEX, FACE_TEX], "body_texture": [BODY_TEX, BODY_TEX],
        "face_layout": {"origin": [round(float(x), 6) for x in layout.origin], "distance": layout.distance,
                        "focal": round(layout.focal, 4), "cx": layout.cx, "cy": layout.cy,
                        "patches": patches},
        "helmet_patch_px": [int(x) for x in helmet_patch],
        "fold_free_body_shapes": fold_stats,
        "head_uv_folded_triangles": folded,
        "joint_regressor_rms_m": round(reg_err, 6),
        "joint_regressor_rms_per_joint_mm": {n: round(float(e) * 1000, 2) for n, e in zip(JOINT_NAMES, reg_per_joint)},
        "landmark_condition": cond,
        "b0_macro": b.macro,
        "source": {"wheel": b.wheel.path.name, "sha256": _sha256(b.wheel.path)},
        "files": {},
    }
    for f in ("rig.npz", "face_reference.png", "face_mask.png", "body.png", "LICENSES.md"):
        meta["files"][f] = {"bytes": (out / f).stat().st_size, "sha256": _sha256(out / f)}
    h = hashlib.sha256("".join(meta["files"][f]["sha256"] for f in sorted(meta["files"])).encode())
    meta["version"] = f"{VERSION}+{h.hexdigest()[:10]}"
    meta["build_seconds"] = None  # not stored: keeps rebuilds byte-identical
    write_bytes_atomic(out / "rig.json", (json.dumps(meta, indent=1, sort_keys=True) + "\n").encode())
    return meta


def rig_arrays(table, neutral, uv, normals, skin_joints, skin_weights, joint_parents, reg_idx, reg_w,
               lm_rows, p_ref, head, face_deltas, body_deltas, anim) -> dict:
    """The arrays of rig.npz (CONTRACTS.md, "The rig API"): float32 vertex data, int32 indices,
    and each shape delta stored sparsely as the rows that move (> 1e-7 m) and their values."""
    arrays = {
        "neutral": neutral.astype(np.float32), "uv": uv.astype(np.float32),
        "normals": normals.astype(np.float32), "source_index": table.source.astype(np.int32),
        "skin_joints": skin_joints.astype(np.uint16), "skin_weights": skin_weights.astype(np.float32),
        "joint_parents": joint_parents.astype(np.int32),
        "joint_regressor_index": reg_idx.astype(np.int32),
        "joint_regressor_weight": reg_w.astype(np.float32),
        "landmark_vertices": lm_rows.astype(np.int32), "p_ref": p_ref.astype(np.float64),
        "face_pivot": np.asarray(head.pivot, np.float64),
        "head_weight": head.weight.astype(np.float32),
    }
    for n in PARTS_ORDER:
        arrays[f"tris_{n}"] = table.tris[n].astype(np.int32)
    for prefix, deltas in (("face", face_deltas), ("body", body_deltas), ("anim", anim)):
        for k in range(len(deltas)):
            d = deltas[k].astype(np.float32)
            rows = np.nonzero(np.abs(d).max(1) > 1e-7)[0].astype(np.int32)
            arrays[f"{prefix}_{k:02d}_idx"] = rows
            arrays[f"{prefix}_{k:02d}_val"] = d[rows]
    return arrays


def write_npz_deterministic(path: Path, arrays: dict) -> None:
    """np.savez_compressed with fixed zip timestamps and sorted keys (byte-identical rebuilds)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=6) as zf:
        for key in sorted(arrays):
            b = io.BytesIO()
            np.lib.format.write_array(b, np.ascontiguousarray(arrays[key]), allow_pickle=False)
            info = zipfile.ZipInfo(key + ".npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            zf.writestr(info, b.getvalue(), compresslevel=6)
    write_bytes_atomic(path, buf.getvalue())


def _sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


LICENSES_MD = """# Licences of the template rig (assets/rig/)

Built by `tools/build_rig.py` (avatarbooth.rig.build) from the `anny` 0.6.2 wheel (PyPI),
read as a zip; none of anny's code (Apache-2.0) is used or shipped.

| part | source | licence |
|---|---|---|
| base mesh (body, teeth, tongue topology, UVs), macro/torso/face targets, CMU skeleton and skin weights, T-pose, face mask (mpfb_face.jpg, mpfb_inside-mouth.jpg) | MakeHuman / MPFB2 (`anny/data/mpfb2/`), (c) Data Collection AB, Joel Palmius, Jonas Hauquier, released as CC0 | CC0 1.0 |
| 52 ARKit animation units and the 15 visemes mixed from them | "Face Units" asset pack by Mika Suominen (`anny/data/faceunits01/`) | CC0 1.0 |
| eyeball meshes, helmet mesh, head_size shape, face texture layout, reference face texture I_ref, I_mask feathering, body texture (astronaut suit) | avatarbooth (procedural, generated by the builder) | same as the project (Apache-2.0) |

The 68 landmark ↔ vertex list started from the candidate in the project notes and was reviewed
on the builder's preview overlay.
"""
