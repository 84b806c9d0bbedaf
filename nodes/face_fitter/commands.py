"""Commands of the face fit: ``fit-face`` (on capture folders, against truth when present) and
``fit-face-model`` (measure a detector's error model).
"""
from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path
import numpy as np

from avatarbooth.rig import load_rig
from .eq2 import DEPTH_WEIGHT, IPD_METHOD, IPD_METHODS
from .fit import fit_face_shape
from avatarbooth.cli import command_error


def fit_capture(folder, backend: str | None = None, limits: dict | None = None, rig=None, **fit_opts) -> dict:
    """Landmarks + face fit of one capture folder: the fit-face report, plus its errors against
    truth.json when the folder has one (synthetic captures)."""
    from avatarbooth.nodes.landmark_detector.stereo import detect_stereo_landmarks
    from avatarbooth.recording import read_capture

    cap = read_capture(folder)
    rig = rig or load_rig()
    if rig is None:
        raise RuntimeError("the template rig (avatarbooth.rig) is not installed; build it with `avatarbooth rig build`")
    t0 = time.perf_counter()
    lm = detect_stereo_landmarks(cap.c1_jpeg, cap.c2_jpeg, cap.calibration, backend, limits,
                                 names=(f"{cap.folder}/c1.jpg", f"{cap.folder}/c2.jpg"))
    t1 = time.perf_counter()
    fit = fit_face_shape(lm.landmarks_3d, rig, pupils_3d=lm.pupils_3d, detector=lm.backend, points_2d=lm.points_2d,
                         calibration=cap.calibration, **fit_opts)
    t2 = time.perf_counter()
    out = {
        "capture": str(cap.folder), "capture_id": cap.capture_id, "best_camera": lm.best_camera,
        "weights": {k: round(float(v), 5) for k, v in zip(rig.face_names, fit.weights)},
        "rotation": np.round(fit.rotation, 6).tolist(), "translation": np.round(fit.translation, 6).tolist(),
        "ipd_mm": round(fit.ipd_mm, 3), "ipd_method": fit.ipd_method,
        "ipd_mm_landmarks": round(fit.ipd_mm_landmarks, 3), "ipd_mm_eyeballs": round(fit.ipd_mm_eyeballs, 3),
        "ipd_mm_landmarks_rig": round(fit.ipd_mm_landmarks_rig, 3),
        "ipd_mm_pupils": None if math.isnan(fit.ipd_mm_pupils) else round(fit.ipd_mm_pupils, 3),
        "ipd_mm_pupils_calibrated": None if math.isnan(fit.ipd_mm_pupils_calibrated) else round(fit.ipd_mm_pupils_calibrated, 3),
        "ipd_mm_far_pd": None if math.isnan(fit.ipd_mm_far_pd) else round(fit.ipd_mm_far_pd, 3),
        "method": fit.method,
        "pupils": lm.pupils_dict(),
        "rms_mm": round(fit.rms_mm, 4), "iterations": fit.iterations,
        "reprojection_px": np.round(lm.reprojection_px, 3).tolist(),
        "reprojection_px_median": round(float(np.median(lm.reprojection_px)), 3),
        "qa": lm.qa, "view_angles_deg": lm.view_angles_deg, "head_pose_deg": lm.head_pose_deg, "backend": lm.backend,
        "timings_ms": {"landmarks": lm.timings_ms, "landmarks_ms": round(1000 * (t1 - t0), 2),
                       "face_fit_ms": round(1000 * (t2 - t1), 3)},
    }
    truth = cap.truth or {}
    if truth:
        tr: dict = {}
        made_with = (truth.get("extras") or {}).get("rig_version")
        if made_with is not None:
            tr["rig_version_match"] = made_with == getattr(rig, "version", None)
            if not tr["rig_version_match"]:
                print(f"fit-face: {cap.folder} was made with rig {made_with}, this rig is {getattr(rig, 'version', '?')}: "
                      "its weight truth does not apply (run `avatarbooth synth` again)", file=sys.stderr)
        if truth.get("ipd_mm") is not None:
            tr["ipd_mm"] = truth["ipd_mm"]
            tr["ipd_error_mm"] = {"landmarks": round(fit.ipd_mm_landmarks - truth["ipd_mm"], 3),
                                  "eyeballs": round(fit.ipd_mm_eyeballs - truth["ipd_mm"], 3),
                                  "landmarks_rig": round(fit.ipd_mm_landmarks_rig - truth["ipd_mm"], 3)}
            if not math.isnan(fit.ipd_mm_pupils):
                tr["ipd_error_mm"]["pupils"] = round(fit.ipd_mm_pupils - truth["ipd_mm"], 3)
            if not math.isnan(fit.ipd_mm_pupils_calibrated):
                tr["ipd_error_mm"]["pupils_calibrated"] = round(fit.ipd_mm_pupils_calibrated - truth["ipd_mm"], 3)
            if not math.isnan(fit.ipd_mm_far_pd):
                tr["ipd_error_mm"]["far_pd"] = round(fit.ipd_mm_far_pd - truth["ipd_mm"], 3)
        tw = truth.get("face_weights") or {}
        if tw and all(k in tw for k in rig.face_names):
            tv = np.array([tw[k] for k in rig.face_names])
            tr["weights_rmse"] = round(float(np.sqrt(np.mean((fit.weights - tv) ** 2))), 4)
        if truth.get("landmarks_3d") is not None:
            tq = np.asarray(truth["landmarks_3d"], float)
            if tq.shape == (68, 3):
                tr["landmarks_3d_error_mm"] = round(1000 * float(np.mean(np.linalg.norm(lm.landmarks_3d - tq, axis=1))), 3)
                # the avatar's landmark vertices (fitted rig, posed by the fit) against the truth
                fitted = np.asarray(rig.face_landmarks(fit.weights), float) @ fit.rotation.T + fit.translation
                tr["fitted_landmarks_3d_error_mm"] = round(1000 * float(np.mean(np.linalg.norm(fitted - tq, axis=1))), 3)
                tr["landmarks_3d_offset_mm"] = np.round(1000 * (lm.landmarks_3d - tq), 1).tolist()
                # the detector's own accuracy, against the truth landmarks projected into each camera
                cams = (cap.calibration.c1, cap.calibration.c2)
                nmes = []
                for k, cam in enumerate(cams):
                    tp = cam.project(tq)
                    nmes.append(float(np.mean(np.linalg.norm(lm.points_2d[k] - tp, axis=1)) / np.linalg.norm(tp[36] - tp[45])))
                tr["nme_2d"] = {"c1": round(nmes[0], 4), "c2": round(nmes[1], 4)}
        out["truth"] = tr
    return out


def summarise_truth(rows: list[dict]) -> dict:
    """Mean errors over captures with truth: IPD per estimate, weights RMSE, 3-D landmark error."""
    rows = [r for r in rows if r.get("truth")]
    if not rows:
        return {}
    out: dict = {"n": len(rows)}
    ipd = [r["truth"]["ipd_error_mm"] for r in rows if "ipd_error_mm" in r["truth"]]
    if ipd:
        keys = sorted(set().union(*ipd))
        out["ipd_mean_abs_error_mm"] = {k: round(float(np.mean([abs(e[k]) for e in ipd if k in e])), 3) for k in keys}
        out["ipd_mean_error_mm"] = {k: round(float(np.mean([e[k] for e in ipd if k in e])), 3) for k in keys}
        out["ipd_max_abs_error_mm"] = {k: round(float(np.max([abs(e[k]) for e in ipd if k in e])), 3) for k in keys}
        out["ipd_sd_error_mm"] = {k: round(float(np.std([e[k] for e in ipd if k in e])), 3) for k in keys}
        out["ipd_n"] = {k: sum(k in e for e in ipd) for k in keys}
        out["ipd_best_method"] = min(out["ipd_mean_abs_error_mm"], key=out["ipd_mean_abs_error_mm"].get)
    for key in ("weights_rmse", "landmarks_3d_error_mm", "fitted_landmarks_3d_error_mm"):
        vals = [r["truth"][key] for r in rows if key in r["truth"]]
        if vals:
            out[f"mean_{key}"] = round(float(np.mean(vals)), 4)
    offs = [r["truth"]["landmarks_3d_offset_mm"] for r in rows if "landmarks_3d_offset_mm" in r["truth"]]
    if offs:
        # per landmark: the mean offset of the triangulated detections from the truth landmarks
        # (station frame, mm) — a consistent offset says the rig's landmark vertex and the
        # detector's convention disagree there (a correspondence to revisit, §5.2)
        m = np.mean(np.array(offs), axis=0)
        out["landmark_bias_mm"] = np.round(m, 1).tolist()
        groups = {"jaw": slice(0, 17), "brows": slice(17, 27), "nose": slice(27, 36), "eyes": slice(36, 48),
                  "mouth": slice(48, 68)}
        out["landmark_bias_mm_by_group"] = {g: np.round(m[sl].mean(0), 1).tolist() for g, sl in groups.items()}
        out["landmark_bias_worst"] = [int(i) for i in np.argsort(-np.linalg.norm(m[:, :2], axis=1))[:8]]
    return out


def cmd_fit_face(args) -> int:
    from avatarbooth.nodes.landmark_detector.backends import LandmarkError
    from avatarbooth.recording import RecordingError, list_captures

    folders = list_captures(args.capture_dir)
    if not folders:
        return command_error(f"avatarbooth stage fit-face: {args.capture_dir}: no capture folder (capture.json) here")
    opts = {}
    if args.depth_weight is not None:
        opts["depth_weight"] = args.depth_weight
    if args.ipd_method:
        opts["ipd_method"] = args.ipd_method
    if args.method:
        opts["method"] = args.method
    rows, failed = [], 0
    for folder in folders:
        try:
            rows.append(fit_capture(folder, args.backend, **opts))
        except (LandmarkError, RecordingError, RuntimeError, ValueError) as exc:
            failed += 1
            if len(folders) == 1:
                return command_error(f"avatarbooth stage fit-face: {exc}")
            rows.append({"capture": str(folder), "error": str(exc)})
    ok = [r for r in rows if "error" not in r]
    if len(folders) == 1:
        result = rows[0]
    else:
        result = {"captures": rows, "failed": failed, "summary": summarise_truth(ok)}
    if args.json:
        print(json.dumps(result))
        return 0
    for out in rows:
        if "error" in out:
            print(f"{out['capture']}: FAILED {out['error']}")
            continue
        print(f"{out['capture']}: best camera {out['best_camera']}, IPD {out['ipd_mm']:.1f} mm ({out['ipd_method']}; "
              f"pupils {out['ipd_mm_pupils']}, landmarks {out['ipd_mm_landmarks']:.1f}, eyeballs {out['ipd_mm_eyeballs']:.1f}, "
              f"landmarks_rig {out['ipd_mm_landmarks_rig']:.1f}), RMS {out['rms_mm']:.2f} mm, {out['iterations']} iterations")
        if len(folders) == 1:
            for k, v in out["weights"].items():
                print(f"  {k:24s} {v:.3f}")
        for item in out["qa"]:
            if not item["ok"]:
                print(f"  QA {item['check']}: {item['advice']}")
        if "truth" in out:
            print(f"  truth: {out['truth']}")
    if len(folders) > 1:
        print(f"summary: {result['summary']}")
    return 0


def cmd_fit_face_model(args) -> int:
    """``avatarbooth stage fit-face-model DIR... --out FILE``: measure the detector error model
    (nodes/landmark_detector/error_model.py) on synthetic captures with truth.json."""
    from avatarbooth.nodes.landmark_detector.stereo import detect_stereo_landmarks
    from avatarbooth.nodes.landmark_detector.backends import LandmarkError
    from avatarbooth.nodes.landmark_detector.error_model import build_error_model, model_path
    from avatarbooth.recording import RecordingError, list_captures, read_capture

    rig = load_rig()
    if rig is None:
        return command_error("avatarbooth stage fit-face-model: the template rig is not installed; `avatarbooth rig build`")
    samples, skipped = [], []
    for root in args.capture_dirs:
        if not Path(root).is_dir():
            return command_error(f"avatarbooth stage fit-face-model: {root}: no such folder (pass folders of synthetic captures)")
        for folder in list_captures(root):
            try:
                cap = read_capture(folder)
                t = cap.truth or {}
                if not t.get("face_weights") or t.get("landmarks_3d") is None:
                    skipped.append(f"{folder}: no truth.json face weights/landmarks")
                    continue
                if (t.get("extras") or {}).get("rig_version") not in (None, rig.version):
                    print(f"fit-face-model: {folder} was made with rig {t['extras']['rig_version']}, this rig is "
                          f"{rig.version} (used anyway: only the landmark vertices must match)", file=sys.stderr)
                lm = detect_stereo_landmarks(cap.c1_jpeg, cap.c2_jpeg, cap.calibration, args.backend)
            except (LandmarkError, RecordingError) as exc:
                skipped.append(f"{folder}: {exc}")
                continue
            samples.append({"q": lm.landmarks_3d, "truth_landmarks": np.asarray(t["landmarks_3d"], float),
                            "truth_weights": np.array([t["face_weights"][n] for n in rig.face_names], float),
                            "pupils_3d": lm.pupils_3d, "ipd_mm": float(t["ipd_mm"])})
    if len(samples) < 10:
        print(f"avatarbooth stage fit-face-model: {len(samples)} usable captures (need ≥ 10; e.g. `avatarbooth synth "
              f"--count 40 --faces ../shared/data/faces_london`); skipped: {skipped[:3]}", file=sys.stderr)
        return 1
    model, report = build_error_model(samples, rig, args.backend,
                                      provenance={"captures": [str(c) for c in args.capture_dirs], "rig_version": rig.version,
                                                  "made_by": "avatarbooth stage fit-face-model"})
    out = Path(args.out) if args.out else model_path(args.backend)
    out.write_text(json.dumps(model.to_json()) + "\n")
    report.update({"out": str(out), "skipped": skipped, "held": model.held, "prior_sd": model.prior_sd,
                   "ipd_pupils_bias_mm": model.ipd_pupils_bias_mm})
    print(json.dumps(report) if args.json else "\n".join(f"{k}: {v}" for k, v in report.items()))
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("fit-face-model", help="measure the landmark detector's error model for the face fit "
                              "on synthetic captures with truth (re-established correspondence, weights, prior)")
    p.add_argument("capture_dirs", nargs="+", metavar="CAPTURE_DIR")
    p.add_argument("--backend", choices=("dlib", "mediapipe"), default="dlib")
    p.add_argument("--out", default=None, help="JSON file (default: nodes/landmark_detector/detector_model_<backend>.json)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_fit_face_model)

    p = subparsers.add_parser("fit-face", help="landmarks + face shape fit of a capture folder (or a folder of them; paper §5.2)")
    p.add_argument("capture_dir", metavar="CAPTURE_DIR")
    p.add_argument("--backend", choices=("dlib", "mediapipe"), default=None)
    p.add_argument("--depth-weight", type=float, default=None,
                   help=f"z weight of the inner landmarks (default {DEPTH_WEIGHT}; 1 = the paper's Eq. 2)")
    p.add_argument("--method", choices=("eq2", "calibrated", "reprojection"), default=None,
                   help="face fit: the paper's Eq. 2, or calibrated by the detector's measured error model (default when stored)")
    p.add_argument("--ipd-method", choices=IPD_METHODS, default=None,
                   help=f"which IPD estimate is ipd_mm (default {IPD_METHOD})")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_fit_face)
