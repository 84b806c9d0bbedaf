"""Commands of the landmark stage: ``landmarks``, ``landmarks-eval``, ``licences``, ``bench-face``.
"""
from __future__ import annotations

import json
import sys
import time
from avatarbooth.nodes.landmark_detector.backends import BACKENDS, LandmarkError, get_backend, read_image_file
from .stereo import DEFAULT_BACKEND
from avatarbooth.cli import command_error


def cmd_landmarks(args) -> int:
    """``avatarbooth stage landmarks IMAGE...``: faces with 68 points per image."""
    try:
        backend = get_backend(args.backend)
    except LandmarkError as exc:
        return command_error(f"avatarbooth stage landmarks: {exc}")
    out = []
    failed = False
    for path in args.images:
        row: dict = {"image": path, "faces": [], "timings_ms": {}}
        t0 = time.perf_counter()
        try:
            img = read_image_file(path)
            row["timings_ms"]["decode_ms"] = round(1000 * (time.perf_counter() - t0), 2)
            t = {}
            faces = backend.detect(img, t)
            row["timings_ms"].update({k: round(v, 2) if isinstance(v, float) else v for k, v in t.items()})
            row["faces"] = [f.to_json() for f in faces]
            row["image_size"] = [int(img.shape[1]), int(img.shape[0])]
            if not faces:
                row["error"] = f"no face found in {path}"
        except LandmarkError as exc:
            row["error"] = str(exc)
            failed = True
        row["timings_ms"]["total_ms"] = round(1000 * (time.perf_counter() - t0), 2)
        out.append(row)
    result = {"backend": args.backend, "images": out}
    if args.json:
        print(json.dumps(result))
    else:
        for row in out:
            if "error" in row:
                print(f"{row['image']}: {row['error']}")
            else:
                for f in row["faces"]:
                    print(f"{row['image']}: face {f['box']} score {f['score']:.2f}, 68 points "
                          f"({row['timings_ms']['total_ms']:.0f} ms)")
    for row in out:
        if "error" in row and not args.json:
            print(f"avatarbooth stage landmarks: {row['error']}", file=sys.stderr)
    return 1 if failed else 0


def cmd_landmarks_eval(args) -> int:
    """``avatarbooth eval landmarks DIR``: NME per image and backend."""
    from avatarbooth.nodes.landmark_detector.evaluate import evaluate_backends

    try:
        r = evaluate_backends(args.dir, tuple(args.backend or BACKENDS), args.out, tuple(args.roll or ()))
    except LandmarkError as exc:
        return command_error(f"avatarbooth eval landmarks: {exc}")
    if args.json:
        print(json.dumps(r))
    else:
        names = list(r["mean_nme"])
        print("image".ljust(40) + "".join(n.rjust(12) for n in names))
        for row in r["images"]:
            print(row["image"][-40:].ljust(40) + "".join(
                (f"{row['nme'][n]:.4f}" if row["nme"][n] is not None else "—").rjust(12) for n in names))
        print("mean (images all found)".ljust(40) + "".join(
            (f"{r['mean_nme'][n]:.4f}" if r["mean_nme"][n] is not None else "—").rjust(12) for n in names))
        print("mean, inner 51 points".ljust(40) + "".join(
            (f"{r['mean_nme_inner'][n]:.4f}" if r["mean_nme_inner"][n] is not None else "—").rjust(12) for n in names))
        print(f"most accurate: {r['best']}")
        print("by skin tone (ITA° of the cheeks in the photo, Chardon's groups)".ljust(40))
        for g in r["by_skin"]:
            ita = f"ITA {min(g['ita_deg']):+.0f}..{max(g['ita_deg']):+.0f}°" if g["ita_deg"] else ""
            print(f"  {g['skin']:13s} {g['views']:3d} views {ita:16s}".ljust(40) + "".join(
                (f"{g['mean_nme'][n]:.4f}" if g["mean_nme"][n] is not None else "—").rjust(12) for n in names)
                + "   misses " + ", ".join(f"{n} {g['misses'][n]}" for n in names))
        for n in names:
            ms = r["misses"][n]
            print(f"misses ({n}, NME > 0.5 or no face): {len(ms)} of {r['n_images']}"
                  + "".join(f"\n  {m['image']}: " + ("no face" if m["nme"] is None else f"NME {m['nme']:.3f}")
                            + (f" -> {m['picture']}" if m["picture"] else "") for m in ms))
    return 0


def cmd_licences(args) -> int:
    from avatarbooth.licences import licence_report

    r = licence_report(licence_clean=args.licence_clean)
    if args.json:
        print(json.dumps(r))
    else:
        print(f"models and assets in use ({'licence-clean set' if r['licence_clean'] else 'default set'}):")
        for item in r["items"]:
            flag = "" if item["commercial_use"] else "  [NOT for commercial use]"
            print(f"- {item['name']} ({item['used_by']}): {item['licence']}{flag}\n    {item['terms']}")
        if r["warnings"]:
            print("\n".join(["", *r["warnings"]]))
    return 0


def cmd_bench_face(args) -> int:
    from avatarbooth.nodes.landmark_detector.bench import run_bench

    try:
        r = run_bench(repeats=args.repeats, backend=args.backend)
    except LandmarkError as exc:
        return command_error(f"avatarbooth bench face: {exc}")
    if args.json:
        print(json.dumps(r))
    else:
        print(f"load average {r['load_average_1min']} on {r['cpu_count']} cores; {r['photos']['size']} JPEGs of "
              f"{r['photos']['jpeg_bytes'][0] / 1e6:.1f} MB, backend {r['backend']}")
        for title, stages in (("wall", r["stages"]), ("CPU estimate, 2 idle cores", r["cpu_estimate_idle_2_cores"])):
            print(title)
            for k, v in stages.items():
                print(f"  {k:10s} p50 {v['p50_s']:.3f} s  min {v['min_s']:.3f} s  max {v['max_s']:.3f} s   budget ≤ {v['budget_s']} s"
                      f"   paper {v['paper_s']} s   {'OK' if v['within_budget'] else 'OVER BUDGET'}")
        print("landmark steps, p50 (per-photo steps summed over both photos): " +
              ", ".join(f"{k} {v}" for k, v in r["landmark_parts_ms_p50"].items()))
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("landmarks", help="68-point facial landmarks of photos (paper §5.1)")
    p.add_argument("images", nargs="+", metavar="IMAGE")
    p.add_argument("--backend", choices=BACKENDS, default=DEFAULT_BACKEND,
                   help=f"landmark detector (default {DEFAULT_BACKEND}; mediapipe is the licence-clean one)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_landmarks)

    p = subparsers.add_parser("landmarks-eval", help="landmark NME per image and backend on annotated photos (.pts/.ljson)")
    p.add_argument("dir", metavar="DIR")
    p.add_argument("--backend", choices=BACKENDS, action="append", help="only this backend (repeatable)")
    p.add_argument("--out", default=None, help="write a picture of each miss (annotation green, points red) here")
    p.add_argument("--roll", type=float, action="append", metavar="DEG",
                   help="also evaluate each photo turned in its plane by DEG degrees, annotation alike (repeatable; "
                        "e.g. --roll -30 --roll 30 for heads rolled up to 30°)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_landmarks_eval)

    p = subparsers.add_parser("licences", help="every model and asset in use with its licence terms")
    p.add_argument("--licence-clean", action="store_true", help="the set used with `licence_clean: true`")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_licences)

    p = subparsers.add_parser("bench-face", help="benchmark landmarks (18 MP JPEGs) and the face fit against the budgets")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--backend", choices=BACKENDS, default=DEFAULT_BACKEND)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_bench_face)
