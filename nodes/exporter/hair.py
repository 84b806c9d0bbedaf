"""The bare head's hair, eyebrows and eyelashes for one export (without the helmet only).

:func:`hair_proxies` picks the style (the operator's ``--hair NAME|none`` first, else the default
style of the class the texture stage measured in the photo), fits the style, the eyebrows and the
eyelashes to the baked identity (avatarbooth.rig.hair_fit: the same face and body weights as the
skin) and tints them with the measured colours.
"""
from __future__ import annotations

import numpy as np

from avatarbooth.gltf.hair import DEFAULT_RGB, ProxyMesh, bled_cutout, tinted_proxy_texture
from avatarbooth.rig.hair_fit import HairAssetError, cut_clear_of_eyes, fit_hair_to_head, fit_proxy, load_hair

def exported_cutout(proxy) -> bytes:
    """A proxy's cut-out texture as exported (PNG bytes): no black under the strands' edges
    (:func:`avatarbooth.gltf.hair.bleed_into_transparent`), the hair's dark rims filled too, the
    eyebrows' and eyelashes' soft rims kept; cached per texture and process."""
    return bled_cutout(proxy.png, proxy.kind == "hair")


#: how far above the skin the eyebrows are drawn (metres)
EYEBROW_LIFT_M = 0.0006


def unfold_proxy(rig, proxy, name: str, pos, bound, scale: float):
    """``pos`` (n, 3) m, a proxy fitted to the head, with the fit's push (``pos − bound``, bound
    the proxy placed by the weights alone) damped where it turns a triangle past the geometry
    check (``geometry.unfold_identity`` against the proxy on the mid identity, as the check of
    the exported file). Returns (positions (n, 3), the triangles kept, how many were left out:
    those the damping could not clear)."""
    import numpy as np

    from avatarbooth.gltf.geometry import FoldCheck, unfold_identity

    hit = _proxy_checks.get((id(rig), name))
    if hit is None or hit[0] is not rig:
        w = np.full(len(rig.face_names), 0.5)      # the mid identity, as geometry.template_mesh
        ref = np.asarray(proxy.neutral, np.float64) + np.tensordot(w, np.asarray(proxy.face, np.float64), 1)
        hit = _proxy_checks[(id(rig), name)] = (rig, FoldCheck(ref, proxy.tris))
    check = hit[1]
    res = unfold_identity(pos, np.asarray(pos, np.float64) - np.asarray(bound, np.float64), check, scale)
    left = check.failing(np.asarray(res.vertices, np.float64), scale)
    # what is still turned was turned by the proxy's own shapes (a strand of a ponytail over the
    # shoulders of a large body): those few cards are left out, not drawn flipped
    keep = np.ones(len(check.tris), bool)
    keep[left] = False
    return res.vertices, np.asarray(proxy.tris)[keep], int(len(left))


#: (id(rig), proxy name) → (rig, FoldCheck), built once per rig and proxy
_proxy_checks: dict = {}


#: where the bare head's eyebrows and eyelashes come from (the exporter's ``brows_and_lashes``):
#: "photo" — the face texture's own (the photo's, or I_ref's painted ones); "meshes" — MakeHuman's
#: eyebrow and eyelash cards over the face, tinted to the photo's brow colour. Measured with
#: ``eval likeness --no-helmet`` on the 20 London captures (seed 1, --photo-shape): the cards
#: drew a generic arc outlined over the subject's brows and a ring of dark spikes round each eye
#: in the consumer's render; without them the mean distance to the photo fell 0.555 -> 0.520,
#: verified 15 -> 17 of 20, ranked first 19 -> 20 (without the eyebrows alone 0.524, without the
#: eyelashes alone 0.553). "auto" (the node's default) is "photo" unless the capture asked for
#: the generic face (§7), where the cards give it the photo's brow colour.
BROWS_AND_LASHES = ("auto", "photo", "meshes")


def brows_and_lashes_setting(value, where: str = "brows_and_lashes") -> str:
    """``value`` as one of :data:`BROWS_AND_LASHES`; ValueError naming ``where`` and the choices."""
    value = str(value)
    if value not in BROWS_AND_LASHES:
        raise ValueError(f"{where} must be one of {', '.join(BROWS_AND_LASHES)}, not {value!r}")
    return value


def brows_and_lashes(hair: dict | None) -> str:
    """"photo" or "meshes" for a ``hair`` dict (its "brows_and_lashes"; absent or "auto": "photo")."""
    value = brows_and_lashes_setting((hair or {}).get("brows_and_lashes") or "photo")
    return "photo" if value == "auto" else value


def hair_proxies(rig, baked, hair: dict | None, capture_id: str, skin_normals=None) -> tuple[list, dict]:
    """(ProxyMesh list, sidecar record) for one avatar. ``hair``: the photo's measurements
    {"hair_class", "hair_rgb", "eyebrow_rgb", "iris_rgb"} (sRGB 0–255, each optional), the
    subject's "gender" (female | male), the operator's {"style": NAME | "none"} and
    "brows_and_lashes" (:data:`BROWS_AND_LASHES`: the eyebrow and eyelash cards only with
    "meshes"); skin_normals (V, 3) of the baked mesh (the hair is moved
    out where the subject's head or ears would poke through it). Raises ValueError naming the styles for an unknown
    style; without hair assets for this rig the avatar keeps a bare scalp (recorded in the
    sidecar)."""
    hair = dict(hair or {})
    try:
        assets = load_hair(rig)
    except HairAssetError as exc:
        return [], {"drawn": False, "reason": str(exc)}
    requested = hair.get("style") or None
    style = assets.style_for(requested, hair.get("hair_class"), hair.get("gender"))
    # a style the operator chose over a head the photo showed bald has no hair colour measured:
    # it takes the eyebrows' (they mostly match the hair)
    colours = {"hair": hair.get("hair_rgb") or hair.get("eyebrow_rgb"),
               "eyebrows": hair.get("eyebrow_rgb") or hair.get("hair_rgb"), "eyelashes": None}
    # the photo's own eyebrows and eyelashes are in the face texture; MakeHuman's cards over them
    # drew a generic brow arc and spiky lashes on the subject's (20 London subjects: mean
    # distance to the photo 0.555 with them, 0.520 without, BROWS_AND_LASHES)
    cards = brows_and_lashes(hair) == "meshes"
    names = ([style] if style else []) + ([assets.eyebrows, assets.eyelashes] if cards else [])
    out, pushed, left_out, cuts = [], 0, {}, []
    for name in names:
        p = assets.proxies[name]
        rgb = colours.get(p.kind)
        if rgb is None or len(rgb) != 3:
            rgb = DEFAULT_RGB[p.kind]
        bound = fit_proxy(p, baked.face_weights, baked.body_weights, baked.floor_offset, baked.scale)
        if p.kind == "hair" and skin_normals is not None:
            pos, pushed = fit_hair_to_head(p, baked, skin_normals, rig)
        elif p.kind == "eyebrows" and skin_normals is not None:
            # bound a fraction of a millimetre under the rig's brow: lifted onto the skin, else
            # only their edge shows, as a thin line
            pos, _ = fit_hair_to_head(p, baked, skin_normals, rig, passes=2, margin_m=EYEBROW_LIFT_M)
        else:   # the eyelashes sit on the lids as bound
            pos = bound
        tris = p.tris
        if pos is not bound:   # the push onto the head may crease a strand: damped back there
            pos, tris, n_out = unfold_proxy(rig, p, name, pos, bound, baked.scale)
            if n_out:
                left_out[name] = n_out
        uv, anim = p.uv, p.anim
        if p.kind == "hair":   # a fringe is cut at the brows (a straight edge) so it never hides an eye
            per_vertex = (uv,) if anim is None else (uv, np.asarray(anim).transpose(1, 0, 2))
            pos, tris, cut, cuts = cut_clear_of_eyes(pos, tris, baked.vertices[rig.landmark_vertices], per_vertex)
            uv = cut[0]
            anim = None if anim is None else np.ascontiguousarray(cut[1].transpose(1, 0, 2))
        png, factor = tinted_proxy_texture(exported_cutout(p), rgb, assets.texture_mean_linear(name))
        out.append(ProxyMesh(p.kind, name, pos, uv, tris, png, factor, anim))
    record = {"drawn": True, "style": style or "none", "chosen_by": "operator" if requested else "photo",
              "hair_class": hair.get("hair_class"), "gender": hair.get("gender"), "hair_rgb": hair.get("hair_rgb"),
              "eyebrow_rgb": hair.get("eyebrow_rgb"), "iris_rgb": hair.get("iris_rgb"),
              "brows_and_lashes": "meshes" if cards else "photo",
              "eyebrows": assets.eyebrows if cards else None, "eyelashes": assets.eyelashes if cards else None,
              "hair_vertices_pushed_out": pushed,
              "triangles_left_out": left_out,
              # the fringe's cut points, appended to the style's vertices: [a, b, s] each, at a + s (b − a)
              "fringe_cut": [[int(a), int(b), round(float(t), 6)] for a, b, t in cuts]}
    return out, record
