"""The exporter node: FaceShape + FaceTexture + BodyShape -> AvatarReady.
"""
from __future__ import annotations

import json
from pathlib import Path
import numpy as np
from avatarbooth.rig.helmet import helmet_on
from avatarbooth.runtime import Node, StageFailure
from .export import ExportError, _check_texture, export_avatar_full, get_template


# ---------------------------------------------------------------------------------------------
# the node

class Exporter(Node):
    """FaceShape + FaceTexture + BodyShape (joined by capture id) → avatar files → AvatarReady.

    Params: `out_dir` (or `out`: the OUT folder, default "out"), `helmet` (default true; a
    capture's overrides may carry `helmet`, and `hair`: the bare head's style or none),
    `brows_and_lashes` (auto | photo | meshes, hair.BROWS_AND_LASHES: the bare head's eyebrows and
    eyelashes from the face texture, or MakeHuman's cards; auto: the cards over the generic face
    only), `jpeg_quality`, `store` (optional capture store:
    the subject's name is read from STORE/<capture_id>/capture.json), `rig` (tests only).
    """

    name = "exporter"
    inputs = ["FaceShape", "FaceTexture", "BodyShape"]
    outputs = ["AvatarReady"]

    def setup(self):
        from avatarbooth.rig import load_rig

        from .hair import brows_and_lashes_setting

        self.brows_and_lashes = brows_and_lashes_setting(self.params.get("brows_and_lashes", "auto"),
                                                         "exporter: brows_and_lashes")

        self.rig = self.params.get("rig") or load_rig()
        self.template = get_template(self.rig)   # static parts once, at node start
        self.out = Path(self.params.get("out_dir") or self.params.get("out") or "out")
        self.store = self.params.get("store")   # optional: the capture store, to name the subject
        self.helmet = self.params.get("helmet", True)
        if not self.helmet:   # the bare head's hair textures prepared now, not in the first capture's export
            from avatarbooth.rig.hair_fit import HairAssetError, load_hair

            from .hair import exported_cutout

            try:
                for proxy in load_hair(self.rig).proxies.values():
                    exported_cutout(proxy)
            except HairAssetError:
                pass   # named by the export itself (its hair record says why nothing was drawn)

    def _subject(self, capture_id: str) -> str:
        return _exporter_subject(self.store, capture_id)

    def process(self, inputs, ctx):
        from avatarbooth.messages import AvatarReady

        cid = ctx.capture_id
        missing = [s for s in self.inputs if inputs.get(s) is None]
        if missing:
            raise StageFailure(f"capture {cid}: exporter is missing {', '.join(missing)}; re-run those stages")
        for schema, env in (getattr(ctx, "envelopes", None) or {}).items():
            other = getattr(env, "capture_id", cid)
            if other and other != cid:
                raise StageFailure(f"capture {cid}: {schema} belongs to capture {other}; the parts do not match")
        face, tex, body = inputs["FaceShape"], inputs["FaceTexture"], inputs["BodyShape"]
        size = int(self.rig.face_texture_size)
        if tex.size and int(tex.size) != size:
            raise StageFailure(f"capture {cid}: face texture is {tex.size}² but the rig's layout is {size}²; "
                               "rebuild it with the texture stage for this rig")
        try:
            img = _check_texture(tex.image if tex.image.size else bytes(tex.png), size, cid)   # pixels, or a PNG
            helmet = helmet_on(self.helmet, ctx.overrides)   # a capture's overrides may choose
            tone = list(tex.skin_tone) if len(tex.skin_tone or []) == 3 else None
            extras = {"subject": self._subject(cid), "run_id": getattr(ctx, "run_id", ""),
                      "height_method": body.height_method, "gender": dict(body.gender or {}),
                      "face_rms_mm": float(face.rms_mm) if np.isfinite(face.rms_mm) else None,
                      "ipd_mm_landmarks": _finite(face.ipd_mm_landmarks),
                      "ipd_mm_eyeballs": _finite(face.ipd_mm_eyeballs), "texture_camera": tex.camera,
                      "ipd_uncertainty_mm": _finite(face.ipd_uncertainty_mm),
                      "height_uncertainty_m": _finite(body.height_uncertainty_m)}
            hair = {"hair_class": tex.hair_class or None, "hair_rgb": list(tex.hair_rgb) or None,
                    "eyebrow_rgb": list(tex.eyebrow_rgb) or None, "iris_rgb": list(tex.iris_rgb) or None,
                    "style": (ctx.overrides or {}).get("hair"), "gender": (body.gender or {}).get("label"),
                    "brows_and_lashes": _resolve_brows_and_lashes(self.brows_and_lashes, ctx.overrides)}
            res = export_avatar_full(self.rig, cid, dict(face.weights), dict(body.weights), body.height_m,
                                     face.ipd_mm, img, self.out, helmet=helmet, extras=extras, skin_tone=tone,
                                     jpeg_quality=int(self.params.get("jpeg_quality", 90)),
                                     template=self.template, hair=hair,
                                     landmark_offsets=(np.asarray(face.landmark_offsets, np.float64)
                                                       if len(face.landmark_offsets or []) == 68 else None))
        except ExportError as exc:
            raise StageFailure(str(exc)) from None
        ctx.log("avatar exported", files=res.files, export_ms=round(res.timings_ms["export_ms"], 1))
        folded = (res.sidecar.get("unfolded") or {}).get("detail")
        if folded:   # the files fail `avatarbooth validate`'s geometry check: say so now
            ctx.log(folded, level="warning")
        # AvatarReady names the avatar files (glb, vrm, json); face.jpg is found through the index
        files = {k: res.files[k] for k in ("glb", "vrm", "json")}
        return [AvatarReady(files=files, ipd_mm=float(face.ipd_mm), height_m=float(res.sidecar["height_m"]),
                            subject=extras["subject"], timings_ms={"export": res.timings_ms["export_ms"]})]


def _resolve_brows_and_lashes(setting: str, overrides: dict | None) -> str:
    """The exporter's ``brows_and_lashes`` for one capture: "auto" is "meshes" over the generic
    face (the ``generic_face`` override: no photo brows in the texture), else "photo"."""
    if setting != "auto":
        return setting
    return "meshes" if (overrides or {}).get("generic_face") else "photo"


def _exporter_subject(store, capture_id: str) -> str:
    """The subject's name for a capture: STORE/<id>/capture.json, else the store's catalogue."""
    if not store:
        return ""
    try:
        subject = json.loads((Path(store) / capture_id / "capture.json").read_text()).get("subject", "")
        if subject:
            return str(subject)
    except (OSError, ValueError, AttributeError):
        pass
    db = Path(store) / "catalogue.sqlite"
    if db.is_file():
        import sqlite3

        from avatarbooth.store import Catalogue

        try:
            catalogue = Catalogue(db, read_only=True)
            try:
                row = catalogue.get(capture_id)
            finally:
                catalogue.close()
            return str(row.get("subject") or "") if row else ""
        except sqlite3.Error:
            return ""
    return ""


def _finite(x):
    try:
        x = float(x)
    except (TypeError, ValueError):
        return None
    return x if np.isfinite(x) else None

