"""Exporter: the customised avatar as game-engine-ready .glb (glTF 2.0) and .vrm (VRM 1.0).

Paper §4 (the rig), §5.3.1 (height scaling and the head-size compensation), §6.2 (avatars
enrolled in the VR application as they are exported). DESIGN.md "Outputs": per capture
OUT/<capture_id>/avatar.glb, avatar.vrm, avatar.json (sidecar), each written atomically, and
OUT/index.json listing the enrolled avatars.

Stage function: `export_avatar(rig, capture_id, face_weights, body_weights, height_m, ipd_mm,
face_texture, out_dir, helmet=True, extras=None) -> {"glb", "vrm", "json"}`.
Node: `Exporter` (FaceShape + FaceTexture + BodyShape → AvatarReady).
Commands: `avatarbooth export`, `avatarbooth validate FILE... --json`, `avatarbooth bench-export`.
"""
from __future__ import annotations

import json
import os
import sys
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from avatarbooth.runtime import Node, StageFailure

EXPORT_BUDGET_S = 0.15
MAX_FILE_BYTES = 8 * 1024 * 1024
INDEX_NAME = "index.json"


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


def write_atomic(path: Path, chunks) -> int:
    """Write bytes chunks to `path` via a temporary file in the same folder and a rename."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp.{os.getpid()}.{uuid.uuid4().hex[:8]}")
    n = 0
    try:
        with open(tmp, "wb") as f:
            for c in chunks:
                f.write(c)
                n += len(c)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return n


def _glb_chunks(doc: dict, binary: bytes) -> list:
    from avatarbooth.gltf.glb import glb_chunks

    return glb_chunks(doc, binary)


def _now_iso() -> str:
    from datetime import datetime, timezone

    return datetime.now(timezone.utc).isoformat(timespec="milliseconds").replace("+00:00", "Z")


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
    tone is carried onto the bare head, option `skin_tone` (3,) BGR); extras: dict stored in the
    sidecar (subject, uncertainties, qa...). Other options: `vrm_meta` (relax the VRM permissions
    explicitly), `update_index` (default True), `jpeg_quality` (face texture, default 90).
    """
    return export_avatar_full(rig, capture_id, face_weights, body_weights, height_m, ipd_mm, face_texture,
                              out_dir, helmet=helmet, extras=extras, **opts).files


def export_avatar_full(rig, capture_id, face_weights, body_weights, height_m, ipd_mm, face_texture, out_dir,
                       helmet=True, extras=None, *, skin_tone=None, vrm_meta=None, update_index=True,
                       jpeg_quality=90, template=None) -> ExportResult:
    """`export_avatar` returning the sidecar, file sizes and timings as well."""
    import cv2

    from avatarbooth.gltf import vrm as vrm_ext
    from avatarbooth.gltf.identity import bake_identity, bare_head_texture, measure_avatar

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

    baked = bake_identity(rig, w, v, height_m, basis=tpl.basis, skin_mask=tpl.skin_mask,
                          sole_mask=tpl.sole_mask, mapping=tpl.mapping)
    meas = measure_avatar(rig, baked.vertices, baked.joints, tpl.skin_mask, tpl.sole_mask)
    t1 = time.perf_counter()
    timings["bake_ms"] = (t1 - t0) * 1e3

    if not helmet:
        tex = bare_head_texture(tex, tpl.bare_head_keep, skin_tone)
    ok, jpg = cv2.imencode(".jpg", tex, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
    if not ok:
        raise ExportError(f"capture {capture_id}: could not encode the face texture")
    face_image = jpg.tobytes()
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
    eyes = np.asarray(meas["eye_centers_m"])
    head_j = baked.joints[list(rig.joint_names).index("Head")]
    look_offset = np.float32(eyes.mean(0) - head_j)

    def vrm_builder(morph_nodes, first_person):
        return vrm_ext.vrmc_vrm(rig.joint_names, morph_nodes, first_person, look_offset, capture_id,
                                str(rig.version), vrm_meta)

    glb_doc, vrm_doc, binary = tpl.build(baked, face_image, "image/jpeg", helmet=helmet,
                                         asset_extras=asset_extras, vrm_builder=vrm_builder)
    t3 = time.perf_counter()
    timings["build_ms"] = (t3 - t2) * 1e3

    cap_dir, root = _capture_dir(out_dir, capture_id)
    cap_dir.mkdir(parents=True, exist_ok=True)
    paths = {"glb": cap_dir / "avatar.glb", "vrm": cap_dir / "avatar.vrm", "json": cap_dir / "avatar.json"}
    chunks = {"glb": _glb_chunks(glb_doc, binary), "vrm": _glb_chunks(vrm_doc, binary)}
    for k, c in chunks.items():
        n = sum(len(x) for x in c)
        if n > MAX_FILE_BYTES:
            raise ExportError(f"capture {capture_id}: avatar.{k} would be {n / 1e6:.1f} MB, over the 8 MB limit")
    sizes = {k: write_atomic(paths[k], c) for k, c in chunks.items()}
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
                         "centres in least squares (paper §5.3.1); rms_to_fit_mm is the residual"},
        "subject": extras.get("subject", ""),
        "files": {"glb": "avatar.glb", "vrm": "avatar.vrm"},
        "sizes_bytes": dict(sizes),
        "exported_at": _now_iso(),
        "extras": extras,
    }
    js = json.dumps(sidecar, indent=1, default=_json_default, allow_nan=False).encode()
    sizes["json"] = write_atomic(paths["json"], [js])
    t4 = time.perf_counter()
    timings["write_ms"] = (t4 - t3) * 1e3
    if update_index:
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


# ---------------------------------------------------------------------------------------------
# OUT/index.json

def update_index(out_root, capture_id: str | None = None) -> dict:
    """Rewrite OUT/index.json listing the enrolled avatars (atomic, under a lock); returns it.

    Safe against concurrent exporters: the index is rewritten while holding an exclusive lock on
    OUT/.index.lock and renamed into place, so a reader (the VR application watching the folder)
    never sees a partial index. With `capture_id` (what an export does) only that capture's
    entry is refreshed and entries whose files are gone are dropped; without it, or when the
    index is missing or unreadable, the index is rebuilt from every OUT/*/avatar.json.
    """
    return update_index_file(out_root, capture_id)


def _index_entry(cap: Path) -> dict | None:
    try:
        meta = json.loads((cap / "avatar.json").read_text())
    except (OSError, ValueError):
        return None
    if not all((cap / f).is_file() for f in ("avatar.glb", "avatar.vrm")):
        return None
    return {
        "capture_id": meta.get("capture_id", cap.name),
        "subject": meta.get("subject", ""),
        "exported_at": meta.get("exported_at", ""),
        "height_m": meta.get("height_m"),
        "ipd_mm": meta.get("ipd_mm"),
        "helmet": meta.get("helmet"),
        "glb": f"{cap.name}/avatar.glb",
        "vrm": f"{cap.name}/avatar.vrm",
        "json": f"{cap.name}/avatar.json",
    }


def update_index_file(out_root, capture_id: str | None = None) -> dict:
    """The work of :func:`update_index` (an exclusive flock on OUT/.index.lock, then an atomic rewrite)."""
    import fcntl

    root = Path(out_root)
    root.mkdir(parents=True, exist_ok=True)
    with open(root / ".index.lock", "a+b") as lock:
        deadline = time.monotonic() + 10.0
        while True:
            try:
                fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() > deadline:
                    raise TimeoutError(f"{root / '.index.lock'} held for over 10 s by another exporter")
                time.sleep(0.005)
        try:
            old = None
            if capture_id is not None:
                try:
                    old = json.loads((root / INDEX_NAME).read_text())["avatars"]
                except (OSError, ValueError, KeyError, TypeError):
                    old = None
            if old is not None:
                entries = [e for e in old if isinstance(e, dict) and e.get("capture_id") != capture_id
                           and (root / str(e.get("glb", ""))).is_file()]
                new = _index_entry(root / capture_id)
                if new is not None:
                    entries.append(new)
            else:
                entries = [e for e in (_index_entry(side.parent) for side in sorted(root.glob("*/avatar.json")))
                           if e is not None]
            entries.sort(key=lambda e: (str(e.get("exported_at", "")), str(e.get("capture_id", ""))))
            index = {"version": 1, "updated_at": _now_iso(), "avatars": entries}
            write_atomic(root / INDEX_NAME, [json.dumps(index, indent=1).encode()])
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)
    return index


# ---------------------------------------------------------------------------------------------
# the node

class Exporter(Node):
    """FaceShape + FaceTexture + BodyShape (joined by capture id) → avatar files → AvatarReady.

    Params: `out_dir` (or `out`: the OUT folder, default "out"), `helmet` (default true; a
    capture's overrides may carry `helmet`), `jpeg_quality`, `store` (optional capture store:
    the subject's name is read from STORE/<capture_id>/capture.json), `rig` (tests only).
    """

    name = "exporter"
    inputs = ["FaceShape", "FaceTexture", "BodyShape"]
    outputs = ["AvatarReady"]

    def setup(self):
        from avatarbooth.rig import load_rig

        self.rig = self.params.get("rig") or load_rig()
        self.template = get_template(self.rig)   # static parts once, at node start
        self.out = Path(self.params.get("out_dir") or self.params.get("out") or "out")
        self.store = self.params.get("store")   # optional: the capture store, to name the subject
        self.helmet = _as_bool(self.params.get("helmet", True))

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
            img = _check_texture(bytes(tex.png), size, cid)
            helmet = self.helmet
            if "helmet" in (ctx.overrides or {}):   # a per-capture choice from the CaptureRequest
                helmet = _as_bool(ctx.overrides["helmet"])
            tone = list(tex.skin_tone) if len(tex.skin_tone or []) == 3 else None
            extras = {"subject": self._subject(cid), "run_id": getattr(ctx, "run_id", ""),
                      "height_method": body.height_method, "gender": dict(body.gender or {}),
                      "face_rms_mm": float(face.rms_mm) if np.isfinite(face.rms_mm) else None,
                      "ipd_mm_landmarks": _finite(face.ipd_mm_landmarks),
                      "ipd_mm_eyeballs": _finite(face.ipd_mm_eyeballs), "texture_camera": tex.camera}
            res = export_avatar_full(self.rig, cid, dict(face.weights), dict(body.weights), body.height_m,
                                     face.ipd_mm, img, self.out, helmet=helmet, extras=extras, skin_tone=tone,
                                     jpeg_quality=int(self.params.get("jpeg_quality", 90)),
                                     template=self.template)
        except ExportError as exc:
            raise StageFailure(str(exc)) from None
        ctx.log("avatar exported", files=res.files, export_ms=round(res.timings_ms["export_ms"], 1))
        return [AvatarReady(files=res.files, ipd_mm=float(face.ipd_mm), height_m=float(res.sidecar["height_m"]),
                            subject=extras["subject"], timings_ms={"export": res.timings_ms["export_ms"]})]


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

        try:
            con = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=2.0)
            try:
                row = con.execute("SELECT subject FROM captures WHERE capture_id = ?", (capture_id,)).fetchone()
            finally:
                con.close()
            return str(row[0]) if row and row[0] else ""
        except sqlite3.Error:
            return ""
    return ""


def _finite(x):
    try:
        x = float(x)
    except (TypeError, ValueError):
        return None
    return x if np.isfinite(x) else None


def _as_bool(x) -> bool:
    if isinstance(x, str):
        return x.strip().lower() not in ("0", "false", "no", "off", "")
    return bool(x)


# ---------------------------------------------------------------------------------------------
# commands

def _load_rig(args):
    """The template rig (or the stand-in with --test-rig); ExportError when it does not load."""
    if getattr(args, "test_rig", False):
        from avatarbooth.gltf.testrig import load_test_rig

        return load_test_rig()
    from avatarbooth.rig import RigError, load_rig

    try:
        return load_rig()
    except RigError as exc:
        raise ExportError(f"{exc}; or use --test-rig for the stand-in rig") from None


def _json_arg(value: str, option: str):
    """A JSON list/dict given inline or as the path of a file holding one."""
    try:
        text = Path(value).read_text() if os.path.exists(value) else value
        return json.loads(text)
    except (OSError, ValueError) as exc:
        raise ExportError(f"{option} {value!r} is neither a JSON list/dict nor a readable JSON file ({exc}); "
                          f"give e.g. {option} '[0.5, 0.5, ...]' or a file holding one") from None


def _demo_inputs(rig, seed: int):
    rng = np.random.default_rng(seed)
    w = rng.uniform(0.2, 0.8, len(rig.face_names))
    v = rng.uniform(0.0, 0.6, len(rig.body_names))
    tex = rig.reference_texture()
    return w, v, tex


def _cmd_export(args) -> int:
    import cv2

    try:
        rig = _load_rig(args)
        w, v, tex = _demo_inputs(rig, args.seed)
        if args.face_weights:
            w = _json_arg(args.face_weights, "--face-weights")
        if args.body_weights:
            v = _json_arg(args.body_weights, "--body-weights")
        if args.face_texture:
            tex = cv2.imread(args.face_texture, cv2.IMREAD_COLOR)
            if tex is None:
                raise ExportError(f"cannot read face texture {args.face_texture}; give a 1024² PNG/JPEG "
                                  "in the rig's face layout")
        res = export_avatar_full(rig, args.capture_id, w, v, args.height, args.ipd, tex, args.out,
                                 helmet=not args.no_helmet)
    except ExportError as exc:
        print(f"export: {exc}", file=sys.stderr)
        return 1
    out = {"files": res.files, "sizes_bytes": res.sizes, "timings_ms": res.timings_ms,
           "height_m": res.sidecar["height_m"], "ipd_mm": res.sidecar["ipd_mm"]}
    if args.json:
        print(json.dumps(out))
    else:
        for k, p in res.files.items():
            print(f"{k:5s} {p}  {res.sizes[k] / 1e6:.2f} MB")
        print(f"export {res.timings_ms['export_ms']:.1f} ms (budget {EXPORT_BUDGET_S * 1e3:.0f} ms), plus "
              f"{res.timings_ms['template_ms']:.0f} ms one-off preparation of the rig's static parts")
    return 0


def _cmd_validate(args) -> int:
    from avatarbooth.gltf.validate import validate_files

    try:
        reports = validate_files(args.files, khronos=not args.no_khronos)
    except RuntimeError as exc:
        print(f"validate: {exc}", file=sys.stderr)
        return 1
    ok = all(r["ok"] for r in reports)
    if args.json:
        print(json.dumps({"ok": ok, "files": reports}))
    else:
        for r in reports:
            k = r.get("khronos") or {}
            print(f"{'OK  ' if r['ok'] else 'FAIL'} {r['file']}: khronos errors={k.get('errors')} "
                  f"warnings={k.get('warnings')} infos={k.get('infos')}; "
                  f"checks failed={[c['check'] for c in r['checks'] if not c['ok'] and c['severity'] == 'error']} "
                  f"warned={[c['check'] for c in r['checks'] if not c['ok'] and c['severity'] != 'error']}")
            for c in r["checks"]:
                if not c["ok"]:
                    print(f"      {c['severity']} {c['check']}: {c['detail']}")
            for m in (k.get("messages") or [])[:20]:
                print(f"      {m['severity']} {m['code']} {m.get('pointer', '')}: {m['message']}")
    return 0 if ok else 1


def _cmd_bench(args) -> int:
    import tempfile

    try:
        rig = _load_rig(args)
    except ExportError as exc:
        print(f"bench-export: {exc}", file=sys.stderr)
        return 1
    t0 = time.perf_counter()
    _TEMPLATES.clear()
    tpl = get_template(rig)
    setup_s = time.perf_counter() - t0
    times, cpu, sizes, parts = [], [], None, {}
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.n + 1):
            w, v, tex = _demo_inputs(rig, i)
            c0 = time.process_time()
            res = export_avatar_full(rig, f"bench{i:03d}", w, v, 1.5 + 0.4 * (i % 5) / 4, 63.0, tex, tmp,
                                     helmet=not args.no_helmet, template=tpl)
            if i == 0:
                continue  # warm-up
            times.append(res.timings_ms["export_ms"] / 1e3)
            cpu.append(time.process_time() - c0)
            for k, x in res.timings_ms.items():
                parts.setdefault(k, []).append(x)
            sizes = res.sizes
    t = np.array(times)
    out = {"n": len(t), "template_setup_s": round(setup_s, 3), "export_s_p50": round(float(np.median(t)), 4),
           "export_s_p95": round(float(np.percentile(t, 95)), 4), "export_s_max": round(float(t.max()), 4),
           "export_cpu_s_p50": round(float(np.median(cpu)), 4),
           "load_average_1min": round(os.getloadavg()[0], 2), "cpus": os.cpu_count(),
           "budget_s": EXPORT_BUDGET_S, "within_budget": bool(np.median(t) <= EXPORT_BUDGET_S),
           "stages_ms_p50": {k: round(float(np.median(x)), 2) for k, x in parts.items()},
           "sizes_bytes": sizes, "max_file_bytes": MAX_FILE_BYTES, "rig_version": str(rig.version),
           "vertices": int(len(rig.neutral))}
    if args.json:
        print(json.dumps(out))
    else:
        print(f"export p50 {out['export_s_p50'] * 1e3:.1f} ms, p95 {out['export_s_p95'] * 1e3:.1f} ms, "
              f"CPU p50 {out['export_cpu_s_p50'] * 1e3:.1f} ms (budget {EXPORT_BUDGET_S * 1e3:.0f} ms); "
              f"template setup {setup_s:.2f} s; load average {out['load_average_1min']} on {out['cpus']} CPUs")
        print("stages p50 ms: " + ", ".join(f"{k} {x}" for k, x in out["stages_ms_p50"].items()))
        print("sizes: " + ", ".join(f"{k} {n / 1e6:.2f} MB" for k, n in sizes.items()))
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("export", help="export an avatar (.glb, .vrm, .json) from weights, height, IPD and a face texture")
    p.add_argument("--out", default="out", help="OUT folder (files go to OUT/<capture-id>/)")
    p.add_argument("--capture-id", default="demo")
    p.add_argument("--face-weights", help="JSON list/dict or a file holding one (default: random mid weights)")
    p.add_argument("--body-weights", help="JSON list/dict or a file holding one")
    p.add_argument("--height", type=float, default=1.75, help="metres")
    p.add_argument("--ipd", type=float, default=63.0, help="millimetres")
    p.add_argument("--face-texture", help="1024² PNG/JPEG in the rig's face layout (default: the reference texture)")
    p.add_argument("--no-helmet", action="store_true")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--test-rig", action="store_true", help="use the small stand-in rig (avatarbooth.gltf.testrig)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_export)

    p = subparsers.add_parser("validate", help="Khronos glTF Validator + our own checks on .glb/.vrm files")
    p.add_argument("files", nargs="+")
    p.add_argument("--no-khronos", action="store_true", help="only our own checks (no Node.js)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_validate)

    p = subparsers.add_parser("bench-export", help="time avatar exports against the 0.15 s budget")
    p.add_argument("-n", type=int, default=20)
    p.add_argument("--no-helmet", action="store_true")
    p.add_argument("--test-rig", action="store_true")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_bench)
