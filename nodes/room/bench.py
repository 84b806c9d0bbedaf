"""`avatarbooth room --bench`: the room's speed, printed (never asserted).

- frame time (p50/p95, start-to-start of the page's animation frames) with 8 avatars in one
  headless Chromium (software WebGL, ?quality=low) on this machine;
- relay latency (p50/p95, a frame's send time to its arrival at another participant) with 4
  participants each sending 30 frames/s over loopback WebSockets to the real server;
- AvatarReady → standing: an avatar exported while the page is open, AvatarReady through the Room
  node (the room copy, lod.py, made when the page asks for it), until the page has drawn a frame with it in its place
  (and until it was listed, and set up), with the page's own timings of each load stage.
"""
from __future__ import annotations

import asyncio
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from . import protocol as P

DRIVER = Path(__file__).resolve().parent / "browser_drive.mjs"


def percentiles(xs) -> dict:
    """{p50, p95, n} of a list of numbers (ms), None when empty."""
    if not len(xs):
        return {"p50": None, "p95": None, "n": 0}
    a = np.asarray(xs, float)
    return {"p50": round(float(np.percentile(a, 50)), 2), "p95": round(float(np.percentile(a, 95)), 2), "n": int(a.size)}


def export_demo(out: Path, ids: list[str], seed: int = 0) -> list:
    """Real avatars (the rig, demo weights) into ``out``; returns the export results."""
    from avatarbooth.nodes.exporter.commands import _demo_inputs
    from avatarbooth.nodes.exporter.export import export_avatar_full, get_template
    from avatarbooth.rig import load_rig

    rig = load_rig()
    tpl = get_template(rig)
    res = []
    for i, cid in enumerate(ids):
        w, v, tex = _demo_inputs(rig, seed + i)
        res.append(export_avatar_full(rig, cid, w, v, 1.6 + 0.03 * i, 58.0 + 1.5 * i, tex, out, template=tpl,
                                      extras={"subject": f"Bench {i + 1}"}))
    return res


async def relay_latency(url: str, capture_ids: list[str], seconds: float = 5.0, hz: float = 30.0) -> list[float]:
    """Latencies (ms) of every frame relayed between len(capture_ids) participants at ``hz``."""
    from websockets.asyncio.client import connect

    ws_url = url.replace("http://", "ws://").split("?")[0].rstrip("/") + "/ws"
    lat: list[float] = []
    socks = [await connect(ws_url, max_size=None) for _ in capture_ids]
    try:
        for ws, cid in zip(socks, capture_ids):
            await ws.send(json.dumps({"type": "claim", "capture_id": cid}))
        t_end = time.time() + seconds

        async def sender(ws):
            seq = 0
            while time.time() < t_end:
                await ws.send(P.encode_frame(seq=seq, head=(0, 1.6, 0, 0, 0, 0, 1), visemes={"viseme_aa": 0.5}))
                seq += 1
                await asyncio.sleep(1.0 / hz)

        async def receiver(ws):
            while time.time() < t_end + 0.5:
                try:
                    msg = await asyncio.wait_for(ws.recv(), timeout=max(0.05, t_end + 0.5 - time.time()))
                except asyncio.TimeoutError:
                    break
                if isinstance(msg, bytes):
                    _, f = P.parse_relayed(msg)
                    lat.append(time.time() * 1e3 - f["sent_ms"])

        await asyncio.gather(*(sender(w) for w in socks), *(receiver(w) for w in socks))
    finally:
        for ws in socks:
            await ws.close()
    return lat


def run_bench(*, as_json: bool = False, seconds: float = 10.0, shots: Path = Path("out") / "room") -> int:
    """Run the three measurements on 8 demo avatars in a temporary folder; print them; a
    screenshot of the 8 goes to ``shots`` (default out/room/ under the current folder)."""
    from avatarbooth.messages import AvatarReady
    from avatarbooth.runtime.testing import InlineNode

    from .node import Room
    from .server import read_entries

    folder = Path(tempfile.mkdtemp(prefix="avb-room-bench-")) / "out"
    print(f"bench: exporting 8 demo avatars into {folder}", file=sys.stderr, flush=True)
    export_demo(folder, [f"bench-{i + 1}" for i in range(8)])
    node = InlineNode(Room, params={"out": str(folder), "port": 0})
    report: dict = {"avatars": len(read_entries(folder))}
    try:
        url = node.node.server.url
        ids = [e["capture_id"] for e in read_entries(folder)][:4]
        lat = asyncio.run(relay_latency(url, ids))
        report["relay_latency_ms"] = {**percentiles(lat), "participants": len(ids), "hz": 30}
        shots.mkdir(parents=True, exist_ok=True)
        shot = shots / "room_bench_8_avatars.png"
        report["screenshot"] = str(shot)
        proc = subprocess.Popen(["node", str(DRIVER), "frames", url, str(seconds), str(shot.resolve())], stdin=subprocess.PIPE,
                                stdout=subprocess.PIPE, text=True)
        frames = json.loads(proc.stdout.readline() or "{}")
        if frames.get("step") != "frames":
            print(f"bench: the browser run failed: {frames}", file=sys.stderr)
            proc.kill()
            return 1
        report["frame_ms"] = {**percentiles(frames["frame_ms"]), "load_all_ms": frames["load_ms"],
                              "loaded": frames["loaded"], "last_split_ms": frames.get("split")}
        json.loads(proc.stdout.readline())   # ready
        (res,) = export_demo(folder, ["bench-new"], seed=42)
        t = time.time()
        node.run({"AvatarReady": AvatarReady(files=res.files, ipd_mm=res.sidecar["ipd_mm"],
                                             height_m=res.sidecar["height_m"], subject="Bench new")},
                 capture_id="bench-new")
        proc.stdin.write(f"exported bench-new {t * 1e3:.0f}\n")
        proc.stdin.flush()
        new = json.loads(proc.stdout.readline() or "{}")
        report["avatar_ready_ms"] = {"listed": new.get("listed_ms"), "loaded": new.get("loaded_ms"),
                                     "standing": new.get("standing_ms"), "stages": new.get("timings")}
        proc.wait(30)
    finally:
        node.node.teardown()
    if as_json:
        print(json.dumps(report))
    else:
        f, r, a = report["frame_ms"], report["relay_latency_ms"], report["avatar_ready_ms"]
        print(f"frame time, {f['loaded']} avatars, headless Chromium (SwiftShader): p50 {f['p50']} ms, "
              f"p95 {f['p95']} ms over {f['n']} frames (all loaded in {f['load_all_ms']} ms)")
        print(f"relay latency, {r['participants']} participants at 30 Hz, loopback: p50 {r['p50']} ms, "
              f"p95 {r['p95']} ms over {r['n']} frames")
        print(f"screenshot: {report['screenshot']}; load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
        print(f"AvatarReady → listed on the page {a['listed']} ms, → set up {a['loaded']} ms, → standing (drawn) "
              f"{a['standing']} ms; the page's load stages (ms after its fetch began): {a['stages']}")
    return 0
