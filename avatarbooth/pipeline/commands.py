"""The commands ``process``, ``evaluate`` and ``bench`` (see :mod:`avatarbooth.pipeline`)."""
from __future__ import annotations

import json
from pathlib import Path

from .inprocess import STAGES, jsonable
from avatarbooth.cli import capture_overrides, command_error


def cmd_process(args) -> int:
    from avatarbooth.launch.launchfile import LaunchError
    from avatarbooth.messages import MessageError
    from avatarbooth.recording import RecordingError, read_capture_meta

    from .inprocess import Pipeline

    try:
        read_capture_meta(args.capture)   # a folder that is not a capture: say so before loading any model
    except RecordingError as exc:
        return command_error(f"avatarbooth process: {exc}")
    try:
        overrides = capture_overrides(args)
    except ValueError as exc:
        return command_error(f"avatarbooth process: {exc}")
    try:
        with Pipeline(Path(args.out), launch=args.launch) as pipeline:
            res = pipeline.run(args.capture, overrides=overrides)
    except (RecordingError, MessageError, LaunchError) as exc:
        return command_error(f"avatarbooth process: {exc}")
    if args.json:
        print(json.dumps(jsonable(res.to_json())))
    else:
        print(f"{res.capture_id} ({res.subject}): {res.status}" + (f" at {res.stage}: {res.reason}" if res.stage else ""))
        for s in STAGES:
            r = res.results.get(s, {})
            ms = res.timings_ms.get(s)
            print(f"  {s:10s} {r.get('status', '-'):12s} {'' if ms is None else f'{ms:8.1f} ms'}")
        print(f"  processing {res.timings_ms['processing']:.1f} ms (players done -> avatar on disk; the first "
              "capture of a process pays first-touch costs, `avatarbooth bench station` measures warm stages)")
        for k, v in res.files.items():
            print(f"  {k}: {v}")
    return 0 if res.status == "exported" else 1


def cmd_evaluate(args) -> int:
    from .evaluate import evaluate_recordings

    def progress(row):
        if not args.json:
            bits = [f"{k} {row[k]:.3f}" for k in ("height_cm", "ipd_mm", "landmark_nme") if k in row]
            print(f"{row['capture_id']}: {row['status']} {' '.join(bits)}", flush=True)

    try:
        summary = evaluate_recordings(args.recordings, args.out, args.limit, progress,
                                      {"helmet": False} if args.no_helmet else None)
    except FileNotFoundError as exc:
        return command_error(f"avatarbooth eval captures: {exc}")
    if args.json:
        print(json.dumps(jsonable(summary)))
    else:
        s = summary
        print(f"{s['count']} captures, {s['exported']} exported")
        print(f"  height error cm  {s['height_cm']}   (target mean <= 1.0)")
        for name, w in s["torso_widths_cm"].items():
            print(f"  {name} width error cm  mean {w['mean']}, max {w['max']}, bias {w['bias']:+.3f} (n {w['n']}; "
                  "vs the same measurement on noise-free depth; target max <= 1.5)")
        print(f"  IPD error mm     {s['ipd_mm']}   (target mean <= 1.0)")
        if s["ipd_mm_signed"]["n"]:
            print(f"    IPD bias {s['ipd_mm_signed']['mean']:+.3f} mm, spread (sd) {s['ipd_mm_signed']['std']:.3f} mm "
                  f"(estimate − truth.json ipd_mm)")
        if s["ipd_mm_vs_eyeball_centres"]["n"]:
            print(f"    vs eyeball centres {s['ipd_mm_vs_eyeball_centres']} (an older recording's eyeball-centre truth)")
        print(f"  face weights RMSE {s['face_weights_rmse']} end to end (target <= 0.15); "
              f"{s['face_weights_rmse_1px']} from 1 px landmarks (target <= 0.05)")
        print(f"  gender accuracy  {s['gender_accuracy']} ({s['gender_correct']})")
        if s["hair_class_accuracy"] is not None:
            print(f"  hair class       {s['hair_class_accuracy']} ({s['hair_class_correct']}; truth->read "
                  f"{s['hair_class_confusions'] or 'none wrong'})")
            print(f"  hair colour ΔE00 {s['hair_colour_de00']}")
        elif s.get("hair_unmeasured"):
            print(f"  hair class       not measured on {s['hair_unmeasured']} capture(s): the helmet is on "
                  "(--no-helmet measures the bare head's hair)")
        print(f"  reprojection px  {s['reprojection_px']}")
        print(f"  landmark NME     {s['landmark_nme']}   (target mean <= 0.05)")
        for f in s["failed"]:
            print(f"  failed {f['capture_id']} at {f['stage']}: {f['reason']}")
    return 0


def cmd_bench(args) -> int:
    import contextlib

    from .compare import CpuHog

    with CpuHog() if args.load else contextlib.nullcontext():
        if args.compare:
            return _bench_compare(args)
        return _bench(args)


def _bench_compare(args) -> int:
    from .compare import compare_paths, print_compare

    try:
        doc = compare_paths(args.recordings, max(1, args.repeats), args.warmup, args.limit, args.profile)
    except FileNotFoundError as exc:
        return command_error(f"avatarbooth bench station: {exc}")
    doc["load"] = "a CPU hog on one core" if args.load else None
    if args.json:
        print(json.dumps(jsonable(doc)))
    else:
        print_compare(doc)
    return 0


def _bench(args) -> int:
    from avatarbooth import jpeg

    from .bench import (BUDGET_THROUGHPUT_PER_MIN, BUDGETS_MS, PAPER_TABLE1_S, bench_in_process, perf_target_rows,
                        table1_rows)
    from avatarbooth.runtime.breakdown import format_breakdown

    from .station import bench_station

    def progress(res):
        if not args.json:
            print(f"  {res.capture_id}: {res.status} {res.timings_ms.get('processing', 0):.0f} ms", flush=True)

    try:
        local = bench_in_process(args.recordings, args.repeats, args.warmup, args.limit, progress)
    except FileNotFoundError as exc:
        return command_error(f"avatarbooth bench station: {exc}")
    if args.no_station:
        station = {"latency_ms": None, "throughput_per_min": {"1": None, "2": None},
                   "not_measured": ["station latency and throughput: skipped (--no-station)"]}
    else:
        station = bench_station(args.recordings, args.seconds, replicas=args.replicas, backlog=args.backlog,
                                in_flight=args.in_flight, profile=args.profile)
    not_measured = list(station.get("not_measured", []))
    processing = dict(local["processing_ms"], source="in_process")
    if station.get("latency_ms") and station["latency_ms"].get("p50") is not None:
        processing = dict(station["latency_ms"], source="station")
    doc = {
        "stages": local["stages"],
        "nodes": local["nodes"],
        "processing_ms": processing,
        "processing_ms_in_process": local["processing_ms"],
        "in_process": {"runs": local["runs"], "statuses": local["statuses"],
                       "sequential_throughput_per_min": local["sequential_throughput_per_min"]},
        "station": {k: v for k, v in station.items() if k != "not_measured"},
        "throughput_per_min": station.get("throughput_per_min", {"1": None, "2": None}),
        "table": table1_rows(local["stages"], processing),
        "paper_table1_s": PAPER_TABLE1_S,
        "budgets_ms": BUDGETS_MS,
        "budget_throughput_per_min": BUDGET_THROUGHPUT_PER_MIN,
        "not_measured": not_measured,
        "jpeg_decode": jpeg.BACKEND,
    }
    doc["targets"] = perf_target_rows(doc["stages"], doc["station"])
    if args.json:
        print(json.dumps(jsonable(doc)))
        return 0
    print(f"{'stage':48s} {'paper ms':>9s} {'budget ms':>10s} {'ours p50':>9s}  met")
    for r in doc["table"]:
        def f(x):
            return "-" if x is None else f"{x:.0f}" if x >= 10 else f"{x:.1f}"
        print(f"{r['stage']:48s} {f(r['paper_ms']):>9s} {f(r['budget_ms']):>10s} {f(r['ours_p50_ms']):>9s}  "
              f"{'-' if r['met'] is None else 'yes' if r['met'] else 'NO'}")
    print(f"JPEG decode: {doc['jpeg_decode']}")
    print(f"sequential in-process throughput: {doc['in_process']['sequential_throughput_per_min']} /min")
    print(f"station throughput per min (landmark replicas): {doc['throughput_per_min']} (budget >= 100)")
    for r, run in (doc["station"].get("runs") or {}).items():
        if run and run.get("load_avg_1min"):
            print(f"station run with {r} landmark replica(s): the machine's 1-min load average {run['load_avg_1min']['start']} "
                  f"at its start, {run['load_avg_1min']['end']} at its end" + (" (with the --load CPU hog)" if args.load else ""))
        if run and run.get("peak_rss_mb_station") is not None:
            print(f"peak memory of the whole station, {r} landmark replica(s): RSS summed over its processes "
                  f"{run['peak_rss_mb_station']:.0f} MB, PSS summed {run.get('peak_pss_mb_station') or 0:.0f} MB "
                  "(budget <= 1536); per node RSS: " + ", ".join(
                      f"{k} {v:.0f}" for k, v in sorted((run.get("peak_rss_mb_per_node") or {}).items())))
        for key, summary in ((run or {}).get("breakdown") or {}).items():
            for line in format_breakdown(summary, f"where the time goes, {r} landmark replica(s), {key.replace('_', ' ')}"):
                print(line)
        for n, burst in ((run or {}).get("in_flight") or {}).items():
            pv, lt = burst["preview_ms"], burst["latency_ms"]
            print(f"{n:>2s} requested at once, {r} landmark replica(s): preview ms p50 {pv['p50']} p95 {pv['p95']}, "
                  f"capture-to-avatar ms p50 {lt['p50']} p95 {lt['p95']} (n {lt['n']}, failed {lt['failed']})")
        for name, prof in (((run or {}).get("profiles") or {}).get("processes") or {}).items():
            print(f"  profile {name} ({prof['calls']} calls, {prof['seconds']} s): "
                  + "; ".join(f"{t['function']} {t['self_ms']} ms" for t in prof["top"]))
        if run and run.get("preview_ms"):
            print(f"landmarks preview ms (photos in -> preview written), {r} landmark replica(s): "
                  + "; ".join(f"{k} p50 {v['p50']} p95 {v['p95']} (n {v['n']})" for k, v in run["preview_ms"].items()))
    print("targets on 2 cores:")
    for t in doc["targets"]:
        ours = "-" if t["ours"] is None else f"{t['ours']:.0f}"
        met = "-" if t["met"] is None else "yes" if t["met"] else "NO"
        print(f"  {t['target']:26s} {'>=' if t['at_least'] else '<='} {t['limit']:6.0f}   ours {ours:>6s}  {met}"
              + (f"  ({t['note']})" if t["note"] else ""))
    for m in not_measured:
        print(f"not measured: {m}")
    return 0


def _replica_counts(text: str) -> tuple[int, ...]:
    """``--replicas`` / ``--in-flight``: comma-separated counts of at least 1."""
    import argparse

    try:
        counts = tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        counts = ()
    if not counts or min(counts) < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: give counts of at least 1, comma-separated (e.g. 1,2)")
    return counts


def register(subparsers) -> None:
    p = subparsers.add_parser("process", help="run the station's nodes on one capture folder in this process (no sockets)")
    p.add_argument("capture", help="a capture folder (capture.json, calibration.json, c1.jpg, c2.jpg, depth.png, background.png)")
    p.add_argument("--out", required=True, help="output root; the avatar goes to OUT/<capture_id>/")
    p.add_argument("--no-helmet", action="store_true", help="export without the helmet")
    p.add_argument("--hair", metavar="NAME|none", help="the bare head's hair style instead of the one the photo "
                   "suggests, or none (implies --no-helmet)")
    p.add_argument("--generic-face", action="store_true", help="use the reference texture instead of the photo (paper §7)")
    p.add_argument("--launch", default="replay",
                   help="the launch file whose nodes and parameters to run (default: the shipped replay.yaml)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_process)

    p = subparsers.add_parser("evaluate", help="process synthetic captures and report errors against truth.json")
    p.add_argument("recordings", help="a folder of capture folders with truth.json (or one capture folder)")
    p.add_argument("--out", default=None, help="keep the avatars here (default: a temporary folder)")
    p.add_argument("--limit", type=int, default=None, help="at most this many captures")
    p.add_argument("--no-helmet", action="store_true",
                   help="export every avatar without the helmet (the bare head with the hair the photo shows)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_evaluate)

    p = subparsers.add_parser("bench", help="per-stage timings beside paper Table 1, latency and throughput")
    p.add_argument("recordings", help="a folder of capture folders")
    p.add_argument("--repeats", type=int, default=1, help="passes over the captures in process (default 1)")
    p.add_argument("--warmup", type=int, default=1, help="untimed runs first, to load every model (default 1)")
    p.add_argument("--limit", type=int, default=None, help="at most this many captures")
    p.add_argument("--seconds", type=float, default=60.0, help="throughput window through the station (default 60)")
    p.add_argument("--no-station", action="store_true", help="only the in-process part")
    p.add_argument("--replicas", type=_replica_counts, default=(1, 2), metavar="N[,N...]",
                   help="landmark replica counts to launch the station with, one run each (default 1,2)")
    p.add_argument("--in-flight", type=_replica_counts, default=(), metavar="N[,N...]",
                   help="after the latency run, each many captures requested at once: the preview and latency "
                        "with that many subjects in flight (e.g. 1,2,4,8,16)")
    p.add_argument("--backlog", type=int, default=16,
                   help="captures kept in flight through the station for the throughput (default 16)")
    p.add_argument("--compare", action="store_true",
                   help="the landmark detector's naive full decode and its decode for the purpose, interleaved on "
                        "the same captures: per stage p50/p95, peak RSS and the ratio")
    p.add_argument("--profile", metavar="DIR", default=None,
                   help="one pyinstrument profile per stage into DIR: with --compare per stage and decode path, "
                        "else per process of the launched station (each node replica's work items, the bus's loop)")
    p.add_argument("--load", action="store_true", help="keep one core busy with a CPU hog during the bench")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_bench)
