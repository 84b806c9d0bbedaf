"""Journal benchmark (``avatarbooth bench journal``): what durability costs and how fast a crash heals.

1. Cost per PUT: a real bus process with its journal in ``folder`` (put it on the disk of the
   station's output folder: ``--dir OUT``) and one without; this process PUTs small and
   photo-sized messages one at a time and times each until its ACK. The difference is the
   journal's write + fsync per acknowledged message; the bus's own mean fsync time is reported too.
2. Replay: ``captures`` captures in flight — each with its Trigger, StereoPair (two
   ``photo_mb`` JPEG blobs), DepthFrame (512x424 depth + background), FaceLandmarks (with a
   face crop) and CaptureStatus records, the stages before the fits DONE — are journalled by a
   bus of the replay station's groups, which then stops without compacting (a crash); a new bus
   replays the folder. Reported: the read + CRC + parse time, the whole restore (rebuilding
   queues and joins), the records and bytes replayed. Figures, never assertions.
"""
from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from avatarbooth.messages import (CaptureStatus, DepthFrame, FaceLandmarks, StereoPair, Trigger, decode_envelope, encode,
                                  make_envelope)

from . import protocol as P


def station_groups(launch: str = "replay") -> list[dict]:
    """The bus groups of a shipped launch file (what the launcher declares)."""
    from avatarbooth.launch.launchfile import load_launch
    from avatarbooth.launch.launcher import Launcher

    launcher = Launcher(load_launch(launch), quiet=True)
    return launcher._groups(launcher._classes())


def _put_latency_ms(eps: dict, msg, n: int) -> list[float]:
    import zmq

    from .bench import _recv

    prod = zmq.Context.instance().socket(zmq.DEALER)
    prod.setsockopt(zmq.LINGER, 0)
    prod.connect(eps["work"])
    times = []
    try:
        for i in range(n):
            frames = encode(msg, make_envelope(msg, f"bench-{i}", run_id=f"bench-{i}.1"))
            t = time.perf_counter()
            prod.send_multipart([P.PUT, f"x:{i}".encode(), b"", *frames], copy=False)
            rep = _recv(prod, "ACK from the bus")
            if rep[0] != P.ACK:
                raise RuntimeError(f"bench-journal: the bus answered {rep[0]!r} {rep[-1][:200]!r}")
            times.append((time.perf_counter() - t) * 1e3)
    finally:
        prod.close(0)
    return times


def put_cost(folder: Path, small: int = 300, large: int = 20, photo_mb: float = 2.0) -> dict:
    """PUT -> ACK latency with and without a journal (a real bus process each)."""
    from .bench import _spawn
    from .client import StationClient

    photo = np.random.default_rng(1).integers(0, 255, int(photo_mb * 1e6), dtype=np.uint8).tobytes()
    out = {}
    for label, journal in (("no_journal", None), ("journal", {"dir": str(folder / "put-journal")})):
        run = Path(tempfile.mkdtemp(prefix="abjb-", dir="/tmp"))
        eps = P.ipc_endpoints(run)
        # a consumer group that never takes work: messages are stored and held, as in a busy station
        proc = _spawn("avatarbooth.runtime.bus", {"endpoints": eps, "queue_bytes": 4 << 30, "journal": journal,
                                                  "groups": [{"name": "held", "inputs": ["StereoPair", "Trigger"]}]})
        try:
            s = _put_latency_ms(eps, Trigger(subject="bench"), small)
            big = _put_latency_ms(eps, StereoPair(c1_jpeg=photo, c2_jpeg=b"", calibration={}), large)
            stats = StationClient(eps).request("ctl", {"cmd": "stats"})
            out[label] = {"small_ack_ms_p50": float(np.median(s)), "small_ack_ms_mean": float(np.mean(s)),
                          "photo_ack_ms_p50": float(np.median(big)), "photo_ack_ms_mean": float(np.mean(big)),
                          "bus_fsync_ms_mean": (stats.get("journal") or {}).get("fsync_ms_mean")}
        finally:
            proc.terminate()
            proc.wait(timeout=5)
            shutil.rmtree(run, ignore_errors=True)
    out["fsync_cost_per_put_ms"] = {
        "small": out["journal"]["small_ack_ms_mean"] - out["no_journal"]["small_ack_ms_mean"],
        "photo": out["journal"]["photo_ack_ms_mean"] - out["no_journal"]["photo_ack_ms_mean"]}
    return out


def in_flight_messages(i: int, photo_mb: float, rng) -> list:
    """The messages a capture holds in the bus between its landmarks and its fits (what a crash strands)."""
    photo = rng.integers(0, 255, int(photo_mb * 1e6), dtype=np.uint8).tobytes()
    depth = rng.integers(500, 4000, (424, 512), dtype=np.uint16)
    lm = FaceLandmarks(points_2d=np.zeros((2, 68, 2), np.float32), landmarks_3d=np.zeros((68, 3)),
                       reprojection_px=np.zeros(68, np.float32), best_camera="c1", qa=[],
                       crop=rng.integers(0, 255, (400, 400, 3), dtype=np.uint8), crop_offset=[0, 0],
                       crop_points=np.zeros((68, 2)), calibration={})
    return [Trigger(subject=f"s{i}"), StereoPair(c1_jpeg=photo, c2_jpeg=photo[::-1], calibration={}),
            DepthFrame(depth=depth, background=depth.copy(), depth_camera={}), CaptureStatus(state="captured"), lm,
            CaptureStatus(state="processing")]


def replay_time(folder: Path, captures: int = 50, photo_mb: float = 2.0, groups: list | None = None) -> dict:
    """Journal ``captures`` in-flight captures with one bus, "crash" it, time a new bus's replay."""
    from .bus import Bus
    from .durable import Stored

    groups = groups if groups is not None else station_groups()
    jdir = folder / "replay-journal"
    rng = np.random.default_rng(0)
    run = Path(tempfile.mkdtemp(prefix="abjr-", dir="/tmp"))
    try:
        bus = Bus(P.ipc_endpoints(run), groups=groups, journal={"dir": str(jdir)})
        for i in range(captures):
            cid, run_id = f"cap{i:03d}", f"cap{i:03d}.1.bench"
            for k, msg in enumerate(in_flight_messages(i, photo_mb, rng)):
                frames = encode(msg, make_envelope(msg, cid, producer="bench", run_id=run_id))
                bus.store(Stored(decode_envelope(frames[0]), frames, sum(len(memoryview(f).cast("B")) for f in frames)),
                          f"bench:{cid}:{k}")
            # the devices and the landmark stage finished their items (DONE), the fits have not
            for g in bus.groups.values():
                if g.name in ("dslr_trigger", "depth_grabber", "landmark_detector", "coordinator"):
                    while g.queue:
                        bus.finished(g.queue.popleft())
            bus.commit()
        written = bus.journal.stats["records"]
        disk = bus.journal.disk_bytes()
        for s in (bus.work, bus.hb, bus.ctl, bus.pub):
            s.close(0)
        bus.journal.wait_sync()
        os.close(bus.journal.fd)            # a crash: no close(), no compaction
        bus.journal.fd = None
        del bus
        t0 = time.perf_counter()
        bus2 = Bus(P.ipc_endpoints(run), groups=groups, journal={"dir": str(jdir)})
        restore_s = time.perf_counter() - t0
        st = bus2.journal.stats
        queued = {g.name: len(g.queue) for g in bus2.groups.values() if g.queue}
        pending = {g.name: len(g.pending) for g in bus2.groups.values() if g.pending}
        res = {"captures_in_flight": captures, "records": written, "journal_mb": disk / 1e6,
               "replay_read_crc_s": st["replay_s"], "restore_s": restore_s, "runs_restored": len(bus2.runs),
               "queued": queued, "pending_joins": pending}
        bus2.close()
        return res
    finally:
        shutil.rmtree(run, ignore_errors=True)


def bench_journal(folder: str | os.PathLike | None = None, captures: int = 50, photo_mb: float = 2.0,
                  small: int = 300, large: int = 20) -> dict:
    base = Path(tempfile.mkdtemp(prefix="avatarbooth-bench-journal-", dir=folder))
    try:
        fs = os.statvfs(base)
        return {"folder": str(base), "fs_free_gb": round(fs.f_bavail * fs.f_frsize / 1e9, 1),
                "put": put_cost(base, small, large, photo_mb), "replay": replay_time(base, captures, photo_mb)}
    finally:
        shutil.rmtree(base, ignore_errors=True)


def print_report(rep: dict) -> None:
    p, r = rep["put"], rep["replay"]
    print(f"journal folder: {rep['folder']} ({rep['fs_free_gb']} GB free)")
    print(f"PUT -> ACK  small message: {p['no_journal']['small_ack_ms_mean']:.2f} ms without journal, "
          f"{p['journal']['small_ack_ms_mean']:.2f} ms with (fsync cost per put {p['fsync_cost_per_put_ms']['small']:.2f} ms)")
    print(f"PUT -> ACK  photo message: {p['no_journal']['photo_ack_ms_mean']:.2f} ms without journal, "
          f"{p['journal']['photo_ack_ms_mean']:.2f} ms with (cost per put {p['fsync_cost_per_put_ms']['photo']:.2f} ms); "
          f"bus fsync mean {p['journal']['bus_fsync_ms_mean']} ms")
    print(f"replay of {r['captures_in_flight']} captures in flight ({r['records']} records, {r['journal_mb']:.0f} MB): "
          f"read+CRC {r['replay_read_crc_s'] * 1e3:.0f} ms, whole restore {r['restore_s'] * 1e3:.0f} ms; "
          f"{r['runs_restored']} runs, queued {json.dumps(r['queued'])}, joins waiting {json.dumps(r['pending_joins'])}")
