"""Commands of the exporter: ``export``, ``validate FILE...``, ``bench-export``.
"""
from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path
import numpy as np
from .export import EXPORT_BUDGET_S, ExportError, MAX_FILE_BYTES, _TEMPLATES, export_avatar_full, get_template
from avatarbooth.cli import command_error


# ---------------------------------------------------------------------------------------------
# commands

def _load_rig(args):
    """The template rig (assets/rig); ExportError when it does not load."""
    from avatarbooth.rig import RigError, load_rig

    try:
        return load_rig()
    except RigError as exc:
        raise ExportError(str(exc)) from None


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
        return command_error(f"avatarbooth export: {exc}")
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


def _rig_of_files(files):
    """The installed rig when every file was exported with it (for the geometry check), else None
    (printed: the geometry check then does not run)."""
    from avatarbooth.gltf import glb as G
    from avatarbooth.rig import RigError, load_rig

    try:
        rig = load_rig()
    except RigError as exc:
        print(f"validate: geometry check skipped ({exc})", file=sys.stderr)
        return None
    for f in files:
        try:
            doc, _ = G.read_glb(Path(f).read_bytes())
        except (OSError, G.GlbError, ValueError):
            return None   # reported by validate_files
        version = (((doc.get("asset") or {}).get("extras") or {}).get("avatarbooth") or {}).get("rig_version")
        if version != rig.version:
            print(f"validate: geometry check skipped: {f} was exported with rig {version}, "
                  f"the installed rig is {rig.version}", file=sys.stderr)
            return None
    return rig


def _cmd_validate(args) -> int:
    from avatarbooth.gltf.validate import validate_files

    rig = _rig_of_files(args.files)
    try:
        reports = validate_files(args.files, khronos=not args.no_khronos, rig=rig)
    except RuntimeError as exc:
        return command_error(f"avatarbooth validate: {exc}")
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
        return command_error(f"avatarbooth bench-export: {exc}")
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
                                     helmet=not args.no_helmet, template=tpl,
                                     hair={"style": args.hair} if getattr(args, "hair", None) else None)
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
    p.add_argument("--hair", metavar="NAME", help="with --no-helmet: draw this hair style (e.g. bob01, the largest)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_bench)
