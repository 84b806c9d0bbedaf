"""The whole station in one process, its evaluation against ground truth, and its benchmark.

Commands (issue 8):

- ``avatarbooth process CAPTURE_DIR --out DIR --json``: every stage of paper Fig. 2 in one
  process (no sockets): landmarks (§5.1) → face fit (§5.2) and texture (§5.1) → gender (§5.3.2)
  and body fit (§5.3.1) → export (§4); writes the avatar files and prints per-stage results and
  timings.
- ``avatarbooth evaluate RECORDINGS --json``: runs :func:`run_pipeline` on each capture folder
  holding a ``truth.json`` and reports absolute errors (height, IPD, face weights, gender,
  reprojection, landmarks) beside DESIGN.md's targets.
- ``avatarbooth bench RECORDINGS --json``: per-stage timings beside the paper's Table 1 and our
  budgets, in process; then latency and throughput through the launched station
  (``launch/replay.yaml``) when the runtime provides it — and says what it could not measure.

The stage functions come from the nodes (CONTRACTS.md "Stage functions") and are imported
lazily; a stage that is not in this checkout yet is reported as unavailable, by name.
"""
from __future__ import annotations

import importlib
import json
import math
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

STAGES = ("landmarks", "face_fit", "texture", "gender", "body_fit", "export")

#: where each stage function lives (module, attribute) — CONTRACTS.md
STAGE_FUNCTIONS = {
    "landmarks": ("avatarbooth.nodes.landmark_detector.stereo", "detect_stereo_landmarks"),
    "face_fit": ("avatarbooth.nodes.face_fitter.fit", "fit_face_shape"),
    "texture": ("avatarbooth.nodes.texture_builder.stage", "build_face_texture"),
    "gender": ("avatarbooth.nodes.body_fitter.gender", "classify_gender"),
    "body_fit": ("avatarbooth.nodes.body_fitter.stage", "fit_body_shape"),
    "export": ("avatarbooth.nodes.exporter.export", "export_avatar"),
}

#: paper Table 1 (seconds, unoptimised single-threaded C++ on an i7 3.7 GHz)
PAPER_TABLE1_S = {"capture_io": 2.1, "landmarks": 3.54, "texture_warp": 0.76, "texture_composite": 0.78,
                  "texture": 1.54, "face_fit": 2.38, "body_fit": 0.14, "gender": 0.10, "total": 9.8,
                  "processing": 7.7}
#: DESIGN.md budgets (ms; throughput per minute)
BUDGETS_MS = {"landmarks": 250.0, "texture": 80.0, "face_fit": 20.0, "body_fit+gender": 30.0, "export": 150.0,
              "processing_p50": 600.0, "processing_p95": 1000.0}
BUDGET_THROUGHPUT_PER_MIN = 100.0
#: DESIGN.md accuracy targets
TARGETS = {"height_cm_mean": 1.0, "ipd_mm_mean": 1.0, "face_weights_rmse": 0.15, "landmark_nme": 0.05,
           "face_weights_rmse_1px": 0.05}


class StageUnavailable(RuntimeError):
    """A stage function is not in this checkout yet."""


def stage_function(stage: str):
    """The stage's function from its node module, or StageUnavailable naming what is missing."""
    module_name, attr = STAGE_FUNCTIONS[stage]
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name and (module_name == exc.name or module_name.startswith(exc.name + ".")):
            raise StageUnavailable(f"stage {stage} is not available yet: module {module_name} is not in this checkout") from None
        raise
    fn = getattr(module, attr, None)
    if fn is None and stage == "gender" and hasattr(module, "GenderClassifier"):
        classifier = _gender_classifier(module)
        fn = classifier.classify
    if fn is None:
        raise StageUnavailable(f"stage {stage} is not available yet: {module_name}.{attr} does not exist")
    return fn


_CLASSIFIERS: dict = {}


def _gender_classifier(module):
    if "onnx" not in _CLASSIFIERS:
        c = module.GenderClassifier()
        c.warm_up()
        _CLASSIFIERS["onnx"] = c
    return _CLASSIFIERS["onnx"]


@dataclass
class PipelineResult:
    """One capture through every stage.

    Attributes:
        capture_id, subject: from capture.json.
        status: "exported" | "failed" | "incomplete" (a stage unavailable).
        stage: the stage that failed or was unavailable ("" when exported).
        reason: what went wrong, for a person.
        results: per-stage JSON-able results.
        timings_ms: per-stage wall time, plus "processing" (landmarks start → export end).
        files: avatar files written by the exporter.
        raw: per-stage Python results (not JSON), for evaluate.
    """

    capture_id: str
    subject: str
    status: str = "exported"
    stage: str = ""
    reason: str = ""
    results: dict = field(default_factory=dict)
    timings_ms: dict = field(default_factory=dict)
    files: dict = field(default_factory=dict)
    unavailable: list = field(default_factory=list)
    raw: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        return {"capture_id": self.capture_id, "subject": self.subject, "status": self.status, "stage": self.stage,
                "reason": self.reason, "files": self.files, "unavailable": self.unavailable,
                "timings_ms": {k: round(v, 2) for k, v in self.timings_ms.items()}, "stages": self.results}


def _jsonable(x):
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    return x


def _failure_types() -> tuple:
    """Exception types that mean "this capture cannot be processed" (vs a bug)."""
    types: list = [ValueError]
    try:
        from avatarbooth.runtime import StageFailure

        types.append(StageFailure)
    except Exception:  # noqa: BLE001 - the runtime may not be importable yet
        pass
    return tuple(types)


def body_weight_vector(rig, torso: dict, female_weight: float) -> np.ndarray:
    """(4,) body weights in ``rig.body_names`` order from the fit's dict and v_4 (Eq. 5)."""
    out = np.zeros(len(rig.body_names))
    for i, name in enumerate(rig.body_names):
        if name == "female":
            out[i] = float(torso.get("female", female_weight))
        else:
            out[i] = float(torso.get(name, 0.0))
    return out


def run_pipeline(capture, rig, out_dir: str | Path | None, helmet: bool = True, overrides: dict | None = None
                 ) -> PipelineResult:
    """Every stage on one in-memory :class:`avatarbooth.recording.Capture` (paper Fig. 2).

    Stages that cannot run (a missing module, a failed upstream stage) are recorded, not raised;
    ``out_dir`` (the output root; the exporter writes ``out_dir/<capture_id>/`` and
    ``out_dir/index.json``) None skips the export.
    """
    overrides = overrides or {}
    res = PipelineResult(capture.capture_id, capture.subject)
    failures = _failure_types()

    def run(stage, fn_args):
        """Run a stage; returns its output or None (and records why)."""
        try:
            fn = stage_function(stage)
        except StageUnavailable as exc:
            res.unavailable.append(stage)
            if res.status == "exported":
                res.status, res.stage, res.reason = "incomplete", stage, str(exc)
            res.results[stage] = {"status": "unavailable", "reason": str(exc)}
            return None
        t0 = time.perf_counter()
        try:
            out = fn(*fn_args[0], **fn_args[1])
        except failures as exc:
            res.timings_ms[stage] = (time.perf_counter() - t0) * 1e3
            if res.status in ("exported", "incomplete"):
                res.status, res.stage, res.reason = "failed", stage, f"{type(exc).__name__}: {exc}"
            res.results[stage] = {"status": "failed", "reason": str(exc)}
            return None
        res.timings_ms[stage] = (time.perf_counter() - t0) * 1e3
        res.raw[stage] = out
        return out

    def skipped(stage, why):
        res.results[stage] = {"status": "skipped", "reason": why}

    t_start = time.perf_counter()
    cal = capture.calibration
    lm = run("landmarks", ((capture.c1_jpeg, capture.c2_jpeg, cal), {}))
    if lm is not None:
        res.results["landmarks"] = {
            "status": "ok", "best_camera": lm.best_camera, "landmarks_3d": np.round(lm.landmarks_3d, 5).tolist(),
            "reprojection_px_mean": float(np.mean(lm.reprojection_px)), "qa": _jsonable(lm.qa),
            "crop_offset": list(map(int, lm.crop_offset)), "crop_shape": list(lm.crop.shape),
            "head_pose_deg": _jsonable(getattr(lm, "head_pose_deg", {})), "timings_ms": _jsonable(lm.timings_ms)}
    face = tex = gender = body = None
    if lm is not None:
        face = run("face_fit", ((lm.landmarks_3d, rig), {"pupils_3d": getattr(lm, "pupils_3d", None),
                                                           "points_2d": lm.points_2d, "calibration": cal,
                                                           "detector": getattr(lm, "backend", None)}))
        if face is not None:
            res.results["face_fit"] = {"status": "ok", "weights": dict(zip(rig.face_names, np.round(face.weights, 5).tolist())),
                                       "ipd_mm": float(face.ipd_mm), "rms_mm": float(face.rms_mm),
                                       "iterations": int(face.iterations)}
        if overrides.get("generic_face"):
            skipped("texture", "generic face requested")
        else:
            tex = run("texture", ((lm.crop, lm.crop_points, rig), {}))
            if tex is not None:
                res.results["texture"] = {"status": "ok", "skin_tone": _jsonable(tex.skin_tone),
                                          "timings_ms": _jsonable(tex.timings_ms)}
        gender = run("gender", ((lm.crop, lm.crop_points), {}))
        if gender is not None:
            res.results["gender"] = {"status": "ok", "label": gender.label, "p_female": float(gender.p_female),
                                     "c_g": float(gender.c_g), "female_weight": float(gender.female_weight)}
    else:
        for s in ("face_fit", "texture", "gender"):
            skipped(s, "no landmarks")
    female_weight = float(gender.female_weight) if gender is not None else 0.0
    body = run("body_fit", ((capture.depth, capture.background, cal.depth, rig), {"female_weight": female_weight}))
    if body is not None:
        res.results["body_fit"] = {"status": "ok", "height_m": float(body.height_m), "height_method": body.height_method,
                                   "heights_m": _jsonable(body.heights_m), "weights": _jsonable(body.weights),
                                   "widths_m": _jsonable(body.widths_m), "qa": _jsonable(body.qa)}
    if out_dir is None:
        skipped("export", "no output folder")
    elif face is None or body is None or (tex is None and not overrides.get("generic_face")):
        missing = [s for s, x in (("face_fit", face), ("body_fit", body), ("texture", tex)) if x is None]
        skipped("export", f"needs {', '.join(missing)}")
    else:
        texture_image = tex.image if tex is not None else rig.reference_texture()
        bw = body_weight_vector(rig, body.weights, female_weight)
        extras = {"subject": capture.subject, "gender": res.results.get("gender", {}),
                  "qa": _jsonable((lm.qa if lm else []) + list(body.qa)), "source": "avatarbooth process"}
        files = run("export", ((rig, capture.capture_id, np.asarray(face.weights), bw, float(body.height_m),
                                float(face.ipd_mm), texture_image, str(out_dir)),
                               {"helmet": helmet, "extras": extras,
                                "skin_tone": None if tex is None else [float(x) for x in tex.skin_tone]}))
        if files is not None:
            res.files = {k: str(v) for k, v in dict(files).items()}
            res.results["export"] = {"status": "ok", "files": res.files}
    res.timings_ms["processing"] = (time.perf_counter() - t_start) * 1e3
    if res.status == "exported" and not res.files and out_dir is not None:
        res.status, res.stage, res.reason = "failed", "export", "no avatar files were written"
    return res


# ------------------------------------------------------------------------------------------ evaluate


def _stats(values) -> dict:
    a = np.abs(np.asarray([v for v in values if v is not None and np.isfinite(v)], float))
    if a.size == 0:
        return {"mean": None, "std": None, "max": None, "n": 0}
    return {"mean": round(float(a.mean()), 4), "std": round(float(a.std()), 4), "max": round(float(a.max()), 4),
            "n": int(a.size)}


def _signed_mean(values) -> float | None:
    return round(float(np.mean(values)), 4) if values else None


def landmark_nme(points: np.ndarray, truth: np.ndarray, subset=slice(None)) -> float:
    """Mean point-to-point error over the 68 points (or ``subset``) of (68, 2) arrays, divided by
    the outer-eye-corner distance (36–45) of the truth."""
    d = float(np.linalg.norm(truth[36] - truth[45]))
    return float(np.mean(np.linalg.norm(points[subset] - truth[subset], axis=1)) / d)


def face_weights_from_noisy_landmarks(rig, capture, sigma_px: float, rng: np.random.Generator):
    """Face-fit weights from the truth landmarks projected into c1 and c2 with ``sigma_px``
    Gaussian noise and triangulated (DESIGN accuracy: RMSE ≤ 0.05 at 1 px). None if no fitter."""
    from avatarbooth.cameras import triangulate

    try:
        fit = stage_function("face_fit")
    except StageUnavailable:
        return None
    q = np.asarray(capture.truth["landmarks_3d"], float)
    cal = capture.calibration
    p1 = cal.c1.project(q) + rng.normal(0, sigma_px, (68, 2))
    p2 = cal.c2.project(q) + rng.normal(0, sigma_px, (68, 2))
    X, _ = triangulate(cal.c1, cal.c2, p1, p2)
    return np.asarray(fit(X, rig).weights, float)


def evaluate_capture(capture, rig, result: PipelineResult, rng: np.random.Generator) -> dict:
    """Absolute errors of one processed capture against its truth.json."""
    t = capture.truth
    row: dict = {"capture_id": capture.capture_id, "status": result.status, "stage": result.stage,
                 "reason": result.reason}
    lm, face, body, gender = (result.raw.get(k) for k in ("landmarks", "face_fit", "body_fit", "gender"))
    if body is not None:
        row["height_cm_signed"] = (float(body.height_m) - float(t["height_m"])) * 100.0
        row["height_cm"] = abs(row["height_cm_signed"])
        torso = [n for n in rig.body_names if n != "female" and n in body.weights and n in t.get("body_weights", {})]
        if torso:
            row["torso_weights_mae"] = float(np.mean([abs(body.weights[n] - t["body_weights"][n]) for n in torso]))
    if face is not None:
        row["ipd_mm_signed"] = float(face.ipd_mm) - float(t["ipd_mm"])
        row["ipd_mm"] = abs(row["ipd_mm_signed"])
        if "ipd_mm_eyeball_centres" in t:  # synth truth: ipd_mm = rendered pupils; the old truth for reference
            row["ipd_mm_eyeball_centres_signed"] = float(face.ipd_mm) - float(t["ipd_mm_eyeball_centres"])
            row["ipd_mm_eyeball_centres"] = abs(row["ipd_mm_eyeball_centres_signed"])
        tw = t.get("face_weights") or {}
        if tw:
            w_true = np.array([tw[n] for n in rig.face_names], float)
            row["face_weights_se"] = float(np.mean((np.asarray(face.weights, float) - w_true) ** 2))
    if gender is not None and t.get("gender") in ("female", "male"):
        row["gender_correct"] = bool(gender.label == t["gender"])
    if lm is not None:
        row["reprojection_px"] = float(np.mean(lm.reprojection_px))
        q_true = np.asarray(t["landmarks_3d"], float)
        err3 = np.linalg.norm(np.asarray(lm.landmarks_3d, float) - q_true, axis=1) * 1000.0
        row["landmark_3d_mm"] = float(np.mean(err3))
        row["landmark_3d_inner_mm"] = float(np.mean(err3[17:]))
        nmes, inner = [], []
        for k, name in enumerate(("c1", "c2")):
            truth_2d = capture.calibration.cameras[name].project(q_true)
            p2 = np.asarray(lm.points_2d[k], float)
            nmes.append(landmark_nme(p2, truth_2d))
            inner.append(landmark_nme(p2, truth_2d, slice(17, 68)))
        row["landmark_nme"] = float(np.mean(nmes))
        row["landmark_nme_inner"] = float(np.mean(inner))
    if t.get("face_weights"):
        w1 = face_weights_from_noisy_landmarks(rig, capture, 1.0, rng)
        if w1 is not None:
            w_true = np.array([t["face_weights"][n] for n in rig.face_names], float)
            row["face_weights_se_1px"] = float(np.mean((w1 - w_true) ** 2))
    row["processing_ms"] = result.timings_ms.get("processing")
    return row


def summarize_evaluation(rows: list[dict]) -> dict:
    """The evaluate JSON: errors over all captures (absolute), beside DESIGN.md's targets."""
    def col(key):
        return [r[key] for r in rows if key in r]

    se = col("face_weights_se")
    se1 = col("face_weights_se_1px")
    g = col("gender_correct")
    out = {
        "count": len(rows),
        "exported": sum(r["status"] == "exported" for r in rows),
        "failed": [{k: r[k] for k in ("capture_id", "stage", "reason")} for r in rows if r["status"] == "failed"],
        "height_cm": _stats(col("height_cm")),
        "ipd_mm": _stats(col("ipd_mm")),
        "ipd_mm_vs_eyeball_centres": _stats(col("ipd_mm_eyeball_centres")),
        "face_weights_rmse": round(math.sqrt(float(np.mean(se))), 4) if se else None,
        "face_weights_rmse_1px": round(math.sqrt(float(np.mean(se1))), 4) if se1 else None,
        "gender_accuracy": round(float(np.mean(g)), 4) if g else None,
        "reprojection_px": _stats(col("reprojection_px"))["mean"],
        "landmark_nme": _stats(col("landmark_nme")),
        "landmark_nme_inner": _stats(col("landmark_nme_inner")),
        "bias": {"height_cm": _signed_mean(col("height_cm_signed")), "ipd_mm": _signed_mean(col("ipd_mm_signed")),
                 "ipd_mm_vs_eyeball_centres": _signed_mean(col("ipd_mm_eyeball_centres_signed"))},
        "landmark_3d_mm": _stats(col("landmark_3d_mm")),
        "landmark_3d_inner_mm": _stats(col("landmark_3d_inner_mm")),
        "torso_weights_mae": _stats(col("torso_weights_mae"))["mean"],
        "targets": TARGETS,
    }
    checks = {}
    if out["height_cm"]["mean"] is not None:
        checks["height_cm_mean"] = out["height_cm"]["mean"] <= TARGETS["height_cm_mean"]
    if out["ipd_mm"]["mean"] is not None:
        checks["ipd_mm_mean"] = out["ipd_mm"]["mean"] <= TARGETS["ipd_mm_mean"]
    if out["face_weights_rmse"] is not None:
        checks["face_weights_rmse"] = out["face_weights_rmse"] <= TARGETS["face_weights_rmse"]
    if out["face_weights_rmse_1px"] is not None:
        checks["face_weights_rmse_1px"] = out["face_weights_rmse_1px"] <= TARGETS["face_weights_rmse_1px"]
    if out["landmark_nme"]["mean"] is not None:
        checks["landmark_nme"] = out["landmark_nme"]["mean"] <= TARGETS["landmark_nme"]
    out["met"] = checks
    return out


def evaluate_recordings(recordings: str | Path, out_dir: str | Path | None = None, limit: int | None = None,
                        progress=None) -> dict:
    """Process every capture folder with a truth.json under ``recordings`` and compare."""
    from avatarbooth.recording import list_captures, read_capture
    from avatarbooth.rig import load_rig

    rig = load_rig()
    folders = [f for f in list_captures(recordings) if (f / "truth.json").is_file()]
    if limit:
        folders = folders[:limit]
    if not folders:
        raise FileNotFoundError(f"{recordings}: no capture folder with a truth.json; make some with "
                                "`avatarbooth synth --out DIR --count 20`")
    rng = np.random.default_rng(0)
    rows = []
    unavailable: set = set()
    with tempfile.TemporaryDirectory(prefix="avatarbooth-eval-") as tmp:
        base = Path(out_dir) if out_dir else Path(tmp)
        for folder in folders:
            cap = read_capture(folder)
            result = run_pipeline(cap, rig, base)
            unavailable.update(result.unavailable)
            row = evaluate_capture(cap, rig, result, rng)
            rows.append(row)
            if progress:
                progress(row)
    summary = summarize_evaluation(rows)
    summary["unavailable_stages"] = sorted(unavailable)
    summary["captures"] = [{k: (round(v, 4) if isinstance(v, float) else v) for k, v in r.items()} for r in rows]
    return summary


# ------------------------------------------------------------------------------------------ bench


def percentile(values, q) -> float | None:
    v = [x for x in values if x is not None]
    return round(float(np.percentile(v, q)), 2) if v else None


def bench_in_process(recordings: str | Path, repeats: int = 1, warmup: int = 1, limit: int | None = None,
                     progress=None) -> dict:
    """Per-stage wall times of :func:`run_pipeline` on warm models (the first ``warmup`` runs are
    discarded), one capture at a time, exporting into a temporary folder."""
    from avatarbooth.recording import list_captures, read_capture
    from avatarbooth.rig import load_rig

    rig = load_rig()
    folders = list_captures(recordings)
    if limit:
        folders = folders[:limit]
    if not folders:
        raise FileNotFoundError(f"{recordings}: no capture folders; make some with `avatarbooth synth --out DIR --count 5`")
    captures, io_ms = [], []
    for f in folders:
        t0 = time.perf_counter()
        captures.append(read_capture(f))
        io_ms.append((time.perf_counter() - t0) * 1e3)
    per_stage: dict[str, list[float]] = {s: [] for s in STAGES}
    sub: dict[str, list[float]] = {"texture_warp": [], "texture_composite": [], "texture_inpaint": []}
    processing: list[float] = []
    statuses: dict[str, int] = {}
    unavailable: set = set()
    with tempfile.TemporaryDirectory(prefix="avatarbooth-bench-") as tmp:
        for i in range(warmup):
            run_pipeline(captures[i % len(captures)], rig, Path(tmp) / f"warmup-{i}")  # loads every model
        n = 0
        for r in range(repeats):
            for cap in captures:
                res = run_pipeline(cap, rig, Path(tmp) / f"{cap.capture_id}-{r}")
                n += 1
                statuses[res.status] = statuses.get(res.status, 0) + 1
                unavailable.update(res.unavailable)
                for s in STAGES:
                    if s in res.timings_ms and res.results.get(s, {}).get("status") == "ok":
                        per_stage[s].append(res.timings_ms[s])
                tex = res.raw.get("texture")
                if tex is not None:
                    for k in ("warp", "composite", "inpaint"):
                        if k in (tex.timings_ms or {}):
                            sub[f"texture_{k}"].append(float(tex.timings_ms[k]))
                if res.status == "exported":
                    processing.append(res.timings_ms["processing"])
                if progress:
                    progress(res)
    stages = {s: {"p50_ms": percentile(v, 50), "p95_ms": percentile(v, 95), "n": len(v)} for s, v in per_stage.items()}
    bg = [a + b for a, b in zip(per_stage["body_fit"], per_stage["gender"])]
    stages["body_fit+gender"] = {"p50_ms": percentile(bg, 50), "p95_ms": percentile(bg, 95), "n": len(bg)}
    for k, v in sub.items():
        stages[k] = {"p50_ms": percentile(v, 50), "p95_ms": percentile(v, 95), "n": len(v)}
    stages["capture_io"] = {"p50_ms": percentile(io_ms, 50), "p95_ms": percentile(io_ms, 95), "n": len(io_ms),
                            "what": "read_capture of the folder (JPEG bytes + 16-bit PNG decode)"}
    p50 = percentile(processing, 50)
    return {
        "runs": n, "statuses": statuses, "unavailable_stages": sorted(unavailable), "stages": stages,
        "processing_ms": {"p50": p50, "p95": percentile(processing, 95), "n": len(processing)},
        "sequential_throughput_per_min": round(60000.0 / float(np.mean(processing)), 1) if processing else None,
    }


def table1_rows(stages: dict, processing: dict) -> list[dict]:
    """Rows of the benchmark table: ours (p50) beside paper Table 1 and DESIGN.md's budget."""
    def ours(key):
        return (stages.get(key) or {}).get("p50_ms")

    rows = [
        {"stage": "capture + I/O (ours: reading the capture folder)", "key": "capture_io", "paper_ms": 2100,
         "budget_ms": None},
        {"stage": "landmarks (both photos, incl. JPEG decode)", "key": "landmarks", "paper_ms": 3540, "budget_ms": 250},
        {"stage": "  texture warp", "key": "texture_warp", "paper_ms": 760, "budget_ms": None},
        {"stage": "  texture composite (+ inpaint)", "key": "texture_composite", "paper_ms": 780, "budget_ms": None},
        {"stage": "texture warp + composite + inpaint", "key": "texture", "paper_ms": 1540, "budget_ms": 80},
        {"stage": "face shape fitting", "key": "face_fit", "paper_ms": 2380, "budget_ms": 20},
        {"stage": "body fitting", "key": "body_fit", "paper_ms": 140, "budget_ms": None},
        {"stage": "gender", "key": "gender", "paper_ms": 100, "budget_ms": None},
        {"stage": "body fitting + gender", "key": "body_fit+gender", "paper_ms": 240, "budget_ms": 30},
        {"stage": "export (.glb, .vrm)", "key": "export", "paper_ms": None, "budget_ms": 150},
    ]
    for r in rows:
        r["ours_p50_ms"] = ours(r["key"])
        r["met"] = None if r["ours_p50_ms"] is None or r["budget_ms"] is None else r["ours_p50_ms"] <= r["budget_ms"]
    rows.append({"stage": "processing p50 (snapshot in -> avatar on disk)", "key": "processing_p50", "paper_ms": 7700,
                 "budget_ms": 600, "ours_p50_ms": processing.get("p50"),
                 "met": None if processing.get("p50") is None else processing["p50"] <= 600})
    rows.append({"stage": "processing p95", "key": "processing_p95", "paper_ms": None, "budget_ms": 1000,
                 "ours_p50_ms": processing.get("p95"),
                 "met": None if processing.get("p95") is None else processing["p95"] <= 1000})
    io = ours("capture_io")
    rows.append({"stage": "total (capture I/O + processing p50)", "key": "total", "paper_ms": 9800, "budget_ms": None,
                 "ours_p50_ms": None if io is None or processing.get("p50") is None else round(io + processing["p50"], 2),
                 "met": None})
    return rows


def _launch_station(recordings_dir: Path, landmark_replicas: int, work: Path):
    """A replay station (launch/replay.yaml) with ``landmark_replicas`` landmark detectors, its
    store and output under ``work``; returns the launcher's Station (not started)."""
    from avatarbooth.launch.launcher import load_launch

    station = load_launch("replay", out=str(work / "out"), store=str(work / "store"), run_dir=str(work / "run"))
    for node in station.nodes:
        if node.name == "landmark_detector":
            node.replicas = int(landmark_replicas)
    return station


class _Driver:
    """The ``until`` callback of ``run_station``: latency one capture at a time, then a backlog
    replayed under new capture ids for ``seconds`` (kept ``backlog`` deep), then the drain."""

    def __init__(self, station, folders, latency_count: int, seconds: float, backlog: int, drain_s: float):
        self.station, self.folders = station, folders
        self.latency_count, self.seconds, self.backlog, self.drain_s = latency_count, seconds, backlog, drain_s
        self.client = None
        self.phase = "latency"
        self.n = 0
        self.current = None
        self.latency: list[dict] = []
        self.submitted: list[str] = []
        self.t0 = self.t_stop = self.t_drain = 0.0
        self.error = ""

    def submit(self, tag: str) -> str:
        folder = self.folders[self.n % len(self.folders)]
        self.n += 1
        rep = self.client.request("coordinator", {"cmd": "capture", "recording": str(folder),
                                                  "capture_id": f"{folder.name}-{tag}{self.n}"}, timeout_s=30)
        if "error" in rep:
            raise RuntimeError(f"{folder}: {rep['error']}")
        return rep["capture_id"]

    def rows(self, ids) -> list[dict]:
        return self.client.request("coordinator", {"cmd": "status", "ids": list(ids)}, timeout_s=30).get("captures", [])

    def __call__(self, launcher):
        from avatarbooth.runtime.client import StationClient

        try:
            if self.client is None:
                self.client = StationClient(self.station.endpoints, curve=self.station.curve)
            now = time.time()
            if self.phase == "latency":
                if self.current is None:
                    if len(self.latency) >= self.latency_count:
                        self.phase, self.t0 = "throughput", now
                        return None
                    self.current = (self.submit("lat"), now)
                    return None
                row = self.rows([self.current[0]])
                if row and row[0]["state"] in ("exported", "failed"):
                    self.latency.append(row[0])
                    self.current = None
                elif now - self.current[1] > self.station.capture_deadline_s + 30:
                    self.error = f"capture {self.current[0]} not terminal after {now - self.current[1]:.0f} s"
                    return 1
                return None
            open_ids = [r["capture_id"] for r in self.rows(self.submitted) if r["state"] not in ("exported", "failed")]
            if self.phase == "throughput":
                for _ in range(max(0, self.backlog - len(open_ids))):
                    self.submitted.append(self.submit("tp"))
                if now - self.t0 >= self.seconds:
                    self.phase, self.t_stop = "drain", now
                return None
            if not open_ids:
                return 0
            if now - self.t_stop > self.drain_s:
                self.error = f"{len(open_ids)} capture(s) still not terminal {self.drain_s:.0f} s after the backlog stopped"
                return 1
            return None
        except Exception as exc:  # noqa: BLE001 - end the run with the reason
            self.error = f"{type(exc).__name__}: {exc}"
            return 1


def _latency_summary(rows: list[dict], skip_first: bool = True) -> dict:
    ms = [1000.0 * (r["finished_at"] - r["requested_at"]) for r in rows
          if r.get("finished_at") and r["state"] == "exported"]
    if skip_first and len(ms) > 1:
        ms = ms[1:]  # the first capture warms caches in every node
    return {"p50": percentile(ms, 50), "p95": percentile(ms, 95), "n": len(ms),
            "failed": sum(r["state"] == "failed" for r in rows)}


def measure_station(recordings: str | Path, landmark_replicas: int, seconds: float = 60.0, latency_count: int = 6,
                    backlog: int = 16, drain_s: float = 180.0) -> dict:
    """Latency (one capture at a time) and sustained throughput (a backlog for ``seconds``)
    through ``launch/replay.yaml`` with ``landmark_replicas`` landmark detectors (DESIGN Budgets).

    Throughput counts captures exported in the window [first export of the backlog,
    +``seconds``]; "lost" are submitted captures that never reached a terminal state.
    """
    from avatarbooth.launch.launcher import run_station
    from avatarbooth.recording import list_captures

    folders = list_captures(recordings)
    if not folders:
        raise FileNotFoundError(f"{recordings}: no capture folders")
    with tempfile.TemporaryDirectory(prefix="avatarbooth-station-") as tmp:
        station = _launch_station(Path(recordings), landmark_replicas, Path(tmp))
        driver = _Driver(station, folders, latency_count, seconds, backlog, drain_s)
        code = run_station(station, until=driver, quiet=True)
        # the station is stopped now; the catalogue outlives it: read the backlog's rows from the store
        from avatarbooth.store import CaptureStore

        store = CaptureStore(station.store)
        try:
            tp_rows = [store.catalogue.get(cid) for cid in driver.submitted]
        finally:
            store.close()
    tp_rows = [r for r in tp_rows if r is not None]
    done = sorted(r["finished_at"] for r in tp_rows if r["state"] == "exported" and r.get("finished_at"))
    per_min = None
    window = None
    if done:
        t_a = done[0]
        t_b = min(t_a + seconds, done[-1])
        in_window = [t for t in done if t_a < t <= t_b]
        if t_b > t_a and in_window:
            window = t_b - t_a
            per_min = round(60.0 * len(in_window) / window, 1)
    return {
        "landmark_replicas": landmark_replicas,
        "exit_code": code, "error": driver.error,
        "latency_ms": _latency_summary(driver.latency),
        "per_min": per_min, "window_s": round(window, 1) if window else None,
        "submitted": len(driver.submitted), "exported": len(done),
        "failed": sum(r["state"] == "failed" for r in tp_rows),
        "lost": len(driver.submitted) - sum(r["state"] in ("exported", "failed") for r in tp_rows),
        "failures": sorted({f"{r['stage']}: {r['reason']}" for r in tp_rows if r["state"] == "failed"})[:5],
    }


def bench_station(recordings: str | Path, seconds: float, replicas=(1, 2), latency_count: int = 6) -> dict:
    """Latency and throughput through the launched station (``launch/replay.yaml``), one launch
    per landmark replica count. Returns what was measured and, under "not_measured", what could
    not be and why."""
    launch_file = Path(__file__).resolve().parents[1] / "launch" / "replay.yaml"
    why = None
    try:
        importlib.import_module("avatarbooth.launch.launcher")
        importlib.import_module("avatarbooth.runtime.client")
    except ModuleNotFoundError as exc:
        why = f"{exc.name} (the runtime) is not in this checkout yet"
    if why is None and not launch_file.is_file():
        why = f"{launch_file} is not in this checkout yet"
    if why:
        return {"latency_ms": None, "throughput_per_min": {str(r): None for r in replicas},
                "not_measured": [f"station latency and throughput: {why}"]}
    out: dict = {"not_measured": [], "runs": {}}
    for r in replicas:
        try:
            res = measure_station(recordings, r, seconds, latency_count)
        except Exception as exc:  # noqa: BLE001 - report, do not hide
            out["runs"][str(r)] = None
            out["not_measured"].append(f"station with {r} landmark replica(s): {type(exc).__name__}: {exc}")
            continue
        out["runs"][str(r)] = res
        if res["error"]:
            out["not_measured"].append(f"station with {r} landmark replica(s) ended early: {res['error']}")
    out["throughput_per_min"] = {str(r): (out["runs"].get(str(r)) or {}).get("per_min") for r in replicas}
    lat = [(k, v["latency_ms"]) for k, v in out["runs"].items() if v and v["latency_ms"]["p50"] is not None]
    out["latency_ms"] = min(lat, key=lambda kv: kv[1]["p50"])[1] | {"landmark_replicas": int(min(lat, key=lambda kv: kv[1]["p50"])[0])} if lat else None
    return out


# ------------------------------------------------------------------------------------------ commands


def _fail(msg: str, code: int = 1) -> int:
    print(msg, file=sys.stderr)
    return code


def cmd_process(args) -> int:
    from avatarbooth.recording import RecordingError, read_capture

    try:
        cap = read_capture(args.capture)
    except RecordingError as exc:
        return _fail(f"process: {exc}")
    try:
        from avatarbooth.rig import load_rig

        rig = load_rig()
    except ModuleNotFoundError:
        return _fail("process: the template rig (avatarbooth.rig) is not available in this checkout; build it first")
    out = Path(args.out)
    overrides = {"generic_face": True} if args.generic_face else {}
    res = run_pipeline(cap, rig, out, helmet=not args.no_helmet, overrides=overrides)
    doc = res.to_json()
    if args.json:
        print(json.dumps(_jsonable(doc)))
    else:
        print(f"{res.capture_id} ({res.subject}): {res.status}" + (f" at {res.stage}: {res.reason}" if res.stage else ""))
        for s in STAGES:
            r = res.results.get(s, {})
            ms = res.timings_ms.get(s)
            print(f"  {s:10s} {r.get('status', '-'):12s} {'' if ms is None else f'{ms:8.1f} ms'}")
        print(f"  processing {res.timings_ms['processing']:.1f} ms (one capture in a fresh process: includes loading "
              "every model; `avatarbooth bench` measures warm stages)")
        for k, v in res.files.items():
            print(f"  {k}: {v}")
    return 0 if res.status == "exported" else 1


def cmd_evaluate(args) -> int:
    def progress(row):
        if not args.json:
            bits = [f"{k} {row[k]:.3f}" for k in ("height_cm", "ipd_mm", "landmark_nme") if k in row]
            print(f"{row['capture_id']}: {row['status']} {' '.join(bits)}", flush=True)

    try:
        summary = evaluate_recordings(args.recordings, args.out, args.limit, progress)
    except FileNotFoundError as exc:
        return _fail(f"evaluate: {exc}")
    except ModuleNotFoundError as exc:
        return _fail(f"evaluate: {exc.name} is not available in this checkout")
    if args.json:
        print(json.dumps(_jsonable(summary)))
    else:
        s = summary
        print(f"{s['count']} captures, {s['exported']} exported; unavailable stages: {s['unavailable_stages'] or 'none'}")
        print(f"  height error cm  {s['height_cm']}   (target mean <= 1.0)")
        print(f"  IPD error mm     {s['ipd_mm']}   (target mean <= 1.0)")
        if s["ipd_mm_vs_eyeball_centres"]["n"]:
            print(f"    vs eyeball centres {s['ipd_mm_vs_eyeball_centres']} (the old synth truth, for reference)")
        print(f"  face weights RMSE {s['face_weights_rmse']} end to end (target <= 0.15); "
              f"{s['face_weights_rmse_1px']} from 1 px landmarks (target <= 0.05)")
        print(f"  gender accuracy  {s['gender_accuracy']}")
        print(f"  reprojection px  {s['reprojection_px']}")
        print(f"  landmark NME     {s['landmark_nme']}   (target mean <= 0.05)")
        for f in s["failed"]:
            print(f"  failed {f['capture_id']} at {f['stage']}: {f['reason']}")
    return 0


def cmd_bench(args) -> int:
    def progress(res):
        if not args.json:
            print(f"  {res.capture_id}: {res.status} {res.timings_ms.get('processing', 0):.0f} ms", flush=True)

    try:
        local = bench_in_process(args.recordings, args.repeats, args.warmup, args.limit, progress)
    except FileNotFoundError as exc:
        return _fail(f"bench: {exc}")
    except ModuleNotFoundError as exc:
        return _fail(f"bench: {exc.name} is not available in this checkout")
    not_measured = [f"stage {s}: not available in this checkout" for s in local["unavailable_stages"]]
    if args.no_station:
        station = {"latency_ms": None, "throughput_per_min": {"1": None, "2": None},
                   "not_measured": ["station latency and throughput: skipped (--no-station)"]}
    else:
        station = bench_station(args.recordings, args.seconds)
    not_measured += station.get("not_measured", [])
    processing = dict(local["processing_ms"], source="in_process")
    if station.get("latency_ms") and station["latency_ms"].get("p50") is not None:
        processing = dict(station["latency_ms"], source="station")
    doc = {
        "stages": local["stages"],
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
    }
    if args.json:
        print(json.dumps(_jsonable(doc)))
        return 0
    print(f"{'stage':48s} {'paper ms':>9s} {'budget ms':>10s} {'ours p50':>9s}  met")
    for r in doc["table"]:
        def f(x):
            return "-" if x is None else f"{x:.0f}" if x >= 10 else f"{x:.1f}"
        print(f"{r['stage']:48s} {f(r['paper_ms']):>9s} {f(r['budget_ms']):>10s} {f(r['ours_p50_ms']):>9s}  "
              f"{'-' if r['met'] is None else 'yes' if r['met'] else 'NO'}")
    print(f"sequential in-process throughput: {doc['in_process']['sequential_throughput_per_min']} /min")
    print(f"station throughput per min (landmark replicas): {doc['throughput_per_min']} (budget >= 100)")
    for m in not_measured:
        print(f"not measured: {m}")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("process", help="run every stage on one capture folder in this process (no sockets)")
    p.add_argument("capture", help="a capture folder (capture.json, calibration.json, c1.jpg, c2.jpg, depth.png, background.png)")
    p.add_argument("--out", required=True, help="output root; the avatar goes to OUT/<capture_id>/")
    p.add_argument("--no-helmet", action="store_true", help="export without the helmet")
    p.add_argument("--generic-face", action="store_true", help="use the reference texture instead of the photo (paper §7)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_process)

    p = subparsers.add_parser("evaluate", help="process synthetic captures and report errors against truth.json")
    p.add_argument("recordings", help="a folder of capture folders with truth.json (or one capture folder)")
    p.add_argument("--out", default=None, help="keep the avatars here (default: a temporary folder)")
    p.add_argument("--limit", type=int, default=None, help="at most this many captures")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_evaluate)

    p = subparsers.add_parser("bench", help="per-stage timings beside paper Table 1, latency and throughput")
    p.add_argument("recordings", help="a folder of capture folders")
    p.add_argument("--repeats", type=int, default=1, help="passes over the captures in process (default 1)")
    p.add_argument("--warmup", type=int, default=1, help="untimed runs first, to load every model (default 1)")
    p.add_argument("--limit", type=int, default=None, help="at most this many captures")
    p.add_argument("--seconds", type=float, default=60.0, help="throughput window through the station (default 60)")
    p.add_argument("--no-station", action="store_true", help="only the in-process part")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_bench)
