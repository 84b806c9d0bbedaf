"""The `VRMC_vrm` (VRM 1.0) extension of an exported avatar.

VRM 1.0 chapters (vrm-c/vrm-specification, specification/VRMC_vrm-1.0): humanoid (bone → node),
expressions (presets bound to morph targets), lookAt (type expression, bound to the ARKit eyeLook
units), firstPerson (the head mesh — face, eyes, mouth — and the helmet thirdPersonOnly, the body
"auto" so a consumer cuts its head-skinned scalp, ears and neck from the wearer's view), meta (a captured person's likeness: the most restrictive permissions).
"""
from __future__ import annotations

import numpy as np

from .names import (CMU_TO_VRM, cmu_name, VRM_OVERRIDE_BLINK, VRM_OVERRIDE_MOUTH, VRM_PRESETS,
                    VRM_REQUIRED_BONES)

VRM_LICENSE_URL = "https://vrm.dev/licenses/1.0/"

#: the most restrictive VRM 1.0 meta permissions (the spec's defaults, written out explicitly)
RESTRICTIVE_META = {
    "avatarPermission": "onlyAuthor",
    "allowExcessivelyViolentUsage": False,
    "allowExcessivelySexualUsage": False,
    "commercialUsage": "personalNonProfit",
    "allowPoliticalOrReligiousUsage": False,
    "allowAntisocialOrHateUsage": False,
    "creditNotation": "required",
    "allowRedistribution": False,
    "modification": "prohibited",
}
_META_ENUMS = {
    "avatarPermission": {"onlyAuthor", "onlySeparatelyLicensedPerson", "everyone"},
    "commercialUsage": {"personalNonProfit", "personalProfit", "corporation"},
    "creditNotation": {"required", "unnecessary"},
    "modification": {"prohibited", "allowModification", "allowModificationRedistribution"},
}


def humanoid_bones(joint_names) -> dict:
    """{vrm bone: {"node": joint index}} for the CMU joints present (joint i is node i)."""
    names = [cmu_name(n) for n in joint_names]
    bones = {CMU_TO_VRM[n]: {"node": i} for i, n in enumerate(names) if n in CMU_TO_VRM}
    missing = [b for b in VRM_REQUIRED_BONES if b not in bones]
    if missing:
        raise ValueError(f"the rig's skeleton lacks VRM required bones {missing}")
    return bones


def expressions(morph_nodes: dict[int, list[str]]) -> dict:
    """Preset and custom expressions bound to morph targets.

    morph_nodes: {node index: target names of that node's mesh}. Presets follow
    names.VRM_PRESETS (aa→viseme_aa, ih→viseme_I, ou→viseme_U, ee→viseme_E, oh→viseme_O,
    blinks→eyeBlink*, look*→eyeLook*, emotions→ARKit combinations); every animation morph is
    also a custom expression of its own name (viseme_PP, jawOpen, ...), so a consumer can drive
    the full 15-viseme lip sync and ARKit face tracking through VRM.
    """
    def binds(pairs):
        out = []
        for name, weight in pairs:
            for node, names in morph_nodes.items():
                if name in names:
                    out.append({"node": int(node), "index": names.index(name), "weight": float(weight)})
        return out

    preset = {}
    for name, pairs in VRM_PRESETS.items():
        preset[name] = {
            "isBinary": False,
            "morphTargetBinds": binds(pairs),
            "overrideBlink": VRM_OVERRIDE_BLINK.get(name, "none"),
            "overrideLookAt": "none",
            "overrideMouth": VRM_OVERRIDE_MOUTH.get(name, "none"),
        }
    all_names = []
    for names in morph_nodes.values():
        all_names += [n for n in names if n not in all_names]
    custom = {n: {"isBinary": False, "morphTargetBinds": binds([(n, 1.0)]), "overrideBlink": "none",
                  "overrideLookAt": "none", "overrideMouth": "none"}
              for n in all_names if n not in preset}
    return {"preset": preset, "custom": custom}


def look_at(offset_from_head: np.ndarray, horizontal_deg: float = 30.0, vertical_deg: float = 25.0) -> dict:
    """lookAt of type expression: yaw/pitch (degrees) → lookLeft/Right/Up/Down weights 0..1."""
    def rm(deg):
        return {"inputMaxValue": float(deg), "outputScale": 1.0}

    return {
        "type": "expression",
        "offsetFromHeadBone": [float(x) for x in offset_from_head],
        "rangeMapHorizontalInner": rm(horizontal_deg),
        "rangeMapHorizontalOuter": rm(horizontal_deg),
        "rangeMapVerticalDown": rm(vertical_deg),
        "rangeMapVerticalUp": rm(vertical_deg),
    }


def meta(capture_id: str, rig_version: str, overrides: dict | None = None, subject: str = "") -> dict:
    """VRM meta naming the subject, with the most restrictive permissions unless `overrides`
    relaxes them explicitly. The licence is the VRM Public License 1.0 (licenseUrl) under those
    permissions; the template rig's CC0 origin is credited in thirdPartyLicenses."""
    subject = str(subject or "").strip()
    who = subject or "the captured person"
    m = {
        "name": f"{subject} (avatarbooth capture {capture_id})" if subject else f"avatarbooth avatar {capture_id}",
        "version": rig_version,
        "authors": ["avatarbooth capture station"],
        "copyrightInformation": f"Likeness of {who}; all rights reserved by that person.",
        "licenseUrl": VRM_LICENSE_URL,
        "thirdPartyLicenses": "Template rig derived from MakeHuman assets (CC0 1.0).",
        **RESTRICTIVE_META,
    }
    for key, value in (overrides or {}).items():
        if key in _META_ENUMS and value not in _META_ENUMS[key]:
            raise ValueError(f"VRM meta {key}={value!r}: expected one of {sorted(_META_ENUMS[key])}")
        m[key] = value
    return m


_STATIC: dict = {}


def _static_parts(joint_names, morph_nodes):
    """humanoid and expressions depend only on the skeleton and the morph layout: built once."""
    key = (tuple(joint_names), tuple((n, tuple(v)) for n, v in sorted(morph_nodes.items())))
    parts = _STATIC.get(key)
    if parts is None:
        if len(_STATIC) > 16:
            _STATIC.clear()
        parts = _STATIC[key] = ({"humanBones": humanoid_bones(joint_names)}, expressions(morph_nodes))
    return parts


def vrmc_vrm(joint_names, morph_nodes: dict[int, list[str]], first_person: dict[int, str],
             look_offset: np.ndarray, capture_id: str, rig_version: str, meta_overrides=None,
             subject: str = "") -> dict:
    """The complete `extensions.VRMC_vrm` object (specVersion 1.0). Treat the result as read-only
    (its humanoid and expressions objects are shared between exports)."""
    humanoid, exprs = _static_parts(joint_names, morph_nodes)
    return {
        "specVersion": "1.0",
        "meta": meta(capture_id, rig_version, meta_overrides, subject),
        "humanoid": humanoid,
        "firstPerson": {"meshAnnotations": [{"node": int(n), "type": t} for n, t in first_person.items()]},
        "lookAt": look_at(look_offset),
        "expressions": exprs,
    }
