"""``avatarbooth bench station --compare``: the naive and the purposeful decode in one run.

On a shared or loaded machine absolute times say little, so both paths run interleaved on the
same captures in the same process: for every capture and repeat the graph runs once with the
landmark detector's naive path (``decode: full``: the whole photo decoded first) and once with
decoding for the purpose (``decode: purpose``), in alternating order. Per stage and path we
report p50/p95 of the node's ``process`` call and the peak resident memory (RSS, psutil,
sampled every 5 ms) while that stage ran, and the ratio naive / purpose.

``--profile DIR`` records one pyinstrument profile per stage and path (DIR/<stage>-<path>.txt
and .html); pyinstrument samples the thread that calls the node, so while profiling the
landmark detector runs its two photos one after the other in that thread
(:class:`InlineExecutor`) instead of its two threads. ``--load`` starts a CPU hog pinned to one
core for the whole bench.
"""
from __future__ import annotations

import multiprocessing
import os
import tempfile
import threading
import time
from pathlib import Path


from .bench import percentile
from avatarbooth.runtime.profiling import top_costs

PATHS = ("full", "purpose")
LANDMARK_NODE = "landmark_detector"


def _hog(stop) -> None:
    """Busy loop on one core until ``stop`` is set (the ``--load`` CPU hog)."""
    try:
        os.sched_setaffinity(0, {0})
    except (AttributeError, OSError):
        pass
    x = 0
    while not stop.is_set():
        for _ in range(100000):
            x += 1


class CpuHog:
    """A process that keeps one core busy while the bench runs (``with CpuHog(): ...``)."""

    def __enter__(self):
        ctx = multiprocessing.get_context("spawn")
        self._stop = ctx.Event()
        self._proc = ctx.Process(target=_hog, args=(self._stop,), daemon=True, name="avatarbooth-cpu-hog")
        self._proc.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._proc.join(5)
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(5)


class RssSampler:
    """This process's RSS every ``period`` s in a thread: :meth:`peak` over a time span (MB)."""

    def __init__(self, period: float = 0.005):
        import psutil

        self._proc = psutil.Process()
        self.samples: list[tuple[float, int]] = []
        self._period = period
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True, name="rss-sampler")

    def _loop(self):
        while not self._stop.is_set():
            self.samples.append((time.time(), self._proc.memory_info().rss))
            time.sleep(self._period)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join(2)

    def peak(self, t0: float, t1: float) -> float | None:
        inside = [r for t, r in self.samples if t0 <= t <= t1]
        near = inside or [r for t, r in self.samples if t <= t1][-1:]
        return round(max(near) / 2**20, 1) if near else None


class InlineExecutor:
    """``submit`` runs the call at once in the calling thread (for profiling the landmark
    detector's photo work, which its thread pool hides from a one-thread profiler)."""

    def submit(self, fn, *args, **kwargs):
        from concurrent.futures import Future

        fut: Future = Future()
        try:
            fut.set_result(fn(*args, **kwargs))
        except BaseException as exc:   # delivered by result(), as a pool does
            fut.set_exception(exc)
        return fut

    def shutdown(self, wait: bool = True) -> None:
        pass


class StageProfiles:
    """One pyinstrument profiler per (node, path), started around each ``process`` call."""

    def __init__(self, out: Path):
        try:
            from pyinstrument import Profiler
        except ImportError:
            raise SystemExit("bench --profile needs pyinstrument: `pip install -e '.[test]'`") from None
        self._Profiler = Profiler
        self.out = Path(out)
        self.profilers: dict[tuple[str, str], object] = {}
        self.path = PATHS[0]

    def wrap(self, node) -> None:
        process = node.process

        def profiled(inputs, ctx):
            key = (node.name, self.path)
            prof = self.profilers.setdefault(key, self._Profiler(interval=0.001))
            prof.start()
            try:
                return process(inputs, ctx)
            finally:
                prof.stop()
        node.process = profiled

    def write(self) -> dict:
        """Write DIR/<node>-<path>.txt/.html; -> {node-path: top three frames by own time}."""
        self.out.mkdir(parents=True, exist_ok=True)
        tops = {}
        for (name, path), prof in self.profilers.items():
            stem = self.out / f"{name}-{path}"
            stem.with_suffix(".txt").write_text(prof.output_text(unicode=False, color=False))
            stem.with_suffix(".html").write_text(prof.output_html())
            tops[f"{name}-{path}"] = top_costs(prof.last_session)
        return tops


def compare_paths(recordings, repeats: int = 3, warmup: int = 1, limit: int | None = None,
                  profile: str | Path | None = None, progress=None) -> dict:
    """Both decode paths interleaved on the same captures: per stage p50/p95 ms and peak RSS MB."""
    from avatarbooth.recording import list_captures

    from .inprocess import Pipeline

    folders = list_captures(recordings)[:limit or None]
    if not folders:
        raise FileNotFoundError(f"{recordings}: no capture folders; make some with `avatarbooth synth --out DIR --count 5`")
    ms: dict[str, dict[str, list[float]]] = {p: {} for p in PATHS}
    rss: dict[str, dict[str, list[float]]] = {p: {} for p in PATHS}
    processing: dict[str, list[float]] = {p: [] for p in PATHS}
    landmark_parts: dict[str, dict[str, list[float]]] = {p: {} for p in PATHS}
    profiles = StageProfiles(Path(profile)) if profile else None
    with tempfile.TemporaryDirectory(prefix="avatarbooth-compare-") as tmp, \
            Pipeline(Path(tmp) / "out") as pipeline, RssSampler() as sampler:
        landmarks = pipeline.graph.nodes[LANDMARK_NODE]
        for i in range(warmup):
            for path in PATHS:
                landmarks.decode = path
                pipeline.run(folders[i % len(folders)], capture_id=f"warmup{i}-{path}")
        if profiles:
            for node in pipeline.graph.nodes.values():
                profiles.wrap(node)
            landmarks.pool, pool = InlineExecutor(), landmarks.pool
            pool.shutdown(wait=False)
        k = 0
        for r in range(repeats):
            for folder in folders:
                order = PATHS if k % 2 == 0 else PATHS[::-1]
                k += 1
                for path in order:
                    landmarks.decode = path
                    if profiles:
                        profiles.path = path
                    res = pipeline.run(folder, capture_id=f"{folder.name}-{r}-{path}")
                    for name, t0, t_ms in res.trace:
                        stage = pipeline.stage_of_node.get(name, name)
                        ms[path].setdefault(stage, []).append(t_ms)
                        peak = sampler.peak(t0, t0 + t_ms / 1e3)
                        if peak is not None:
                            rss[path].setdefault(stage, []).append(peak)
                    if res.status == "exported":
                        processing[path].append(res.timings_ms["processing"])
                    lm = res.messages.get("landmarks")
                    for key, v in ((lm.timings_ms or {}).items() if lm is not None else ()):
                        if isinstance(v, dict):
                            landmark_parts[path].setdefault(key, []).append(float(sum(v.values())))
                    if progress:
                        progress(path, res)
        peak_all = round(max(r for _, r in sampler.samples) / 2**20, 1) if sampler.samples else None
    stages = {}
    for stage in ms[PATHS[0]]:
        row = {}
        for path in PATHS:
            v = ms[path].get(stage, [])
            row[path] = {"p50_ms": percentile(v, 50), "p95_ms": percentile(v, 95), "n": len(v),
                         "peak_rss_mb": max(rss[path].get(stage, []), default=None)}
        a, b = row["full"]["p50_ms"], row["purpose"]["p50_ms"]
        row["ratio_p50"] = round(a / b, 2) if a and b else None
        a, b = row["full"]["p95_ms"], row["purpose"]["p95_ms"]
        row["ratio_p95"] = round(a / b, 2) if a and b else None
        stages[stage] = row
    doc = {
        "captures": len(folders), "repeats": repeats, "stages": stages,
        "processing_ms": {p: {"p50": percentile(v, 50), "p95": percentile(v, 95), "n": len(v)}
                          for p, v in processing.items()},
        "landmarks_parts_ms_both_photos": {p: {k: percentile(v, 50) for k, v in parts.items()}
                                           for p, parts in landmark_parts.items()},
        "peak_rss_mb_process": peak_all,
    }
    if profiles:
        doc["profiles"] = {"dir": str(profiles.out), "top_costs": profiles.write()}
    return doc


def print_compare(doc: dict) -> None:
    from avatarbooth import jpeg

    print(f"JPEG decode: {jpeg.BACKEND}")
    print(f"naive (decode: full) vs purpose, interleaved on the same {doc['captures']} captures × {doc['repeats']} "
          "(ratio = naive / purpose; > 1 is faster)")
    print(f"{'stage':14s} {'naive p50':>10s} {'p95':>8s} {'RSS MB':>7s} | {'purpose p50':>11s} {'p95':>8s} "
          f"{'RSS MB':>7s} | {'ratio p50':>9s} {'p95':>6s}")

    def f(x):
        return "-" if x is None else f"{x:.0f}" if x >= 10 else f"{x:.1f}"
    for stage, row in doc["stages"].items():
        a, b = row["full"], row["purpose"]
        print(f"{stage:14s} {f(a['p50_ms']):>10s} {f(a['p95_ms']):>8s} {f(a['peak_rss_mb']):>7s} | "
              f"{f(b['p50_ms']):>11s} {f(b['p95_ms']):>8s} {f(b['peak_rss_mb']):>7s} | "
              f"{f(row['ratio_p50']):>9s} {f(row['ratio_p95']):>6s}")
    p = doc["processing_ms"]
    print(f"processing p50/p95 ms: naive {p['full']['p50']}/{p['full']['p95']}, "
          f"purpose {p['purpose']['p50']}/{p['purpose']['p95']}; peak RSS of the process {doc['peak_rss_mb_process']} MB")
    for path, parts in doc["landmarks_parts_ms_both_photos"].items():
        print(f"  landmarks {path}: " + ", ".join(f"{k} {v}" for k, v in parts.items()))
    for key, top in (doc.get("profiles") or {}).get("top_costs", {}).items():
        print(f"  profile {key}: " + "; ".join(f"{t['function']} {t['self_ms']} ms" for t in top))
