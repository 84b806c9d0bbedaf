"""Commands of the texture stage: ``avatarbooth stage texture``, ``avatarbooth bench texture``,
``avatarbooth eval texture``."""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from avatarbooth.progress import track
from .errors import TextureError
from .mls import MLS_KINDS
from .checks import check_texture_inputs
from .plan import build_texture_plan, texture_plan
from .stage import build_face_texture
from .png import encode_png
from .layout import load_texture_rig
from .debug import _eyes_preview, _preview, render_on_rig, write_debug_images
from avatarbooth.recording import write_bytes_atomic

from .evaluation import detect_texture_landmarks, evaluate_texture_alignment, map_error_px
from avatarbooth.cli import command_error

def _texture_opts(args) -> dict:
    return {"kind": args.kind, "grid_step": args.grid_step, "remove_highlights": not args.no_highlights,
            "skin_blend": args.skin_blend}


def cmd_texture(args) -> int:
    """``avatarbooth stage texture CAPTURE_DIR --out face.png``: landmarks, then the face texture."""
    from avatarbooth.recording import RecordingError, read_capture

    try:
        capture = read_capture(args.capture_dir)
    except (RecordingError, OSError) as exc:
        return command_error(f"{args.capture_dir}: {exc}")
    try:
        from avatarbooth.nodes.landmark_detector.backends import LandmarkError
        from avatarbooth.nodes.landmark_detector.stereo import detect_stereo_landmarks
    except ImportError as exc:
        return command_error(f"the landmark detector is not available ({exc})")
    try:
        rig = load_texture_rig()
        # the crop as the station's landmark detector forwards it: at the texture's resolution
        sl = detect_stereo_landmarks(capture.c1_jpeg, capture.c2_jpeg, capture.calibration, args.detector,
                                     texture_layout=rig.p_ref)
    except LandmarkError as exc:
        return command_error(f"{args.capture_dir}: {exc}")
    except TextureError as exc:
        return command_error(str(exc))
    try:
        res = build_face_texture(sl.crop, sl.crop_points, rig, debug=bool(args.debug), **_texture_opts(args))
    except TextureError as exc:
        return command_error(f"{args.capture_dir}: {exc}")
    t0 = time.perf_counter()
    png = encode_png(res.image)
    png_ms = (time.perf_counter() - t0) * 1e3
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_bytes_atomic(out, png)
    debug_paths = write_debug_images(args.debug, sl.crop, res) if args.debug else []
    report = {
        "capture": str(args.capture_dir), "out": str(out), "camera": sl.best_camera, "size": int(res.image.shape[0]),
        "skin_tone_bgr": [round(float(x), 1) for x in res.skin_tone], "coverage": round(res.coverage, 4),
        "highlight_pixels": res.highlight_pixels, "crop_size": [int(sl.crop.shape[1]), int(sl.crop.shape[0])],
        "timings_ms": {**{k: round(v, 2) for k, v in res.timings_ms.items()}, "png": round(png_ms, 2),
                       "landmarks": sl.timings_ms.get("total_ms")},
        "budget_ms": 80.0, "debug": debug_paths,
    }
    if args.json:
        print(json.dumps(report))
    else:
        t = report["timings_ms"]
        print(f"{out}: {report['size']}² face texture from {sl.best_camera}, skin tone BGR {report['skin_tone_bgr']}, "
              f"warp {t['warp']:.1f} + composite {t['composite']:.1f} + inpaint {t['inpaint']:.1f} = "
              f"{t['texture']:.1f} ms (budget 80 ms), png {t['png']:.1f} ms")
        for p in debug_paths:
            print(f"  debug: {p}")
    return 0


def _test_face(image_path: str | None) -> tuple[np.ndarray, np.ndarray, str]:
    """(crop, crop_points, name) of a face for benchmarks: an image file, or scikit-image's
    astronaut; the crop is cut like the landmark detector cuts it."""
    import cv2

    if image_path:
        img = cv2.imread(str(image_path))
        if img is None:
            raise TextureError(f"{image_path}: not a readable image")
        name = str(image_path)
    else:
        try:
            import skimage.data
        except ImportError as exc:
            raise TextureError("scikit-image is not installed (pip install scikit-image) — or pass --image") from exc
        img = cv2.cvtColor(skimage.data.astronaut(), cv2.COLOR_RGB2BGR)
        name = "skimage.data.astronaut"
    pts = detect_texture_landmarks(img)
    if pts is None:
        raise TextureError(f"{name}: no face found")
    return _crop_like_detector(img, pts) + (name,)


def _crop_like_detector(img: np.ndarray, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    try:
        from avatarbooth.nodes.landmark_detector.geometry import face_crop_box

        x0, y0, x1, y1 = face_crop_box(pts, (img.shape[1], img.shape[0]))
    except ImportError:
        x0, y0, x1, y1 = 0, 0, img.shape[1], img.shape[0]
    return np.ascontiguousarray(img[y0:y1, x0:x1]), pts - [x0, y0]


def _capture_face(folder: str) -> tuple[np.ndarray, np.ndarray, str]:
    """(crop, crop_points, name) of a capture folder, through the landmark detector."""
    from avatarbooth.nodes.landmark_detector.backends import LandmarkError
    from avatarbooth.nodes.landmark_detector.stereo import detect_stereo_landmarks
    from avatarbooth.recording import RecordingError, read_capture

    try:
        cap = read_capture(folder)
        sl = detect_stereo_landmarks(cap.c1_jpeg, cap.c2_jpeg, cap.calibration, texture_layout=load_texture_rig().p_ref)
    except (RecordingError, LandmarkError, OSError) as exc:
        raise TextureError(f"{folder}: {exc}") from exc
    return sl.crop, sl.crop_points, f"{folder} ({sl.best_camera})"


def cmd_bench_texture(args) -> int:
    """``avatarbooth bench texture``: warp + composite + inpaint timings vs budget and paper."""
    try:
        crop, pts, name = _capture_face(args.capture) if args.capture else _test_face(args.image)
        rig = load_texture_rig()
    except TextureError as exc:
        return command_error(str(exc))
    t0 = time.perf_counter()
    plan = build_texture_plan(rig, args.kind, args.grid_step)
    setup_ms = (time.perf_counter() - t0) * 1e3
    keys = ("warp", "composite", "inpaint", "texture", "png")
    runs = {k: [] for k in keys}
    cpu = []
    for i in range(args.warmup + args.repeat):
        c0 = time.process_time()
        res = build_face_texture(crop, pts, rig, plan=plan, **_texture_opts(args))
        c1 = time.process_time()
        t1 = time.perf_counter()
        encode_png(res.image)
        if i >= args.warmup:
            for k in keys[:-1]:
                runs[k].append(res.timings_ms[k])
            runs["png"].append((time.perf_counter() - t1) * 1e3)
            cpu.append((c1 - c0) * 1e3)
    try:
        import os

        load = os.getloadavg()[0]
    except (AttributeError, OSError):
        load = float("nan")
    stats = {k: {"median": round(float(np.median(v)), 2), "p95": round(float(np.percentile(v, 95)), 2),
                 "min": round(float(np.min(v)), 2)} for k, v in runs.items()}
    paper = {"warp": 760.0, "composite": 780.0, "texture": 1540.0}
    report = {"image": name, "crop_size": [int(crop.shape[1]), int(crop.shape[0])], "rig": getattr(rig, "version", "?"),
              "kind": args.kind, "grid_step": args.grid_step, "repeat": args.repeat, "setup_ms": round(setup_ms, 1),
              "stats_ms": stats, "budget_ms": 80.0, "paper_ms": paper,
              "within_budget": stats["texture"]["median"] <= 80.0,
              "speedup_vs_paper": round(paper["texture"] / max(stats["texture"]["median"], 1e-9), 1),
              "cpu_ms_median": round(float(np.median(cpu)), 2), "load_average_1min": round(load, 2),
              "pyramid_levels": res.pyramid_levels}
    if args.json:
        print(json.dumps(report))
    else:
        print(f"texture stage on {name} ({crop.shape[1]}×{crop.shape[0]} crop), rig {report['rig']}, {args.kind} MLS on a "
              f"{args.grid_step} px grid, {args.repeat} runs; setup (per rig, once) {setup_ms:.0f} ms")
        print(f"{'step':10s} {'median':>8s} {'p95':>8s} {'min':>8s}  paper")
        for k in keys:
            print(f"{k:10s} {stats[k]['median']:8.1f} {stats[k]['p95']:8.1f} {stats[k]['min']:8.1f}  "
                  f"{paper.get(k, float('nan')):6.0f}")
        print(f"CPU time (all threads) per texture, median {report['cpu_ms_median']:.1f} ms; load average {load:.1f} "
              f"on {os.cpu_count()} CPUs (timings are wall clock, shared machine)")
        print(f"budget warp+composite+inpaint ≤ 80 ms: {'OK' if report['within_budget'] else 'OVER'} "
              f"({report['speedup_vs_paper']}× faster than the paper's 1.54 s)")
    return 0


def cmd_eval_texture(args) -> int:
    """``avatarbooth eval texture [DIR]``: landmarks on the produced textures vs p_ref on real
    photos (and the astronaut), grid-vs-exact map error, before/after previews."""
    import cv2
    import glob

    try:
        rig = load_texture_rig()
    except TextureError as exc:
        return command_error(str(exc))
    plan = texture_plan(rig, args.kind, args.grid_step)
    files = []
    for d in args.faces or []:
        if (Path(d) / "capture.json").is_file():
            files.append(d)
        elif Path(d).is_dir() and any((c / "capture.json").is_file() for c in Path(d).iterdir()):
            files += sorted(str(c) for c in Path(d).iterdir() if (c / "capture.json").is_file())
        elif Path(d).is_dir():
            files += sorted(glob.glob(str(Path(d) / "*.jpg")) + glob.glob(str(Path(d) / "*.png")))
        else:
            files.append(d)
    names = files + (["astronaut"] if not args.no_astronaut else [])
    if args.limit:
        names = names[:args.limit]
    preview = Path(args.preview) if args.preview else None
    if preview:
        preview.mkdir(parents=True, exist_ok=True)
    rows = []
    for name in track(names, "eval-texture"):
        try:
            if (Path(name) / "capture.json").is_file():
                crop, pts, label = _capture_face(name)
            else:
                crop, pts, label = _test_face(None if name == "astronaut" else name)
            ev = evaluate_texture_alignment(crop, pts, rig, plan=plan, debug=bool(preview), **_texture_opts(args))
        except TextureError as exc:
            rows.append({"image": name, "error": str(exc)})
            continue
        row = {"image": label, "found": ev["found"]}
        if ev["found"]:
            row.update(mean_px=round(ev["mean_px"], 2), max_px=round(ev["max_px"], 2),
                       mean_pct_width=round(ev["mean_pct_width"], 3), inner_pct_width=round(ev["inner_pct_width"], 3),
                       jaw_pct_width=round(ev["jaw_pct_width"], 3))
        res = ev["result"]
        row.update(highlight_pixels=res.highlight_pixels, coverage=round(res.coverage, 4),
                   texture_ms=round(res.timings_ms["texture"], 1))
        if args.exact:
            q = check_texture_inputs(crop, pts, plan.control_ref)
            row["map_error"] = map_error_px(plan, q)
        if preview:
            stem = "astronaut" if name == "astronaut" else Path(name).stem
            cv2.imwrite(str(preview / f"{stem}_before_after.png"),
                        _preview(crop, pts, res.image, ev.get("points"), rig.p_ref))
            cv2.imwrite(str(preview / f"{stem}_texture.png"), res.image)
            if res.debug:
                cv2.imwrite(str(preview / f"{stem}_eyes.png"), _eyes_preview(res, plan))
            on_rig = render_on_rig(rig, res.image)
            if on_rig is not None:
                cv2.imwrite(str(preview / f"{stem}_on_rig.png"), on_rig)
        rows.append(row)
    ok = [r for r in rows if r.get("found")]
    summary = {"images": len(rows), "found": len(ok), "errors": sum("error" in r for r in rows),
               "limit_pct_width": 1.5}
    if ok:
        m = np.array([r["mean_pct_width"] for r in ok])
        summary.update(mean_pct_width=round(float(m.mean()), 3), worst_pct_width=round(float(m.max()), 3),
                       mean_px=round(float(np.mean([r["mean_px"] for r in ok])), 2),
                       within_limit=int((m <= 1.5).sum()),
                       inner_pct_width=round(float(np.mean([r["inner_pct_width"] for r in ok])), 3),
                       jaw_pct_width=round(float(np.mean([r["jaw_pct_width"] for r in ok])), 3))
    if args.exact and ok:
        summary["map_error_mean_px"] = round(float(np.mean([r["map_error"]["float"]["mean_px"] for r in ok if "map_error" in r])), 4)
        summary["map_error_mean_px_fixed"] = round(float(np.mean([r["map_error"]["fixed"]["mean_px"] for r in ok if "map_error" in r])), 4)
    report = {"rig": getattr(rig, "version", "?"), "kind": args.kind, "summary": summary, "rows": rows,
              "preview": str(preview) if preview else None}
    if args.json:
        print(json.dumps(report))
    else:
        for r in rows:
            if "error" in r:
                print(f"{r['image']}: {r['error']}")
            elif not r["found"]:
                print(f"{r['image']}: no face found on the texture")
            else:
                extra = f", map error {r['map_error']['float']['mean_px']:.3f} px" if "map_error" in r else ""
                print(f"{Path(r['image']).name}: landmarks on texture vs p_ref mean {r['mean_px']:.1f} px = "
                      f"{r['mean_pct_width']:.2f} % of the width (inner 17–67 {r['inner_pct_width']:.2f} %, jaw "
                      f"{r['jaw_pct_width']:.2f} %, max {r['max_px']:.1f} px){extra}")
        print(json.dumps(summary))
        if preview:
            print(f"previews: {preview}")
    return 0


def register(subparsers) -> None:
    """Add ``texture``, ``bench-texture`` and ``eval-texture`` to the avatarbooth command."""
    def common(p):
        p.add_argument("--kind", choices=MLS_KINDS, default="affine", help="MLS variant (default affine)")
        p.add_argument("--grid-step", type=int, default=8, help="coarse MLS grid spacing in texture px (default 8)")
        p.add_argument("--no-highlights", action="store_true", help="keep the eye highlights")
        p.add_argument("--skin-blend", type=float, default=1.0,
                       help="0..1: recolour I_ref's skin outside the mask toward the subject's tone (0 = paper Eq. 1)")
        p.add_argument("--json", action="store_true", help="print one JSON object")

    p = subparsers.add_parser("texture", help="build a capture's 1024² face texture (paper §5.1)")
    p.add_argument("capture_dir", help="a capture folder (c1.jpg, c2.jpg, calibration.json)")
    p.add_argument("--out", required=True, help="where to write the PNG")
    p.add_argument("--debug", metavar="DIR", help="write warped image, mask, highlight mask, control points")
    p.add_argument("--detector", default=None, help="landmark backend (default: the detector's default)")
    common(p)
    p.set_defaults(func=cmd_texture)

    p = subparsers.add_parser("bench-texture", help="time warp + composite + inpaint against the budget (0.08 s)")
    p.add_argument("--image", help="a face photo (default: scikit-image's astronaut)")
    p.add_argument("--capture", help="a capture folder: its landmark detector crop (18 MP scale) is timed")
    p.add_argument("--repeat", type=int, default=30)
    p.add_argument("--warmup", type=int, default=3)
    common(p)
    p.set_defaults(func=cmd_bench_texture)

    p = subparsers.add_parser("eval-texture", help="landmarks on produced textures vs p_ref on real photos")
    p.add_argument("faces", nargs="*", help="face photos, folders of them (e.g. ../shared/data/faces_london), "
                   "capture folders or folders of captures (avatarbooth synth --faces ...)")
    p.add_argument("--no-astronaut", action="store_true", help="skip scikit-image's astronaut")
    p.add_argument("--exact", action="store_true", help="also measure grid vs exact per-pixel MLS (seconds per image)")
    p.add_argument("--preview", metavar="DIR", help="write before/after pictures here (photo | texture | "
                   "landmarks; eyes before/after inpainting; the texture on the rig's head)")
    p.add_argument("--limit", type=int, default=0, help="at most this many images")
    common(p)
    p.set_defaults(func=cmd_eval_texture)
