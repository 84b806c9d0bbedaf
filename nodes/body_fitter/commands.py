"""Commands of the body stage: ``avatarbooth stage fit-body``, ``bench-body``, ``eval-body`` (and,
from :mod:`avatarbooth.nodes.gender`, ``avatarbooth stage gender``)."""
from __future__ import annotations

import json
import os
import time

import numpy as np

from avatarbooth.cameras import Camera
from avatarbooth.progress import track
from avatarbooth.runtime import StageFailure

from .limits import BodyFitError, BodyLimits, HEIGHT_METHODS, TORSO_NAMES
from .render import default_depth_camera, simulate_depth_frame, station_plate
from .ratios import _load_rig, render_rig_frame, rig_body_ratios
from .stage import fit_body_shape
from .body_shape import body_shape_from_inputs
from avatarbooth.cli import command_error

def register(subparsers) -> None:
    """`avatarbooth stage fit-body`, `avatarbooth bench body` and (from gender.py) `avatarbooth stage gender`."""
    p = subparsers.add_parser("fit-body", help="fit height and torso shape (and gender) to one capture (paper §5.3)")
    p.add_argument("capture_dir", metavar="CAPTURE_DIR")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--height-method", choices=HEIGHT_METHODS, default=None)
    p.add_argument("--gender", choices=("female", "male"), default=None, help="override the classifier")
    p.add_argument("--no-gender", action="store_true", help="skip the gender classifier (female weight 0)")
    p.set_defaults(func=_cmd_fit_body)
    b = subparsers.add_parser("bench-body", help="time the body fit + gender against the budget (0.03 s)")
    b.add_argument("--json", action="store_true")
    b.add_argument("--repeat", type=int, default=30)
    b.add_argument("--captures", default=None, help="a folder of captures to time on (default: synthetic)")
    b.set_defaults(func=_cmd_bench_body)
    e = subparsers.add_parser("eval-body", help="height/weight errors of the body fit on captures with truth.json")
    e.add_argument("captures", help="a folder of capture folders (or one)")
    e.add_argument("--json", action="store_true")
    e.add_argument("--gender", action="store_true", help="also classify gender from c1.jpg and score it")
    e.set_defaults(func=_cmd_eval_body)
    from .gender_commands import register as register_gender
    from .head_model_commands import register as register_head_model

    register_gender(subparsers)
    register_head_model(subparsers)


def fit_capture(folder, limits=None, classifier=None, gender_override_label=None, use_gender=True) -> dict:
    """Run the stage on one capture folder -> BodyShape fields + timings_ms (for the commands).

    The face crop comes from c1.jpg (HOG + 68 points, this module's stand-in for the landmark
    detector's forwarded crop). One-off costs (model loads, the rig ratios for this depth
    camera) are reported apart as ``setup_ms`` so ``timings_ms`` is the warm per-capture cost.
    """
    from avatarbooth.nodes.body_fitter.gender import GenderClassifier, GenderError, detect_face_crop
    from avatarbooth.recording import read_capture

    t0 = time.perf_counter()
    cap = read_capture(folder)
    rig = _load_rig()
    limits = BodyLimits.from_params(limits)
    overrides = {}
    crop = pts = None
    if gender_override_label:
        overrides["gender"] = gender_override_label
    elif use_gender:
        try:
            crop, pts = detect_face_crop(cap.c1_jpeg)
        except GenderError:
            crop = pts = None
    if not use_gender and not gender_override_label:
        overrides["gender"] = "male"   # female weight 0
    classifier = classifier or GenderClassifier()
    if crop is not None:
        classifier.warm_up()
    ratios = rig_body_ratios(rig, cap.calibration.depth, limits)
    setup_ms = 1e3 * (time.perf_counter() - t0)

    class _NoFace:
        def classify(self, crop, points):
            raise GenderError("no face found in c1.jpg for the gender classifier")

    out = body_shape_from_inputs(cap.depth, cap.background, cap.calibration.depth, crop, pts, rig, limits,
                                 classifier if crop is not None else _NoFace(), overrides,
                                 ratios_for=lambda cam: ratios)
    if not use_gender and not gender_override_label:
        out["gender"] = {"label": "unknown", "p_female": 0.0, "c_g": 0.0, "female_weight": 0.0, "source": "skipped"}
    out["setup_ms"] = setup_ms
    out["capture_id"] = cap.capture_id
    if cap.truth is not None:
        out["truth"] = {k: cap.truth.get(k) for k in ("height_m", "gender", "body_weights", "torso_widths_m")}
    return out


def _cmd_fit_body(args) -> int:
    from avatarbooth.recording import RecordingError

    limits = {"height_method": args.height_method} if args.height_method else None
    try:
        out = fit_capture(args.capture_dir, limits, gender_override_label=args.gender, use_gender=not args.no_gender)
    except RecordingError as exc:
        return command_error(str(exc))
    except (BodyFitError, StageFailure) as exc:
        return command_error(f"{args.capture_dir}: {exc}")
    if args.json:
        print(json.dumps(out, default=_json_default))
    else:
        print(f"height {100 * out['height_m']:.1f} cm ({out['height_method']}); "
              + ", ".join(f"{k} {100 * v:.1f} cm" for k, v in out["heights_m"].items()))
        print("weights " + ", ".join(f"{k} {v:.2f}" for k, v in out["weights"].items()))
        print("widths  " + ", ".join(f"{k} {100 * v:.1f} cm" for k, v in out["widths_m"].items()))
        g = out["gender"]
        print(f"gender  {g['label']} (p_female {g['p_female']:.2f}, c_g {g['c_g']:.1f}, source {g['source']})")
        for q in out["qa"]:
            if not q["ok"]:
                print(f"QA {q['check']}: {q['advice']}")
    return 0


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def _cmd_eval_body(args) -> int:
    from avatarbooth.recording import RecordingError, list_captures

    folders = list_captures(args.captures)
    if not folders:
        return command_error(f"{args.captures}: no capture folders (with capture.json) found")
    rows = []
    for f in track(folders, "eval-body"):
        try:
            out = fit_capture(f, use_gender=args.gender)
        except (RecordingError, BodyFitError, StageFailure) as exc:
            rows.append({"capture": str(f), "error": str(exc)})
            continue
        truth = out.get("truth") or {}
        row = {"capture": str(f), "height_m": out["height_m"], "heights_m": out["heights_m"],
               "truth_height_m": truth.get("height_m"), "weights": out["weights"],
               "truth_weights": truth.get("body_weights"), "gender": out["gender"],
               "truth_gender": truth.get("gender"), "widths_m": out["widths_m"],
               "truth_widths_m": truth.get("torso_widths_m"), "timings_ms": out["timings_ms"],
               "qa_failed": [q["check"] for q in out.get("qa", []) if not q["ok"]]}
        rows.append(row)
    summary = evaluate_heights(rows)
    summary["weights"] = evaluate_weights(rows)
    summary["widths"] = evaluate_widths(rows)
    fitted = [r for r in rows if "qa_failed" in r]
    summary["qa_failed"] = {c: sum(c in r["qa_failed"] for r in fitted) for c in sorted({c for r in fitted for c in r["qa_failed"]})}
    if args.gender:
        from avatarbooth.nodes.body_fitter.fisher import confusion

        scored = [r for r in rows if r.get("truth_gender") in ("female", "male") and "gender" in r]
        summary["gender"] = confusion([r["truth_gender"] for r in scored], [r["gender"]["label"] for r in scored])
        males = [r["gender"]["female_weight"] for r in scored if r["truth_gender"] == "male"]
        summary["gender"]["max_female_weight_for_male"] = max(males) if males else None
    result = {"captures": rows, "summary": summary}
    if args.json:
        print(json.dumps(result, default=_json_default))
    else:
        for method in HEIGHT_METHODS:
            if method not in summary:
                continue
            s = summary[method]
            print(f"{method}: n={s['n']} mean abs error {100 * s['mean_abs_m']:.2f} cm, max {100 * s['max_abs_m']:.2f} cm, "
                  f"mean signed {100 * s['mean_signed_m']:+.2f} cm")
        for name, w in summary["widths"].items():
            print(f"width {name}: n={w['n']} mean abs error {100 * w['mean_abs_m']:.2f} cm, max {100 * w['max_abs_m']:.2f} cm, "
                  f"mean signed {100 * w['mean_signed_m']:+.2f} cm")
        for check, n in summary["qa_failed"].items():
            print(f"qa {check}: failed on {n} of {len(fitted)} captures")
        for name, w in summary["weights"].items():
            print(f"weight {name}: n={w['n']} RMSE {w['rmse']:.3f}, correlation {w['corr']:.2f}")
        if "gender" in summary:
            g = summary["gender"]
            print(f"gender: accuracy {100 * g['accuracy']:.1f}% of {g['n']}, confusion {g['confusion']}, "
                  f"largest female weight for a male {g['max_female_weight_for_male']}")
    return 0


def evaluate_heights(rows: list[dict]) -> dict:
    """Mean/max absolute and mean signed height error per method over rows with a truth height."""
    out = {}
    for method in HEIGHT_METHODS:
        err = [r["heights_m"][method] - r["truth_height_m"] for r in rows
               if r.get("truth_height_m") is not None and method in r.get("heights_m", {})]
        if err:
            e = np.asarray(err)
            out[method] = {"n": int(e.size), "mean_abs_m": float(np.abs(e).mean()), "max_abs_m": float(np.abs(e).max()),
                           "mean_signed_m": float(e.mean())}
    return out


def evaluate_widths(rows: list[dict]) -> dict:
    """Mean/max absolute and mean signed error of the torso widths against truth.json's
    ``torso_widths_m`` (the same measurement on noise-free depth, ``avatarbooth.synth.body_truth``)."""
    out = {}
    for name in TORSO_NAMES:
        err = [r["widths_m"][name] - r["truth_widths_m"][name] for r in rows
               if name in (r.get("widths_m") or {}) and name in (r.get("truth_widths_m") or {})]
        if err:
            e = np.asarray(err)
            out[name] = {"n": int(e.size), "mean_abs_m": float(np.abs(e).mean()), "max_abs_m": float(np.abs(e).max()),
                         "mean_signed_m": float(e.mean())}
    return out


def evaluate_weights(rows: list[dict]) -> dict:
    """RMSE and correlation of the fitted torso weights against truth body_weights (where given)."""
    out = {}
    for name in TORSO_NAMES:
        pairs = [(r["weights"][name], r["truth_weights"][name]) for r in rows
                 if "weights" in r and (r.get("truth_weights") or {}).get(name) is not None]
        if len(pairs) >= 2:
            a = np.asarray(pairs, float)
            corr = float(np.corrcoef(a[:, 0], a[:, 1])[0, 1]) if a[:, 0].std() > 0 and a[:, 1].std() > 0 else 0.0
            out[name] = {"n": len(pairs), "rmse": float(np.sqrt(np.mean((a[:, 0] - a[:, 1]) ** 2))), "corr": corr}
    return out


def _cmd_bench_body(args) -> int:
    from avatarbooth.nodes.body_fitter.gender import GenderClassifier, GenderError, detect_face_crop

    rig = _load_rig()
    limits = BodyLimits()
    classifier = GenderClassifier()
    classifier.warm_up()
    frames = []
    if args.captures:
        from avatarbooth.recording import list_captures, read_capture

        for f in list_captures(args.captures)[:5]:
            cap = read_capture(f)
            try:
                crop, pts = detect_face_crop(cap.c1_jpeg)
            except GenderError:
                crop, pts = None, None
            frames.append((cap.depth, cap.background, cap.calibration.depth, crop, pts))
    if not frames:
        cam = default_depth_camera()
        z = render_rig_frame(rig, cam, 1.75)
        d, bg = simulate_depth_frame(z, station_plate(cam), np.random.default_rng(1))
        crop, pts = _bench_face()
        frames.append((d, bg, cam, crop, pts))
    t0 = time.perf_counter()
    cams = [f[2] if isinstance(f[2], Camera) else Camera.from_dict(f[2]) for f in frames]
    ratios = [rig_body_ratios(rig, c, limits) for c in cams]
    setup_ms = 1e3 * (time.perf_counter() - t0) / len(cams)
    body_ms, gender_ms, total_ms, cpu_ms, steps = [], [], [], [], {}
    for i in range(max(1, args.repeat)):
        k = i % len(frames)
        d, bg, _, crop, pts = frames[k]
        c0 = time.process_time()
        t0 = time.perf_counter()
        if crop is not None:
            try:
                classifier.classify(crop, pts)
            except GenderError:
                pass
        t1 = time.perf_counter()
        fit = fit_body_shape(d, bg, cams[k], rig, limits, ratios=ratios[k])
        t2 = time.perf_counter()
        for step, ms in fit.timings_ms.items():
            steps.setdefault(step, []).append(ms)
        cpu_ms.append(1e3 * (time.process_time() - c0))
        gender_ms.append(1e3 * (t1 - t0))
        body_ms.append(1e3 * (t2 - t1))
        total_ms.append(1e3 * (t2 - t0))
    try:
        load = os.getloadavg()[0]
    except (AttributeError, OSError):
        load = None
    res = {
        "repeat": len(total_ms), "inputs": "captures" if args.captures else "synthetic",
        "setup_ms_rig_ratios_per_camera": setup_ms,
        "body_fit_ms": {"p50": float(np.median(body_ms)), "max": float(np.max(body_ms))},
        "body_fit_steps_ms_p50": {k: float(np.median(v)) for k, v in steps.items()},
        "gender_ms": {"p50": float(np.median(gender_ms)), "max": float(np.max(gender_ms))},
        "total_ms": {"p50": float(np.median(total_ms)), "p95": float(np.percentile(total_ms, 95))},
        "cpu_ms_per_capture": {"p50": float(np.median(cpu_ms))},
        "load_average_1min": load, "cores": os.cpu_count(),
        "budget_ms": 30.0, "paper_ms": {"body_fit": 140.0, "gender": 100.0, "total": 240.0},
        "within_budget": bool(np.median(total_ms) <= 30.0),
    }
    if args.json:
        print(json.dumps(res))
    else:
        print(f"body fit {res['body_fit_ms']['p50']:.1f} ms (paper 140 ms), gender {res['gender_ms']['p50']:.1f} ms "
              f"(paper 100 ms), total p50 {res['total_ms']['p50']:.1f} ms / p95 {res['total_ms']['p95']:.1f} ms, "
              f"budget 30 ms; CPU {res['cpu_ms_per_capture']['p50']:.1f} ms per capture; one-off rig ratios {setup_ms:.0f} ms "
              f"per camera; load average {load}")
        print("body fit steps p50: " + ", ".join(f"{k} {v:.1f} ms" for k, v in res["body_fit_steps_ms_p50"].items()))
    return 0


def _bench_face():
    """A face crop + 68 points for the benchmark: scikit-image's astronaut (public domain)."""
    from avatarbooth.nodes.body_fitter.gender import GenderError, detect_face_crop_image

    try:
        from skimage import data

        img = np.ascontiguousarray(data.astronaut()[..., ::-1])
        return detect_face_crop_image(img)
    except (ImportError, GenderError):
        return None, None
