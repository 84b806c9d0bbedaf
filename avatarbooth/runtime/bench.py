"""Transport benchmark (``avatarbooth bench-transport``): what one hop of the station costs.

A real bus process and a real relay node process (StereoPair -> FaceTexture carrying the same
payload) on ipc:// sockets; this process is the producer (PUT, waits for ACK) and the sink (a
registered consumer group that DONEs each item). A large message thus crosses four socket hops:
producer -> bus -> relay -> bus -> sink, plus one strict decode and one encode in the relay.
Reported: end-to-end and per-hop latency of ``size_mb`` payloads sent one at a time, the raw
libzmq ipc one-way time for the same payload (the floor), and how many small acknowledged
messages per second one hop (producer -> bus -> sink) sustains; with ``journal`` the bus journals
every PUT (fsync before the ACK). Figures, never assertions.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from avatarbooth.messages import FaceTexture, StereoPair, Trigger, encode, make_envelope
from avatarbooth.runtime import Node

from . import protocol as P


class Relay(Node):
    """Bench-only node: forwards a StereoPair's c1 payload as a FaceTexture."""

    name = "relay"
    inputs = ["StereoPair"]
    outputs = ["FaceTexture"]

    def process(self, inputs, ctx):
        return FaceTexture(png=inputs["StereoPair"].c1_jpeg, camera="c1")


def _spawn(module, spec):
    r, w = os.pipe()
    spec = dict(spec, ready_fd=w, parent_pid=os.getpid())
    p = subprocess.Popen([sys.executable, "-m", module, json.dumps(spec)], pass_fds=(w,), stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL)
    os.close(w)
    import select

    ready, _, _ = select.select([r], [], [], 30)
    os.close(r)
    if not ready:
        p.kill()
        raise RuntimeError(f"{module} did not start")
    return p


def _recv(sock, what: str, timeout_ms: int = 10_000, copy: bool = True):
    """``sock.recv_multipart`` bounded by a timeout (a benchmark must not hang on a dead process)."""
    if not sock.poll(timeout_ms):
        raise TimeoutError(f"bench-transport: no {what} within {timeout_ms / 1e3:.0f} s; the bus or relay process died")
    return sock.recv_multipart(copy=copy)


def _raw_ipc_ms(endpoint_dir: Path, payload: bytes, n: int) -> float:
    import zmq

    ctx = zmq.Context.instance()
    a, b = ctx.socket(zmq.PAIR), ctx.socket(zmq.PAIR)
    for s in (a, b):
        s.setsockopt(zmq.LINGER, 0)
    ep = f"ipc://{endpoint_dir}/raw.sock"
    a.bind(ep)
    b.connect(ep)
    times = []
    for _ in range(n):
        t = time.perf_counter()
        a.send(payload, copy=False)
        _recv(b, "raw ipc message", copy=False)
        times.append((time.perf_counter() - t) * 1e3)
    a.close(0)
    b.close(0)
    return float(np.median(times))


def bench_transport(size_mb: float = 8.0, count: int = 30, small: int = 3000, journal: str | None = None) -> dict:
    """``journal``: a folder for the bus's journal (every PUT then waits for its record's fsync)."""
    import zmq

    run = Path(tempfile.mkdtemp(prefix="abbench-", dir="/tmp"))
    eps = P.ipc_endpoints(run)
    procs = []
    ctx = zmq.Context.instance()
    jspec = {"dir": tempfile.mkdtemp(prefix="abbench-journal-", dir=journal)} if journal else None
    try:
        procs.append(_spawn("avatarbooth.runtime.bus", {"endpoints": eps, "queue_bytes": 1 << 30, "heartbeat_s": 1.0,
                                                        "journal": jspec,
                                                        "groups": [{"name": "relay", "inputs": ["StereoPair"]},
                                                                   {"name": "sink", "inputs": ["FaceTexture", "Trigger"], "join": False}]}))
        procs.append(_spawn("avatarbooth.runtime.worker", {"node": "avatarbooth.runtime.bench:Relay", "name": "relay",
                                                           "endpoints": eps, "heartbeat_s": 1.0}))
        sink = ctx.socket(zmq.DEALER)
        sink.setsockopt(zmq.LINGER, 0)
        sink.setsockopt(zmq.IDENTITY, b"bench-sink")
        sink.connect(eps["work"])
        sink.send_multipart([P.HELLO, json.dumps({"node": "sink", "group": "sink", "inputs": ["FaceTexture", "Trigger"],
                                                  "join": False, "window": 64, "pid": os.getpid()}).encode()])
        if _recv(sink, "WELCOME from the bus")[0] != P.WELCOME:
            raise RuntimeError("bench-transport: the bus did not register the sink")
        hb = ctx.socket(zmq.DEALER)
        hb.setsockopt(zmq.LINGER, 0)
        hb.connect(eps["hb"])
        stop = threading.Event()

        def beat():
            while not stop.wait(0.5):
                hb.send_multipart([P.HB, b"bench-sink", b"{}"])
                if hb.poll(100):
                    hb.recv_multipart()

        threading.Thread(target=beat, daemon=True).start()
        prod = ctx.socket(zmq.DEALER)
        prod.setsockopt(zmq.LINGER, 0)
        prod.connect(eps["work"])

        def put(msg, cid, seq):
            prod.send_multipart([P.PUT, seq, b"", *encode(msg, make_envelope(msg, cid))], copy=False)
            while True:
                rep = _recv(prod, "ACK from the bus")
                if rep[0] == P.ACK:
                    return
                if rep[0] == P.NACK:
                    raise RuntimeError(rep[-1].decode())
                time.sleep(0.01)
                prod.send_multipart([P.PUT, seq, b"", *encode(msg, make_envelope(msg, cid))], copy=False)

        def take():
            while True:
                fr = _recv(sink, "relayed message", copy=False)
                if fr[0].bytes == P.WORK:
                    sink.send_multipart([P.DONE, fr[1].bytes])
                    return fr

        payload = np.random.default_rng(0).integers(0, 255, int(size_mb * 1e6), dtype=np.uint8).tobytes()
        e2e = []
        for i in range(count + 3):
            t = time.perf_counter()
            put(StereoPair(c1_jpeg=payload, c2_jpeg=b"", calibration={}), f"big-{i}", f"b{i}".encode())
            fr = take()
            dt = (time.perf_counter() - t) * 1e3
            assert any(len(f) == len(payload) for f in fr[2:])   # the relayed png frame (its image frame is empty)
            if i >= 3:
                e2e.append(dt)
        e2e = np.array(e2e)
        hop = e2e / 4.0

        # small messages: producer -> bus -> sink, acked, one in flight at the producer
        got = []

        def drain():
            while len(got) < small:
                if sink.poll(5000):
                    fr = sink.recv_multipart(copy=False)
                    if fr[0].bytes == P.WORK:
                        sink.send_multipart([P.DONE, fr[1].bytes])
                        got.append(1)
                else:
                    return

        th = threading.Thread(target=drain)
        t0 = time.perf_counter()
        th.start()
        msg = Trigger(subject="bench")
        for i in range(small):
            put(msg, f"s{i}", f"s{i}".encode())
        th.join(30)
        rate = len(got) / (time.perf_counter() - t0)
        raw = _raw_ipc_ms(run, payload, max(10, count))
        stop.set()
        for s in (sink, hb, prod):
            s.close(0)
        return {"size_mb": size_mb, "messages": count, "hops": 4,
                "e2e_ms_p50": float(np.median(e2e)), "e2e_ms_p95": float(np.percentile(e2e, 95)),
                "hop_ms_p50": float(np.median(hop)), "hop_ms_p95": float(np.percentile(hop, 95)),
                "raw_zmq_ms_p50": raw, "small_msgs_per_s": rate, "small_messages": len(got),
                "transport": "ipc://", "journal": bool(journal),
                "note": "e2e includes the relay node's strict decode + encode of the payload"}
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=3)
            except subprocess.TimeoutExpired:
                p.kill()
        for f in run.iterdir():
            f.unlink()
        run.rmdir()
        if jspec:
            import shutil

            shutil.rmtree(jspec["dir"], ignore_errors=True)
