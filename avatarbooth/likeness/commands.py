"""``avatarbooth eval likeness DIR``: how recognisable the exported avatars are (see the package
docstring). The avatars come from ``--avatars`` (the output folder of ``process`` or of the
station) or are made here, every stage in this process, into ``OUT/avatars``."""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path


def _process_all(folders, out: Path, helmet: bool) -> dict:
    from avatarbooth.pipeline.inprocess import Pipeline

    status = {}
    overrides = {} if helmet else {"helmet": False}
    with Pipeline(out) as pipeline:
        for f in folders:
            res = pipeline.run(f, overrides=overrides)
            status[res.capture_id] = (res.status if res.status == "exported"
                                      else f"{res.status} at {res.stage}: {res.reason}")
    return status


def run_likeness(captures: str | Path, out: str | Path, avatars: str | Path | None = None,
                 faces: str | Path | None = None, fmt: str = "vrm", helmet: bool = True, limit: int | None = None,
                 progress=None) -> dict:
    """Evaluate every capture folder (with truth.json) under ``captures``; writes the renders and
    ``contact_sheet.png`` into ``out``; returns the report (see :func:`.evaluate.evaluate_subjects`)."""
    import cv2

    from avatarbooth.recording import list_captures, write_bytes_atomic
    from avatarbooth.rig import load_rig

    from .evaluate import LikenessError, RENDER_PX, contact_sheet, evaluate_subjects, load_subject
    from .render import RenderJob, render_avatars

    if not Path(captures).is_dir():
        raise LikenessError(f"{captures}: no such folder of captures")
    folders = [f for f in list_captures(captures) if (f / "truth.json").is_file()]
    if limit:
        folders = folders[:limit]
    if len(folders) < 2:
        raise LikenessError(f"{captures}: {len(folders)} capture folder(s) with a truth.json; ranking needs at least "
                            "two: make them with `avatarbooth synth --faces ../shared/data/faces_london --count 20`")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    timings = {}
    t0 = time.perf_counter()
    processed = None
    if avatars is None:
        avatars = out / "avatars"
        processed = _process_all(folders, avatars, helmet)
        timings["process_s"] = round(time.perf_counter() - t0, 1)
    avatars = Path(avatars)
    subjects = [load_subject(f, avatars, Path(faces) if faces else None, fmt) for f in folders]
    missing = [s.capture_id for s in subjects if s.avatar is None]
    if missing and progress:
        progress(f"no avatar.{fmt} in {avatars} for {', '.join(missing)}")
    have = [s for s in subjects if s.avatar is not None]
    if not have:
        raise LikenessError(f"{avatars}: no avatar.{fmt} for any of the {len(subjects)} captures; process them first "
                            "(`avatarbooth process CAPTURE --out DIR`) or leave out --avatars")
    t1 = time.perf_counter()
    rig = load_rig()
    jobs = [RenderJob(s.avatar, s.camera, s.window, (RENDER_PX, RENDER_PX)) for s in have]
    rendered = iter(render_avatars(jobs, rig, out / "renders") if jobs else [])
    renders = [next(rendered) if s.avatar is not None else {"error": f"no avatar.{fmt}"} for s in subjects]
    timings["render_s"] = round(time.perf_counter() - t1, 1)
    t2 = time.perf_counter()
    report = evaluate_subjects(subjects, renders)
    timings["measure_s"] = round(time.perf_counter() - t2, 1)
    sheet = contact_sheet(subjects, renders, report["subjects"])
    ok, png = cv2.imencode(".png", sheet)
    sheet_path = out / "contact_sheet.png"
    write_bytes_atomic(sheet_path, png.tobytes())
    report.update({"captures": str(Path(captures).resolve()), "avatars": str(avatars.resolve()), "format": fmt,
                   "contact_sheet": str(sheet_path.resolve()), "timings": timings})
    if processed is not None:
        report["processed"] = processed
    write_bytes_atomic(out / "likeness.json", json.dumps(report, indent=1).encode())
    return report


def _fmt(x, spec=".3f"):
    return "-" if x is None else format(x, spec)


def print_report(rep: dict) -> None:
    print(f"{'capture':14s} {'photo':8s} | {'avatar d':>8s} ver rank  NME   | {'c1 d':>6s} ver rank  NME   | seam  face ΔE")
    for r in rep["subjects"]:
        a, c = r["avatar"], r["c1"]
        print(f"{r['capture_id']:14s} {r['photo']:8s} | {_fmt(a['distance']):>8s} {'yes' if a['verified'] else 'no ':3s} "
              f"{str(a['rank']):>4s} {_fmt(a['shape_nme'])} | {_fmt(c['distance']):>6s} {'yes' if c['verified'] else 'no ':3s} "
              f"{str(c['rank']):>4s} {_fmt(c['shape_nme'])} | {_fmt(r.get('seam_de'), '.2f'):>5s} "
              f"{_fmt(r.get('face_colour_de'), '.2f'):>5s}" + (f"  ({r['render_error']})" if r.get("render_error") else ""))
    s, t = rep["summary"], rep["targets"]
    for key in ("avatar", "c1"):
        p = s[key]
        print(f"{key:7s} mean distance {_fmt(p['distance_mean'])} (max {_fmt(p['distance_max'])}), verified "
              f"{p['verified']}/{p['n']}, rank-1 {p['rank1']}/{p['n']}, shape NME {_fmt(p['shape_nme_mean'], '.4f')}, "
              f"face detected {p['detected']}/{p['n']}"
              + (f"; shape NME vs the c1 photo {_fmt(p['shape_nme_vs_c1_mean'], '.4f')}" if p.get('shape_nme_vs_c1_mean') else ""))
    print(f"seam CIEDE2000 mean {_fmt(s['seam_de_mean'], '.2f')} (target <= {t['seam_de_mean']}); face colour "
          f"CIEDE2000 mean {_fmt(s['face_colour_de_mean'], '.2f')} (target <= {t['face_colour_de_mean']})")
    print(f"targets: distance mean <= {t['distance_mean']}, all verified, all rank 1, shape NME <= "
          f"{t['shape_nme_mean']}; met: {s['met']}")
    print(f"contact sheet: {rep['contact_sheet']}")


def cmd_likeness(args) -> int:
    from .evaluate import LikenessError

    def progress(msg):
        if not args.json:
            print(msg, file=sys.stderr, flush=True)

    try:
        rep = run_likeness(args.captures, args.out, args.avatars, args.faces, args.format, not args.no_helmet,
                           args.limit, progress)
    except (LikenessError, RuntimeError, FileNotFoundError) as exc:
        print(f"eval likeness: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(rep))
    else:
        print_report(rep)
    return 0


def add_arguments(p) -> None:
    p.add_argument("captures", help="folder of capture folders with truth.json (from `avatarbooth synth --faces DIR`)")
    p.add_argument("--avatars", default=None,
                   help="output folder holding <capture_id>/avatar.vrm (from `process` or the station); "
                        "default: process the captures here into OUT/avatars")
    p.add_argument("--faces", default=None, help="the folder of source photos given to synth (default: the path "
                                                 "in each capture's notes)")
    p.add_argument("--out", default="likeness", help="folder for the renders, likeness.json and contact_sheet.png")
    p.add_argument("--format", choices=("vrm", "glb"), default="vrm", help="which exported file to render")
    p.add_argument("--no-helmet", action="store_true", help="when processing here: export without the helmet")
    p.add_argument("--limit", type=int, default=None, help="only the first N captures")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_likeness)


def register(subparsers) -> None:
    p = subparsers.add_parser("eval-likeness", help="render the avatars as a consumer does and compare them with "
                                                    "the subjects' photos (dlib descriptor, shape, colour seam)",
                              description="Likeness of exported avatars: three-vrm renders through the c1 camera "
                                          "against the subject's photo and the c1 photo.")
    add_arguments(p)
