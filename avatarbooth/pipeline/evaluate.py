"""``avatarbooth eval captures``: synthetic captures through the station's graph, errors against truth.json.

Each capture folder holding a ``truth.json`` (``avatarbooth synth``) runs through
:class:`avatarbooth.pipeline.inprocess.Pipeline`; the absolute errors (height, IPD, face weights,
gender, reprojection, landmarks, the hair's class and colour) are reported beside DESIGN.md's
accuracy targets.
"""
from __future__ import annotations

import math
import tempfile
from pathlib import Path

import numpy as np
from avatarbooth.progress import track
from avatarbooth.uncertainty import signed_stats

#: DESIGN.md accuracy targets
TARGETS = {"height_cm_mean": 1.0, "torso_width_cm_max": 1.5, "ipd_mm_mean": 1.0, "face_weights_rmse": 0.15, "landmark_nme": 0.05,
           "face_weights_rmse_1px": 0.05}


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


def face_weights_from_noisy_landmarks(pipeline, landmarks, capture, sigma_px: float, rng: np.random.Generator,
                                      face_names) -> np.ndarray | None:
    """(n_face,) weights the graph's face-fit node finds on the truth landmarks projected into c1
    and c2 with ``sigma_px`` Gaussian noise and triangulated (DESIGN accuracy: RMSE ≤ 0.05 at
    1 px). ``landmarks``: the capture's FaceLandmarks, whose 3-D points are replaced (no pupils,
    no detector: the plain Eq. 2). None when the fit fails."""
    import msgspec

    from avatarbooth.cameras import triangulate

    # the face identity's own landmarks (truth.json keeps them apart when the synthesizer opened
    # the lids, an expression the identity weights do not hold)
    q = np.asarray(capture.truth.get("landmarks_3d_identity") or capture.truth["landmarks_3d"], float)
    cal = capture.calibration
    p1 = cal.c1.project(q) + rng.normal(0, sigma_px, (68, 2))
    p2 = cal.c2.project(q) + rng.normal(0, sigma_px, (68, 2))
    X, _ = triangulate(cal.c1, cal.c2, p1, p2)
    # no pupils and no detector name (wherever the schema version keeps them): the plain Eq. 2 fit
    present = {f.name for f in msgspec.structs.fields(landmarks)}
    cleared = {k: v for k, v in (("faces", {}), ("timings_ms", {}), ("pupils", None), ("backend", ""))
               if k in present}
    noisy = msgspec.structs.replace(landmarks, landmarks_3d=np.asarray(X, np.float64), **cleared)
    graph = pipeline.graph
    shapes = [m for m in graph.call(graph.producer("FaceShape"), {"FaceLandmarks": noisy}, capture.capture_id)
              if m.schema == "FaceShape"]
    if not shapes:
        return None
    return np.array([shapes[0].weights[n] for n in face_names], float)


def evaluate_capture(capture, rig, result, rng: np.random.Generator, pipeline=None) -> dict:
    """Absolute errors of one processed capture (a PipelineResult) against its truth.json.

    ``pipeline`` (the one that processed it) also gives the face weights from 1 px landmarks."""
    t = capture.truth
    row: dict = {"capture_id": capture.capture_id, "status": result.status, "stage": result.stage,
                 "reason": result.reason}
    lm, face, body = (result.messages.get(k) for k in ("landmarks", "face_fit", "body_fit"))
    if body is not None:
        row["height_cm_signed"] = (float(body.height_m) - float(t["height_m"])) * 100.0
        row["height_cm"] = abs(row["height_cm_signed"])
        for name, true_w in (t.get("torso_widths_m") or {}).items():
            if name in (body.widths_m or {}):
                row[f"width_cm_signed_{name}"] = (float(body.widths_m[name]) - float(true_w)) * 100.0
        torso = [n for n in rig.body_names if n != "female" and n in body.weights and n in t.get("body_weights", {})]
        if torso:
            row["torso_weights_mae"] = float(np.mean([abs(body.weights[n] - t["body_weights"][n]) for n in torso]))
        if t.get("gender") in ("female", "male"):
            row["gender_correct"] = bool((body.gender or {}).get("label") == t["gender"])
    if face is not None:
        row["ipd_mm_signed"] = float(face.ipd_mm) - float(t["ipd_mm"])
        row["ipd_mm"] = abs(row["ipd_mm_signed"])
        # recordings made before truth.json's ipd_mm became the eyes' rotation centres (the far PD)
        # held the rendered pupils there and the centres beside them: both are reported
        if "ipd_mm_eyeball_centres" in t and t.get("ipd_source") != "rotation_centres":
            row["ipd_mm_eyeball_centres_signed"] = float(face.ipd_mm) - float(t["ipd_mm_eyeball_centres"])
            row["ipd_mm_eyeball_centres"] = abs(row["ipd_mm_eyeball_centres_signed"])
        tw = t.get("face_weights") or {}
        if tw:
            w = np.array([face.weights[n] for n in rig.face_names], float)
            w_true = np.array([tw[n] for n in rig.face_names], float)
            row["face_weights_se"] = float(np.mean((w - w_true) ** 2))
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
        if t.get("face_weights") and pipeline is not None:
            w1 = face_weights_from_noisy_landmarks(pipeline, lm, capture, 1.0, rng, rig.face_names)
            if w1 is not None:
                w_true = np.array([t["face_weights"][n] for n in rig.face_names], float)
                row["face_weights_se_1px"] = float(np.mean((w1 - w_true) ** 2))
    row.update(hair_errors(t.get("hair"), result.messages.get("texture")))
    row["processing_ms"] = result.timings_ms.get("processing")
    return row


def hair_errors(truth_hair: dict | None, texture) -> dict:
    """The hair the texture stage read (FaceTexture ``hair_class``, ``hair_rgb``) against the hair a
    synthetic subject wears (truth.json ``hair``: its front-view class and the sRGB colour it was
    tinted to): {"hair_class_true", "hair_class_read", "hair_class_correct", "hair_colour_de00"}
    (CIEDE2000; only when both colours exist); {} for recordings without hair truth."""
    if not truth_hair or texture is None:
        return {}
    from avatarbooth.likeness.metrics import srgb_difference

    read = str(getattr(texture, "hair_class", "") or "")
    out = {"hair_class_true": truth_hair.get("class"), "hair_class_read": read}
    if not read:   # not measured (the helmet was on): not a wrong reading
        return out
    out["hair_class_correct"] = read == truth_hair.get("class")
    rgb_true, rgb_read = truth_hair.get("rgb"), list(getattr(texture, "hair_rgb", []) or [])
    if rgb_true and len(rgb_read) == 3:
        out["hair_colour_de00"] = srgb_difference(rgb_read, rgb_true)
    return out


def summarize_evaluation(rows: list[dict]) -> dict:
    """The evaluate JSON: errors over all captures (absolute), beside DESIGN.md's targets."""
    def col(key):
        return [r[key] for r in rows if key in r]

    se = col("face_weights_se")
    se1 = col("face_weights_se_1px")
    g = col("gender_correct")
    hc = col("hair_class_correct")
    confusions: dict[str, int] = {}
    for r in rows:
        if r.get("hair_class_correct") is False:
            key = f"{r['hair_class_true']}->{r['hair_class_read'] or 'unmeasured'}"
            confusions[key] = confusions.get(key, 0) + 1
    out = {
        "count": len(rows),
        "exported": sum(r["status"] == "exported" for r in rows),
        "failed": [{k: r[k] for k in ("capture_id", "stage", "reason")} for r in rows if r["status"] == "failed"],
        "height_cm": _stats(col("height_cm")),
        "ipd_mm": _stats(col("ipd_mm")),
        "ipd_mm_signed": signed_stats(col("ipd_mm_signed")),
        "ipd_mm_vs_eyeball_centres": _stats(col("ipd_mm_eyeball_centres")),
        "face_weights_rmse": round(math.sqrt(float(np.mean(se))), 4) if se else None,
        "face_weights_rmse_1px": round(math.sqrt(float(np.mean(se1))), 4) if se1 else None,
        "gender_accuracy": round(float(np.mean(g)), 4) if g else None,
        "gender_correct": f"{sum(g)}/{len(g)}" if g else None,
        # the texture stage's hair class and colour against the synthetic subject's hair
        "hair_class_accuracy": round(float(np.mean(hc)), 4) if hc else None,
        "hair_class_correct": f"{sum(hc)}/{len(hc)}" if hc else None,
        "hair_class_confusions": dict(sorted(confusions.items())),
        "hair_unmeasured": sum(1 for r in rows if "hair_class_read" in r and not r["hair_class_read"]),
        "hair_colour_de00": _stats(col("hair_colour_de00")),
        "reprojection_px": _stats(col("reprojection_px"))["mean"],
        "landmark_nme": _stats(col("landmark_nme")),
        "landmark_nme_inner": _stats(col("landmark_nme_inner")),
        "bias": {"height_cm": _signed_mean(col("height_cm_signed")), "ipd_mm": _signed_mean(col("ipd_mm_signed")),
                 "ipd_mm_vs_eyeball_centres": _signed_mean(col("ipd_mm_eyeball_centres_signed"))},
        "landmark_3d_mm": _stats(col("landmark_3d_mm")),
        "landmark_3d_inner_mm": _stats(col("landmark_3d_inner_mm")),
        "torso_weights_mae": _stats(col("torso_weights_mae"))["mean"],
        # the fitted torso widths against truth.json's (avatarbooth.synth.body_truth), cm
        "torso_widths_cm": {k[len("width_cm_signed_"):]: {**_stats(col(k)), "bias": _signed_mean(col(k))}
                            for k in sorted({k for r in rows for k in r if k.startswith("width_cm_signed_")})},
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
    if out["torso_widths_cm"]:
        checks["torso_width_cm_max"] = all(v["max"] is not None and v["max"] <= TARGETS["torso_width_cm_max"]
                                           for v in out["torso_widths_cm"].values())
    out["met"] = checks
    return out


def evaluate_recordings(recordings: str | Path, out_dir: str | Path | None = None, limit: int | None = None,
                        progress=None, overrides: dict | None = None) -> dict:
    """Process every capture folder with a truth.json under ``recordings`` and compare;
    ``overrides``: the operator's per-capture overrides for every capture (e.g. {"helmet": False})."""
    from avatarbooth.recording import list_captures, read_capture
    from avatarbooth.rig import load_rig

    folders = [f for f in list_captures(recordings) if (f / "truth.json").is_file()]
    if limit:
        folders = folders[:limit]
    if not folders:
        raise FileNotFoundError(f"{recordings}: no capture folder with a truth.json; make some with "
                                "`avatarbooth synth --out DIR --count 20`")
    from .inprocess import Pipeline

    rig = load_rig()
    rng = np.random.default_rng(0)
    rows = []
    with tempfile.TemporaryDirectory(prefix="avatarbooth-eval-") as tmp, \
            Pipeline(Path(out_dir) if out_dir else Path(tmp)) as pipeline:
        for folder in track(folders, "eval captures"):
            cap = read_capture(folder)
            result = pipeline.run(folder, overrides=overrides)
            row = evaluate_capture(cap, rig, result, rng, pipeline)
            rows.append(row)
            if progress:
                progress(row)
    summary = summarize_evaluation(rows)
    summary["captures"] = [{k: (round(v, 4) if isinstance(v, float) else v) for k, v in r.items()} for r in rows]
    return summary
