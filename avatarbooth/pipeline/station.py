"""``avatarbooth bench station``, through the station: latency and throughput of ``launch/replay.yaml``.

The launched station (one process per node, the bus between them) replays capture folders:
first one capture at a time (latency: requested -> exported, DESIGN.md Budgets), then a backlog
kept ``backlog`` deep for ``seconds`` (sustained throughput), once per landmark replica count.
"""
from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

from .bench import percentile
from avatarbooth.runtime.breakdown import breakdown_summary
from avatarbooth.runtime.profiling import ENV as PROFILE_ENV, read_tops
from .inprocess import LAUNCH
from avatarbooth.progress import track


def _launch_station(recordings_dir: Path, landmark_replicas: int, work: Path):
    """A replay station (launch/replay.yaml) with ``landmark_replicas`` landmark detectors, its
    store and output under ``work``; returns the launcher's Station (not started)."""
    from avatarbooth.launch.launchfile import load_launch

    station = load_launch(LAUNCH, out=str(work / "out"), store=str(work / "store"), run_dir=str(work / "run"))
    for node in station.nodes:
        if node.name == "landmark_detector":
            node.replicas = int(landmark_replicas)
    return station


class _Driver:
    """The ``until`` callback of ``run_station``: latency one capture at a time, then a backlog
    replayed under new capture ids for ``seconds`` (kept ``backlog`` deep), then the drain."""

    def __init__(self, station, folders, latency_count: int, seconds: float, backlog: int, drain_s: float,
                 in_flight=()):
        self.station, self.folders = station, folders
        self.latency_count, self.seconds, self.backlog, self.drain_s = latency_count, seconds, backlog, drain_s
        #: burst sizes: after the latency phase, each many captures requested at once (the preview
        #: of each, with that many subjects in flight), one burst finished before the next
        self.in_flight = list(in_flight)
        self.bursts: dict[int, list[dict]] = {}
        self.burst: tuple[int, list[str], float] | None = None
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
                        self.phase, self.t0 = ("bursts" if self.in_flight else "throughput"), now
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
            if self.phase == "bursts":
                if self.burst is None:
                    n = self.in_flight.pop(0)
                    self.burst = (n, [self.submit(f"b{n}-") for _ in range(n)], now)
                    return None
                n, ids, t_b = self.burst
                rows = self.rows(ids)
                if len(rows) == len(ids) and all(r["state"] in ("exported", "failed") for r in rows):
                    self.bursts[n] = rows
                    self.burst = None
                    if not self.in_flight:
                        self.phase, self.t0 = "throughput", now
                elif now - t_b > self.station.capture_deadline_s + 30:
                    self.error = f"a burst of {n} captures not terminal after {now - t_b:.0f} s"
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


class StationRss:
    """Peak memory of the whole station: every process under this one (the launcher's nodes and
    the bus), sampled in a thread while ``with`` runs (MB). ``peak_mb``: the processes' RSS summed
    every ``period`` s (each counts the shared libraries it maps, so this overstates);
    ``peak_pss_mb``: their proportional set sizes summed (shared pages split between the processes
    that map them: the machine's memory the station takes) every ``pss_every`` samples;
    ``per_node_mb``: each node's own peak RSS."""

    def __init__(self, period: float = 0.05, pss_every: int = 10):
        import threading

        self.period, self.pss_every = period, pss_every
        self.peak_mb: float | None = None
        self.peak_pss_mb: float | None = None
        self.per_node_mb: dict[str, float] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True, name="station-rss")

    @staticmethod
    def _node_name(proc) -> str:
        import json

        try:
            cmd = proc.cmdline()
            spec = json.loads(cmd[-1]) if cmd and cmd[-1].startswith("{") else {}
            name = spec.get("name") or ("bus" if any(c.endswith("runtime.bus") for c in cmd) else "")
            return f"{name}#{spec['replica']}" if name and "replica" in spec else (name or proc.name())
        except Exception:  # noqa: BLE001 - a process that ended or is not ours: name it plainly
            return "?"

    def _loop(self):
        import psutil

        me = psutil.Process()
        names: dict[int, str] = {}
        k = 0
        while not self._stop.is_set():
            total = pss = 0
            with_pss = k % self.pss_every == 0
            k += 1
            for p in me.children(recursive=True):
                try:
                    rss = p.memory_info().rss
                    if with_pss:
                        pss += p.memory_full_info().pss
                except (psutil.NoSuchProcess, psutil.AccessDenied, AttributeError):
                    continue
                total += rss
                name = names.setdefault(p.pid, self._node_name(p))
                self.per_node_mb[name] = max(self.per_node_mb.get(name, 0.0), round(rss / 2**20, 1))
            if total:
                self.peak_mb = max(self.peak_mb or 0.0, round(total / 2**20, 1))
            if pss:
                self.peak_pss_mb = max(self.peak_pss_mb or 0.0, round(pss / 2**20, 1))
            self._stop.wait(self.period)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join(5)


def _latency_summary(rows: list[dict], skip_first: bool = True) -> dict:
    ms = [1000.0 * (r["finished_at"] - r["requested_at"]) for r in rows
          if r.get("finished_at") and r["state"] == "exported"]
    if skip_first and len(ms) > 1:
        ms = ms[1:]  # the first capture warms caches in every node
    return {"p50": percentile(ms, 50), "p95": percentile(ms, 95), "n": len(ms),
            "failed": sum(r["state"] == "failed" for r in rows)}


def _preview_summary(rows: list[dict], skip_first: bool = False) -> dict:
    """Landmarks preview latency (ms): both photos published (the dslr_trigger node done) -> the
    landmark detector done (it writes the preview before publishing FaceLandmarks), from each
    exported capture's trace."""
    ms = []
    for r in rows:
        ends = {}
        for stage, _replica, started, dur, *_bus_times in r.get("trace") or []:
            if stage in ("dslr_trigger", "landmark_detector"):
                ends[stage] = max(ends.get(stage, 0.0), started + dur / 1000.0)
        if len(ends) == 2:
            ms.append(1000.0 * (ends["landmark_detector"] - ends["dslr_trigger"]))
    if skip_first and len(ms) > 1:
        ms = ms[1:]
    return {"p50": percentile(ms, 50), "p95": percentile(ms, 95), "n": len(ms)}


def measure_station(recordings: str | Path, landmark_replicas: int, seconds: float = 60.0, latency_count: int = 6,
                    backlog: int = 16, drain_s: float = 180.0, in_flight=(), profile: str | Path | None = None) -> dict:
    """Latency (one capture at a time), the preview and latency with each of ``in_flight``
    captures requested at once, and sustained throughput (a backlog for ``seconds``) through
    ``launch/replay.yaml`` with ``landmark_replicas`` landmark detectors (DESIGN Budgets).

    ``profile``: a folder for one pyinstrument profile per node replica and the bus (their top
    three costs under "profiles").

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
        driver = _Driver(station, folders, latency_count, seconds, backlog, drain_s, in_flight)
        load_start = os.getloadavg()[0]
        prof_dir = Path(profile) / f"station-{landmark_replicas}-replicas" if profile else None
        if prof_dir is not None:      # every process the launcher starts inherits it
            os.environ[PROFILE_ENV] = str(prof_dir.resolve())
        try:
            with StationRss() as rss:
                # profile mode: each process writes its profile as it stops, which takes a while
                code = run_station(station, until=driver, quiet=True, stop_grace_s=60.0 if prof_dir else 3.0)
        finally:
            os.environ.pop(PROFILE_ENV, None)
        # the station is stopped now; the catalogue outlives it: read the backlog's rows from the store
        from avatarbooth.store import CaptureStore

        store = CaptureStore(station.store)
        try:
            tp_rows = [store.catalogue.get(cid) for cid in driver.submitted]
        finally:
            store.close()
    load_end = os.getloadavg()[0]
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
        "load_avg_1min": {"start": round(load_start, 2), "end": round(load_end, 2)},
        "latency_ms": _latency_summary(driver.latency),
        "breakdown": {"one_in_flight": breakdown_summary(driver.latency[1:]),
                      f"backlog_{backlog}": breakdown_summary(tp_rows)},
        "preview_ms": {"one_in_flight": _preview_summary(driver.latency, skip_first=True),
                       f"backlog_{backlog}": _preview_summary(tp_rows)},
        "in_flight": {str(n): {"preview_ms": _preview_summary(rows), "latency_ms": _latency_summary(rows, skip_first=False),
                               "breakdown": breakdown_summary(rows)} for n, rows in driver.bursts.items()},
        "profiles": {"dir": str(prof_dir), "processes": read_tops(prof_dir)} if prof_dir else None,
        "per_min": per_min, "window_s": round(window, 1) if window else None,
        "peak_rss_mb_station": rss.peak_mb, "peak_pss_mb_station": rss.peak_pss_mb,
        "peak_rss_mb_per_node": rss.per_node_mb,
        "submitted": len(driver.submitted), "exported": len(done),
        "failed": sum(r["state"] == "failed" for r in tp_rows),
        "lost": len(driver.submitted) - sum(r["state"] in ("exported", "failed") for r in tp_rows),
        "failures": sorted({f"{r['stage']}: {r['reason']}" for r in tp_rows if r["state"] == "failed"})[:5],
    }


def bench_station(recordings: str | Path, seconds: float, replicas=(1, 2), latency_count: int = 6,
                  backlog: int = 16, in_flight=(), profile: str | Path | None = None) -> dict:
    """Latency and throughput through the launched station (``launch/replay.yaml``), one launch
    per landmark replica count. Returns what was measured and, under "not_measured", what could
    not be and why."""
    out: dict = {"not_measured": [], "runs": {}}
    for r in track(replicas, "bench station (replicas)"):
        try:
            res = measure_station(recordings, r, seconds, latency_count, backlog=backlog, in_flight=in_flight,
                                  profile=profile)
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
