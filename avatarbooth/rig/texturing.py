"""The rig's texture coordinates and textures (paper §4.1): the 1024² face layout (a frontal
projection of the w = 0.5 head), I_ref and I_mask painted in it, and the 2048² body texture (the
astronaut suit) on MakeHuman's own body UVs. Painting is in :mod:`avatarbooth.rig.textures`."""
from __future__ import annotations

import numpy as np

from . import textures
from .layout import _obj_uv_to_px, _patch_uv, face_patches, folded_uv_triangles, make_face_layout, unfold_folded_uvs
from .makehuman import _read_gray
from .raster import rasterize_attribute
from .regions import _first_uv, _uv_values
from .spec import BODY_TEX, EYE_UV_SHRINK, FACE_TEX, JOINT_NAMES, MPFB

EYE_PARTS = (("right", "eye_right"), ("left", "eye_left"))


def face_layout_uvs(base, table, parts, mid: np.ndarray, lm_rows: np.ndarray):
    """Texel positions (V, 2) px of every row: the body on MakeHuman's UVs (2048²), the head in the
    face layout designed on the w = 0.5 face ``mid`` (V, 3) m and its landmarks (rows ``lm_rows``),
    teeth and tongue in their patches, the eyes' front hemispheres shrunk onto their irises (the
    back folds onto the front). Returns (uv_px, layout, patches, eye_mid: side → (centre (3,) m,
    mean radius m))."""
    sl = table.sl
    face_rows = np.arange(sl["head"].start, sl["head"].stop)
    layout = make_face_layout(mid[face_rows], mid[lm_rows])
    uv_px = np.zeros((table.n, 2))
    uv_px[sl["body"]] = _obj_uv_to_px(base.uvs[parts.body_uvi], BODY_TEX)
    uv_px[sl["head"]] = layout.project(mid[sl["head"]])
    patches = face_patches()
    uv_px[sl["teeth"]] = _patch_uv(mid[sl["teeth"]], patches["teeth"])
    uv_px[sl["tongue"]] = _patch_uv(mid[sl["tongue"]], patches["tongue"])
    eye_mid = {}
    for side, pn in EYE_PARTS:
        ev = mid[sl[pn]]
        c = ev.mean(0)
        r_mid = float(np.linalg.norm(ev - c, axis=1).mean())
        eye_mid[side] = (c, r_mid)
        pc = layout.project(c[None])[0]
        front = ev.copy()
        front[:, 2] = np.maximum(ev[:, 2], c[2])  # back hemisphere folds onto the front
        uv_px[sl[pn]] = pc + EYE_UV_SHRINK * (layout.project(front) - pc)
    return uv_px, layout, patches, eye_mid


def collar_top_m(mid: np.ndarray, lm_rows: np.ndarray, joints_mid: np.ndarray) -> float:
    """Height (m) of the suit's collar (a turtleneck ring): 3.5 cm above the Neck joint of the
    w = 0.5 body (``joints_mid`` (J, 3) m) but below the chin, on both maps (one horizontal line
    across the face/body seam)."""
    neck_y = float(joints_mid[JOINT_NAMES.index("Neck"), 1])
    return min(neck_y + 0.035, float(mid[lm_rows[8], 1]) - 0.006)


def face_textures(b, table, parts, uv_px: np.ndarray, p_ref: np.ndarray, layout, eye_mid: dict,
                  patches: dict, mid: np.ndarray, collar_top: float) -> tuple[np.ndarray, np.ndarray]:
    """I_ref (1024², 3) uint8 BGR and I_mask (1024²) float in [0, 1] in the frontal face layout.
    I_ref's neck stays plain skin: the suit's collar belongs to the body texture (painting it
    here, on the neck triangles that fold under the chin, drew jagged spikes into every face);
    I_mask is MakeHuman's face, lips and eyelid masks, feathered, and kept off the collar."""
    import cv2

    sl, tris, starts = table.sl, table.tris, table.starts
    tris_all = {k: v.astype(np.int32) for k, v in tris.items()}
    eye_px = {s: layout.project(eye_mid[s][0][None])[0] for s in ("right", "left")}
    eye_r_px = {s: layout.focal * eye_mid[s][1] /
                (layout.distance - (eye_mid[s][0][2] - layout.origin[2])) for s in eye_px}
    head_y = mid[sl["head"], 1]
    collar = rasterize_attribute(uv_px[sl["head"]], (tris["head"] - starts[1]).astype(np.int64),
                                 np.clip((collar_top - head_y) / 0.003 + 0.5, 0, 1), FACE_TEX)[0]
    i_ref = textures.reference_face(uv_px, tris_all, p_ref, eye_px, eye_r_px, patches, FACE_TEX)
    vmask = np.zeros(table.n)
    head_uv = b.base.uvs[_first_uv(b.base, parts.head_src)]
    vmask[sl["head"]] = np.maximum.reduce([
        _uv_values(head_uv, _read_gray(b.wheel, MPFB + "textures/mpfb_face.jpg")),
        _uv_values(head_uv, _read_gray(b.wheel, MPFB + "textures/mpfb_lips.jpg")),
        _uv_values(head_uv, _read_gray(b.wheel, MPFB + "textures/mpfb_eyelids.jpg"))])
    i_mask = textures.face_mask(uv_px[sl["head"]], tris["head"] - starts[1], vmask[sl["head"]],
                                p_ref, FACE_TEX)
    i_mask = i_mask * (1 - np.clip(cv2.GaussianBlur(collar, (0, 0), 6) * 1.5, 0, 1))
    return i_ref, i_mask


def unfold_head_uvs(uv_px: np.ndarray, table, lm_rows: np.ndarray) -> dict:
    """Folded head triangles (under the chin, at the silhouette) get UVs of their own in plain skin
    outside the face (in place in ``uv_px``); I_mask is kept from the frontal projection, the
    landmarks keep theirs. Returns the counts for rig.json."""
    sl, tris, starts = table.sl, table.tris, table.starts
    head_px, folded_before, folded_free = unfold_folded_uvs(uv_px[sl["head"]], tris["head"] - starts[1],
                                                            keep=lm_rows - starts[1])
    folded_after = folded_uv_triangles(head_px, tris["head"] - starts[1])
    uv_px[sl["head"]] = head_px
    return {"projection": int(folded_before.sum()), "after_unfold": int(folded_after.sum()),
            "moved_vertices": int(len(folded_free))}


def body_texture(uv_px: np.ndarray, table, parts, mid: np.ndarray, skin_w: np.ndarray,
                 joints_mid: np.ndarray, cavity: np.ndarray, collar_top: float, helmet_patch) -> np.ndarray:
    """The 2048² body texture (the astronaut suit, BGR uint8) painted by where each body vertex
    is: height, hands and feet (skin weights ``skin_w`` (V, J)), head, mouth cavity (``cavity``
    (N,) bool), the collar, with the helmet's plain patch left free."""
    sl, tris, starts = table.sl, table.tris, table.starts
    J = {n: i for i, n in enumerate(JOINT_NAMES)}
    bw = skin_w[sl["body"]]
    attrs = {
        "y": mid[sl["body"], 1], "ax": np.abs(mid[sl["body"], 0]),
        "hand": sum(bw[:, J[n]] for n in JOINT_NAMES if "Hand" in n or "Finger" in n or "Thumb" in n),
        "foot": sum(bw[:, J[n]] for n in ("LeftFoot", "LeftToeBase", "RightFoot", "RightToeBase")),
        "head": bw[:, J["Head"]] + bw[:, J["Neck1"]], "headbone": bw[:, J["Head"]],
        "mouth": cavity[parts.body_src].astype(float),
        "neck_y": float(joints_mid[J["Neck"], 1]), "shoulder_x": float(joints_mid[J["LeftArm"], 0]),
        "collar_top": collar_top,
    }
    return textures.body_suit(uv_px[sl["body"]], tris["body"] - starts[0], attrs, helmet_patch, BODY_TEX)


def texture_coordinates(uv_px: np.ndarray, table) -> np.ndarray:
    """glTF UVs (V, 2) from texel positions: body and helmet over the 2048² body texture, the
    rest over the 1024² face texture (texel centres at +0.5)."""
    sl = table.sl
    uv = (uv_px + 0.5) / np.where(np.arange(table.n)[:, None] < sl["body"].stop, BODY_TEX, FACE_TEX)
    uv[sl["helmet"]] = (uv_px[sl["helmet"]] + 0.5) / BODY_TEX
    return uv
