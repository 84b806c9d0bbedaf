"""Benchmark of the landmark and face-fit stages on 18 MP JPEGs (DESIGN budgets, paper Table 1).

The photos are made from scikit-image's public-domain astronaut photo (Eileen Collins, NASA),
upscaled by rendering it as a flat picture at head height into both 3456×5184 station cameras
with sensor-like grain (σ = 6 grey levels) and JPEG-encoding at quality 92, so the file has a
DSLR JPEG's size (several MB) and decode cost. The face fit runs on the template rig.
"""
from __future__ import annotations

import time

import numpy as np

from avatarbooth.cameras import Calibration, Camera, intrinsics, look_at

#: DESIGN "The station"
PHOTO_SIZE = (3456, 5184)
F_PX = 12790.0
C1_HEIGHT, C2_HEIGHT, DISTANCE, AIM_HEIGHT = 1.80, 1.55, 2.0, 1.65

BUDGETS = {"landmarks": (0.25, 3.54), "face_fit": (0.02, 2.38)}  # (our budget s, paper s)


def station_calibration(aim_height: float = AIM_HEIGHT) -> Calibration:
    """The reference station (DESIGN): c1 at 1.80 m, c2 at 1.55 m, 2.0 m from the mark, toed in
    toward ``aim_height``; 3456×5184 portrait, f = 12,790 px; a Kinect-v2-style depth camera."""
    cams = {}
    for name, h in (("c1", C1_HEIGHT), ("c2", C2_HEIGHT)):
        R, t = look_at(np.array([0.0, h, DISTANCE]), np.array([0.0, aim_height, 0.0]))
        cams[name] = Camera(PHOTO_SIZE, intrinsics(F_PX, PHOTO_SIZE), np.zeros(5), R, t, f"SIM-{name}")
    Rd, td = look_at(np.array([0.0, 1.0, 1.9]), np.array([0.0, 1.0, 0.0]))
    depth = Camera((512, 424), intrinsics(365.0, (512, 424)), np.zeros(5), Rd, td, "SIM-depth")
    return Calibration(cams, depth)


def astronaut_photos(quality: int = 92, grain: float = 6.0) -> tuple[bytes, bytes]:
    """Two 18 MP JPEGs (c1, c2) of the astronaut photo standing as a flat picture at the
    subject's head height, rendered into both station cameras (a consistent stereo pair)."""
    from avatarbooth.nodes.landmark_detector.synthetic import planar_face_photos

    return planar_face_photos(station_calibration(), quality=quality, grain=grain)


def _stats(xs: list[float], budget: float, paper: float) -> dict:
    a = np.array(xs)
    return {"p50_s": round(float(np.median(a)), 4), "mean_s": round(float(a.mean()), 4), "max_s": round(float(a.max()), 4),
            "min_s": round(float(a.min()), 4), "n": len(xs), "budget_s": budget, "paper_s": paper,
            "within_budget": bool(np.median(a) <= budget), "speedup_vs_paper": round(paper / float(np.median(a)), 1)}


#: the landmark stage's steps the bench reports (timings_ms keys; per photo, summed over both)
PARTS = ("decode_ms", "detect_ms", "predict_ms", "pupils_ms", "pupils_cpu_ms", "cpu_ms", "iris_runs", "decoded_mp",
         "geometry_ms", "landmarks_ms", "total_ms")


def parts_p50(parts: list[dict]) -> dict:
    """{step: p50 over the repeats} of the stage's timings (:data:`PARTS`; a per-photo step summed
    over both photos: CPU work, not wall time, when the photos run side by side)."""
    out = {}
    for key in PARTS:
        xs = [sum(p[key].values()) if isinstance(p.get(key), dict) else p[key] for p in parts if key in p]
        if xs:
            out[key] = round(float(np.median(xs)), 2)
    return out


def run_bench(repeats: int = 5, backend: str = "dlib") -> dict:
    """Time decode + landmarks of both photos (2 threads) and the face fit, warm, ``repeats`` times."""
    from concurrent.futures import ThreadPoolExecutor

    from avatarbooth.nodes.face_fitter.fit import fit_face_shape
    from avatarbooth.rig import load_rig
    from avatarbooth.nodes.landmark_detector.stereo import detect_stereo_landmarks
    from avatarbooth.nodes.landmark_detector.backends import get_backend

    cal = station_calibration()
    c1, c2 = astronaut_photos()
    t0 = time.perf_counter()
    get_backend(backend)
    load_s = time.perf_counter() - t0
    pool = ThreadPoolExecutor(2)
    detect_stereo_landmarks(c1, c2, cal, backend, pool=pool)  # warm-up
    lm_times, parts, idle = [], [], []
    r = None
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        r = detect_stereo_landmarks(c1, c2, cal, backend, pool=pool)
        lm_times.append(time.perf_counter() - t)
        cpu_all = time.process_time() - c
        parts.append({**r.timings_ms, "process_cpu_ms": round(1000 * cpu_all, 2)})
        # CPU-time estimate of the wall time on two idle cores (immune to other processes sharing
        # the machine): the slower photo's CPU time before its eyes plus the serial geometry step
        # (the eyes are tasks of either thread, beside the geometry), or half the process's CPU
        # time (OpenCV's own worker threads included), whichever is larger
        t = r.timings_ms
        photo = max(t["cpu_ms"][k] - t.get("pupils_cpu_ms", {}).get(k, 0.0) for k in t["cpu_ms"])
        idle.append(max((photo + t["geometry_ms"]) / 1000.0, cpu_all / 2))
    pool.shutdown()

    rig = load_rig()
    from avatarbooth.nodes.landmark_detector.synthetic import synthetic_landmarks

    rng = np.random.default_rng(0)
    fit_times, fit_cpu, iters = [], [], []
    for _ in range(max(repeats, 20)):
        q, _ = synthetic_landmarks(rig, rng, cal, noise_px=1.0)
        t, c = time.perf_counter(), time.thread_time()
        # as `process` runs it: with the backend's measured error model when stored (calibrated method)
        fit = fit_face_shape(q, rig, detector=backend)
        fit_times.append(time.perf_counter() - t)
        fit_cpu.append(time.thread_time() - c)
        iters.append(fit.iterations)
    try:
        import os

        load = os.getloadavg()[0]
    except OSError:
        load = None
    return {
        "photos": {"size": list(PHOTO_SIZE), "jpeg_bytes": [len(c1), len(c2)], "source": "skimage.data.astronaut() rendered as a plane into both cameras"},
        "backend": backend, "model_load_s": round(load_s, 3), "rig": "template rig",
        "stages": {"landmarks": _stats(lm_times, *BUDGETS["landmarks"]), "face_fit": _stats(fit_times, *BUDGETS["face_fit"])},
        "cpu_estimate_idle_2_cores": {"landmarks": _stats(idle, *BUDGETS["landmarks"]),
                                      "face_fit": _stats(fit_cpu, *BUDGETS["face_fit"])},
        "load_average_1min": load, "cpu_count": os.cpu_count(),
        "landmark_parts_ms_last": parts[-1] if parts else {},
        "landmark_parts_ms_p50": parts_p50(parts),
        "face_fit_iterations": {"mean": float(np.mean(iters)), "max": int(np.max(iters))},
        "face_fit_method": fit.method,
        "best_camera": r.best_camera if r else None,
    }
