"""``avatarbooth bench station``, in process: per-stage timings of the station's graph beside paper Table 1.

The captures run through :class:`avatarbooth.pipeline.inprocess.Pipeline` (the nodes of
``launch/replay.yaml`` on the in-process transport) one at a time, on warm models. Each stage's
time is the node's own timing of its computation (the message's ``timings_ms``:
:data:`avatarbooth.pipeline.inprocess.STAGE_TIMING`), as Table 1 times the paper's stages;
"nodes" gives each node's whole ``process`` call from the envelope trace (message building
included: the texture node's PNG encoding, the exporter's PNG decoding); "capture_io" is the
players reading the capture folder; "processing" runs from the players' end to the last node's. The station part (latency and
throughput through the launched station) is :mod:`avatarbooth.pipeline.station`.
"""
from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from .inprocess import STAGES
from avatarbooth.progress import track

#: paper Table 1 (seconds, unoptimised single-threaded C++ on an i7 3.7 GHz)
PAPER_TABLE1_S = {"capture_io": 2.1, "landmarks": 3.54, "texture_warp": 0.76, "texture_composite": 0.78,
                  "texture": 1.54, "face_fit": 2.38, "body_fit": 0.14, "gender": 0.10, "total": 9.8,
                  "processing": 7.7}
#: DESIGN.md budgets (ms; throughput per minute)
BUDGETS_MS = {"landmarks": 250.0, "texture": 80.0, "face_fit": 20.0, "body_fit+gender": 30.0, "export": 150.0,
              "processing_p50": 600.0, "processing_p95": 1000.0}
BUDGET_THROUGHPUT_PER_MIN = 100.0


def percentile(values, q) -> float | None:
    v = [x for x in values if x is not None]
    return round(float(np.percentile(v, q)), 2) if v else None


def _summary(values: list[float], **extra) -> dict:
    return {"p50_ms": percentile(values, 50), "p95_ms": percentile(values, 95), "n": len(values), **extra}


def bench_in_process(recordings: str | Path, repeats: int = 1, warmup: int = 1, limit: int | None = None,
                     progress=None) -> dict:
    """Per-stage times of the graph on warm models (the first ``warmup`` runs are discarded),
    one capture at a time, exporting into a temporary folder; each run gets its own capture id."""
    from avatarbooth.recording import list_captures

    from .inprocess import Pipeline

    folders = list_captures(recordings)
    if limit:
        folders = folders[:limit]
    if not folders:
        raise FileNotFoundError(f"{recordings}: no capture folders; make some with `avatarbooth synth --out DIR --count 5`")
    per_stage: dict[str, list[float]] = {s: [] for s in (*STAGES, "body_fit+gender", "capture_io")}
    sub: dict[str, list[float]] = {"texture_warp": [], "texture_composite": [], "texture_inpaint": []}
    node_ms: dict[str, list[float]] = {}
    processing: list[float] = []
    statuses: dict[str, int] = {}
    n = 0
    with tempfile.TemporaryDirectory(prefix="avatarbooth-bench-") as tmp, Pipeline(Path(tmp) / "out") as pipeline:
        for i in range(warmup):
            folder = folders[i % len(folders)]
            pipeline.run(folder, capture_id=f"{folder.name}-warmup{i}")   # first-touch allocations, caches
        for r in range(repeats):
            for folder in track(folders, f"bench pass {r + 1}/{repeats}"):
                res = pipeline.run(folder, capture_id=f"{folder.name}-{r}")
                n += 1
                statuses[res.status] = statuses.get(res.status, 0) + 1
                for s in STAGES:
                    if s in res.timings_ms and res.results.get(s, {}).get("status") == "ok":
                        per_stage[s].append(res.timings_ms[s])
                if res.results.get("body_fit", {}).get("status") == "ok":
                    per_stage["body_fit+gender"].append(res.timings_ms["body_fit"] + res.timings_ms["gender"])
                for name, ms in res.node_ms.items():
                    node_ms.setdefault(name, []).append(ms)
                if "capture_io" in res.timings_ms:
                    per_stage["capture_io"].append(res.timings_ms["capture_io"])
                tex = res.messages.get("texture")
                if tex is not None:
                    for k in ("warp", "composite", "inpaint"):
                        if k in (tex.timings_ms or {}):
                            sub[f"texture_{k}"].append(float(tex.timings_ms[k]))
                if res.status == "exported":
                    processing.append(res.timings_ms["processing"])
                if progress:
                    progress(res)
    stages = {s: _summary(v) for s, v in per_stage.items() if s != "capture_io"}
    stages.update({k: _summary(v) for k, v in sub.items()})
    stages["capture_io"] = _summary(per_stage["capture_io"],
                                    what="the players reading the capture folder (JPEG bytes + 16-bit PNG decode)")
    return {
        "runs": n, "statuses": statuses, "stages": stages,
        "nodes": {name: _summary(v) for name, v in node_ms.items()},
        "processing_ms": {"p50": percentile(processing, 50), "p95": percentile(processing, 95), "n": len(processing)},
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


#: the performance targets on 2 cores (the booth's machine): (what, target, at most or at least)
PERF_TARGETS = {"landmarks_p50_ms": 60.0, "capture_to_avatar_p50_ms": 250.0, "capture_to_avatar_p95_ms": 500.0,
                "throughput_per_min": 300.0, "preview_p50_ms": 150.0, "station_peak_mb": 1536.0}


def perf_target_rows(stages: dict, station: dict) -> list[dict]:
    """One row per :data:`PERF_TARGETS` entry: {target, limit, ours, met (None when not measured)}.

    capture to avatar: the station's latency with one subject (requested -> exported); the
    preview: both photos published -> the landmark detector done, one capture in flight; memory:
    the station's processes' PSS summed (shared pages split), its RSS sum beside it in ``note``."""
    runs = [r for r in (station.get("runs") or {}).values() if r]
    lat = station.get("latency_ms") or {}
    previews = [r["preview_ms"]["one_in_flight"]["p50"] for r in runs
                if (r.get("preview_ms") or {}).get("one_in_flight", {}).get("p50") is not None]
    per_min = [r["per_min"] for r in runs if r.get("per_min") is not None]
    pss = [r["peak_pss_mb_station"] for r in runs if r.get("peak_pss_mb_station") is not None]
    rss = [r["peak_rss_mb_station"] for r in runs if r.get("peak_rss_mb_station") is not None]
    ours = {"landmarks_p50_ms": (stages.get("landmarks") or {}).get("p50_ms"),
            "capture_to_avatar_p50_ms": lat.get("p50"), "capture_to_avatar_p95_ms": lat.get("p95"),
            "throughput_per_min": max(per_min) if per_min else None,
            "preview_p50_ms": min(previews) if previews else None,
            "station_peak_mb": max(pss) if pss else None}
    rows = []
    for key, limit in PERF_TARGETS.items():
        v = ours[key]
        at_least = key == "throughput_per_min"
        met = None if v is None else (v >= limit if at_least else v <= limit)
        note = f"RSS summed {max(rss):.0f} MB" if key == "station_peak_mb" and rss else ""
        rows.append({"target": key, "limit": limit, "at_least": at_least, "ours": v, "met": met, "note": note})
    return rows
