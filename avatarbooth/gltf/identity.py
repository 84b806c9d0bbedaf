"""Baking a captured identity into the rig's bind pose (paper §4.2, §4.4, §5.3.1).

Pure functions on numpy arrays. Conventions (CONTRACTS.md): metres, +Y up, facing +Z, floor at
y = 0; the rig's base B0 is 2.00 m tall and the avatar is scaled *down* uniformly about the floor
origin to the measured height (§4.4). Height is "top of the head over the floor" measured on the
skin (body + head parts), never on the helmet, which is taller than the head.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

HEAD_SIZE = "head_size"


@dataclass
class BakedIdentity:
    """The avatar's bind pose for one capture."""

    vertices: np.ndarray        # (V, 3) float32, metres, final scale, soles on y = 0
    joints: np.ndarray          # (31, 3) float64 joint heads for this identity
    scale: float                # s: uniform scale applied to the identity mesh (height / rig height)
    face_weights: np.ndarray    # (15,) final face weights (head_size compensated)
    body_weights: np.ndarray    # (4,)
    head_size_fit: float        # the face fit's head_size weight
    head_size: float            # the final head_size weight
    head_scale_metric: float    # head scale factor the face fit found (= final head scale × s)
    head_size_clamped: bool     # True when the weight needed to keep the head metric left [0, 1]
    anim_scale: float           # factor for the animation deltas (avatar scale × relative head scale)
    floor_offset: float         # identity mesh sole height removed before scaling (metres, rig frame)
    head_rms_m: float = 0.0     # RMS distance of the final (centred) head points to the fitted ones


def head_scale_mapping(rig):
    """(scale_of_weight, weight_of_scale) for the rig's `head_size` shape (§5.3.1).

    The rig's own mapping (CONTRACTS.md: `head_size_scale(w) -> s`, `head_size_weight(s) -> w`;
    the template rig has s(w) = 1 + (w − 0.5)).
    """
    return (lambda w: float(rig.head_size_scale(w))), (lambda s: float(rig.head_size_weight(s)))


def skin_vertex_mask(rig) -> np.ndarray:
    """(V,) bool: vertices of the skin (body and head parts) — where height is measured."""
    mask = np.zeros(len(rig.neutral), bool)
    for name, part in rig.parts.items():
        if part.material in ("body", "face") and name not in ("teeth", "tongue"):
            mask[part.vertices] = True
    return mask


def sole_vertex_mask(rig) -> np.ndarray:
    mask = np.zeros(len(rig.neutral), bool)
    mask[rig.parts["body"].vertices] = True
    return mask


def bake_identity(rig, face_weights, body_weights, height_m: float, *, basis=None,
                  skin_mask=None, sole_mask=None, mapping=None, iterations: int = 40,
                  method: str = "landmarks", metric_shapes: bool = True) -> BakedIdentity:
    """Identity mesh M(w) + Σ v_m (B_m − B0), scaled uniformly to `height_m` with the head kept metric.

    §4.2 M(w) = F0 + Σ w_k (F_k − F0); §4.4 body blendshapes and the scale-down to the subject's
    height; §5.3.1 last paragraph: the face fit found a metric head on the 2.00 m rig; scaling
    the avatar by s would shrink it by s, so `head_size` is re-set to w' such that the head keeps
    its metric size:
      method "landmarks" (default): the fitted head points P_fit (68 landmarks + 2 eyeball
        centres, centred — what the fit measured) are matched in least squares by the scaled
        avatar's s·P(w'), P linear in w' → w' = <D, P_fit/s − P0> / <D, D> (closed form);
      method "mapping": the rig's weight↔scale mapping, scale(w') · s = scale(w_fit). Exact only
        for the F0 part of the head: the other identity deltas are not scaled by head_size, so
        e.g. the eye distance drifts by several mm for a 1.55 m avatar — hence not the default.
    Height depends on w' (the head grows about the neck), so s and w' are solved together by
    fixed-point iteration (it contracts: the head is a small part of the height). `basis` is the
    precomputed (19, V·3) stack of face and body deltas.

    ``metric_shapes`` (default): the other face shapes keep the size the fit measured too — the
    avatar is s·(M + w' D_hs) + (1 − s)·S, S = Σ_{k ≠ head_size} w_k (F_k − F0)
    (:func:`avatarbooth.rig.metric_head.restored_face_shapes`), and w' matches the head points
    with S at full size. Without it the scale shrank them: the jaw 3.6 % wider and the lower face
    6–7 % shorter over the eye width than the fitted M(w) on the London captures.

    face_weights (15,), body_weights (4,), height_m metres → BakedIdentity.
    """
    w = np.asarray(face_weights, np.float64).copy()
    v = np.asarray(body_weights, np.float64)
    if w.shape != (len(rig.face_names),) or v.shape != (len(rig.body_names),):
        raise ValueError(f"face weights {w.shape} / body weights {v.shape}: expected "
                         f"({len(rig.face_names)},) and ({len(rig.body_names)},)")
    if not np.all(np.isfinite(w)) or not np.all(np.isfinite(v)):
        raise ValueError("face or body weights contain NaN/inf")
    if not (0.5 <= height_m <= 2.5):
        raise ValueError(f"height {height_m!r} m is outside 0.5–2.5 m")
    nv = len(rig.neutral)
    k = list(rig.face_names).index(HEAD_SIZE)
    if basis is None:
        basis = np.concatenate([rig.face_deltas, rig.body_deltas]).reshape(len(w) + len(v), -1)
    skin_mask = skin_vertex_mask(rig) if skin_mask is None else skin_mask
    sole_mask = sole_vertex_mask(rig) if sole_mask is None else sole_mask
    scale_of, weight_of = mapping or head_scale_mapping(rig)
    w_fit = float(w[k])
    sigma = scale_of(w_fit)
    w0 = w.copy()
    w0[k] = 0.0
    coeffs = np.concatenate([w0, v]).astype(np.float32)
    mesh0 = rig.neutral.reshape(-1) + coeffs @ basis          # identity without head_size
    mesh0 = mesh0.reshape(nv, 3)
    d_hs = np.asarray(rig.face_deltas[k])
    y0, dy = mesh0[skin_mask, 1], d_hs[skin_mask, 1]
    floor = float(mesh0[sole_mask, 1].min())  # head_size does not move the soles
    S = np.zeros_like(mesh0)
    if metric_shapes:                         # the face shapes at full size: (1 − s) S added
        from avatarbooth.rig.metric_head import restored_face_shapes

        S = restored_face_shapes(rig, w, 0.0, basis=basis).astype(np.float32)
    yS = S[skin_mask, 1]

    def restore(scale):
        """(1/s − 1): the share of S the scaled mesh gets added before the scale."""
        return 1.0 / scale - 1.0 if metric_shapes else 0.0
    if method == "landmarks":
        # the fitted head geometry (68 landmarks + 2 eyeball centres, centred): P_fit; the
        # scaled avatar's s·(P0 + w' D) should match it in least squares -> closed form in w'
        P0, D, PS = _head_points(rig, mesh0), _head_points(rig, d_hs), _head_points(rig, S)
        Pf = P0 + w_fit * D
        P0c, Dc, Pfc, PSc = P0 - P0.mean(0), D - D.mean(0), Pf - Pf.mean(0), PS - PS.mean(0)
        q = head_point_weights(len(P0))

        def weight_for(scale):
            P0e = P0c + restore(scale) * PSc
            return float((q * Dc * (Pfc / scale - P0e)).sum() / (q * Dc * Dc).sum())
    elif method == "mapping":
        def weight_for(scale):
            return weight_of(sigma / scale)
    else:
        raise ValueError(f"head-size method {method!r}: expected 'landmarks' or 'mapping'")
    w_hs, s, clamped = w_fit, 1.0, False
    for _ in range(iterations):
        top = float((y0 + w_hs * dy + restore(s) * yS).max())
        s = height_m / (top - floor)
        w_new = weight_for(s)
        clamped = not (0.0 <= w_new <= 1.0)
        w_new = float(np.clip(w_new, 0.0, 1.0))
        if abs(w_new - w_hs) < 1e-9:
            w_hs = w_new
            break
        w_hs = w_new
    for _ in range(iterations):               # s at this w': the restored share depends on s
        s_new = height_m / (float((y0 + w_hs * dy + restore(s) * yS).max()) - floor)
        if abs(s_new - s) < 1e-12:
            break
        s = s_new
    mesh = mesh0 + np.float32(w_hs) * d_hs + np.float32(restore(s)) * S
    mesh[:, 1] -= np.float32(floor)
    mesh *= np.float32(s)
    w[k] = w_hs
    verts = mesh.astype(np.float32)
    if method == "landmarks":
        err = s * (P0c + restore(s) * PSc + w_hs * Dc) - Pfc
    else:
        P0, D = _head_points(rig, mesh0), _head_points(rig, d_hs)
        Pf, Pw = P0 + w_fit * D, P0 + w_hs * D
        err = s * (Pw - Pw.mean(0)) - (Pf - Pf.mean(0))
    head_rms = float(np.sqrt((err ** 2).sum(1).mean()))
    joints = np.asarray(rig.joint_positions(verts), np.float64)
    # the animation deltas were authored on a head of scale `anim_head_scale` (the real rig: the
    # source MakeHuman head, scale 1 = head_scale(0.5)); they grow with the head and the avatar
    anim_scale = s * scale_of(w_hs) / float(getattr(rig, "anim_head_scale", 1.0))
    return BakedIdentity(verts, joints, float(s), w, v.copy(), w_fit, float(w_hs), float(sigma),
                         bool(clamped), float(anim_scale), floor, head_rms)


def head_point_weights(n: int) -> np.ndarray:
    """(n, 1) least-squares weights of the head points: the two eyeball centres (the IPD a VR
    application relies on) count like 10 landmarks each."""
    q = np.ones((n, 1))
    q[-2:] = 10.0
    return q


def _head_points(rig, arr) -> np.ndarray:
    """(70, 3): the 68 landmark vertices and the 2 eyeball centres of a mesh (or of a delta field)."""
    arr = np.asarray(arr, np.float64)
    eyes = [arr[rig.eye_vertices[s]].mean(0) for s in ("right", "left")]
    return np.concatenate([arr[np.asarray(rig.landmark_vertices)], np.stack(eyes)])


def measure_avatar(rig, verts: np.ndarray, joints: np.ndarray, skin_mask=None, sole_mask=None) -> dict:
    """Measurements of the baked bind pose (metres): height, eye height, shoulder width.

    height: top of the skin over the floor (soles); eye_height: mean height of the two eyeball
    centres; shoulder_width: distance between the upper-arm joints (CMU LeftArm–RightArm, the
    shoulder joint centres; biacromial breadth is a few cm wider); eye centres (2, 3).
    """
    skin_mask = skin_vertex_mask(rig) if skin_mask is None else skin_mask
    sole_mask = sole_vertex_mask(rig) if sole_mask is None else sole_mask
    floor = float(verts[sole_mask, 1].min())
    top = float(verts[skin_mask, 1].max())
    eyes = np.asarray(rig.eye_centers(verts), float)
    names = list(rig.joint_names)
    la, ra = joints[names.index("LeftArm")], joints[names.index("RightArm")]
    return {
        "height_m": top - floor,
        "eye_height_m": float(eyes[:, 1].mean() - floor),
        "shoulder_width_m": float(np.linalg.norm(la - ra)),
        "eye_centers_m": eyes.tolist(),
        "floor_m": floor,
    }


def bare_head_texture(face_texture: np.ndarray, mask: np.ndarray, skin_tone=None) -> np.ndarray:
    """Face texture for a helmet-less avatar: the region outside the face mask takes the skin tone.

    With the helmet on, scalp, ears and neck-back are hidden; without it they would show the
    reference texture. I = m·I_face + (1 − m)·tone, m = I_mask (feathered, §5.1) together with the
    UV islands of eyeballs, teeth and tongue (ExportTemplate.bare_head_keep). `skin_tone` (3,) BGR
    from the texture builder; when absent, the median of the texture where m > 0.9.
    (1024, 1024, 3) uint8 BGR → same.
    """
    import cv2

    tex = np.ascontiguousarray(face_texture, dtype=np.uint8)
    m = np.asarray(mask, np.float32)
    if m.shape != tex.shape[:2]:
        m = cv2.resize(m, (tex.shape[1], tex.shape[0]), interpolation=cv2.INTER_LINEAR)
    if skin_tone is None:
        inner = tex[m > 0.9][::7]          # a subsample is plenty for a median
        tone = np.median(inner if len(inner) else tex.reshape(-1, 3)[::7], axis=0)
    else:
        tone = np.asarray(skin_tone, np.float64).reshape(3)
    flat = np.empty_like(tex)
    flat[:] = np.clip(np.round(tone), 0, 255).astype(np.uint8)
    return cv2.blendLinear(tex, flat, m, np.ascontiguousarray(1.0 - m))
