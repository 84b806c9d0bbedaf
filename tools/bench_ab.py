#!/usr/bin/env python3
"""Two checkouts of avatarbooth on the same captures, capture by capture in alternation.

On a shared or loaded machine two benches run one after the other measure the machine's load
as much as the code. This script keeps one warm in-process pipeline (``avatarbooth process``'s
graph: the replay launch file's nodes, sequentially in one process) per checkout and hands them
the same capture folders alternately (A B, B A, ...), so both see the same load. Per node it
prints the p50/p95 wall time of ``process`` and the p50 CPU time of that call (the process's
CPU, the landmark detector's photo threads included: the figure least moved by other load),
the ratio A/B, and the landmark stage's parts.

    python tools/bench_ab.py --a ../main --b . CAPTURES [--rounds 3] [--json OUT]

With ``--station`` it compares the launched station instead (``launch/replay.yaml``, one process
per node, the bus between them): per round, each checkout launches its station in turn (A B,
then B A, ...) for a latency run (one capture at a time), a burst of ``--burst`` captures
requested at once and a short backlog; printed per checkout: capture-to-avatar p50/p95, the
landmarks preview p50/p95 (one in flight and in the burst), throughput and the load average.

    python tools/bench_ab.py --station --a ../main --b . CAPTURES [--rounds 3] [--seconds 20] [--replicas 2]

Each checkout needs its own ``.venv`` (``bash tools/setup.sh``). Timings are printed, never
asserted.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def worker() -> None:
    """Serve capture folders read from stdin through this checkout's pipeline; a JSON line each."""
    from avatarbooth.pipeline.inprocess import Pipeline

    with tempfile.TemporaryDirectory(prefix="avatarbooth-ab-") as tmp, Pipeline(Path(tmp) / "out") as pipeline:
        cpu: dict[str, float] = {}
        for node in pipeline.graph.nodes.values():
            def timed(inputs, ctx, _process=node.process, _name=node.name):
                c = time.process_time()
                try:
                    return _process(inputs, ctx)
                finally:
                    cpu[_name] = cpu.get(_name, 0.0) + 1000 * (time.process_time() - c)
            node.process = timed
        print(json.dumps({"ready": True}), flush=True)
        for k, line in enumerate(sys.stdin):
            folder = line.strip()
            cpu.clear()
            c0 = time.process_time()
            res = pipeline.run(folder, capture_id=f"ab{k}-{Path(folder).name}")
            wall: dict[str, float] = {}
            for name, _, ms in res.trace:
                wall[name] = wall.get(name, 0.0) + ms
            lm = res.messages.get("landmarks")
            parts = {p: sum(v.values()) for p, v in ((lm.timings_ms or {}).items() if lm is not None else ())
                     if isinstance(v, dict)}
            print(json.dumps({"status": res.status, "processing_ms": res.timings_ms.get("processing"),
                              "node_ms": wall, "node_cpu_ms": dict(cpu), "cpu_ms": 1000 * (time.process_time() - c0),
                              "landmark_parts_ms": parts, "load": os.getloadavg()[0]}), flush=True)


STATION_RUN = """
import json, sys
from avatarbooth.pipeline import station as S
caps, seconds, burst, latency, replicas = sys.argv[1], float(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5])
kw = {"in_flight": (burst,)} if "in_flight" in S.measure_station.__code__.co_varnames else {}
res = S.measure_station(caps, replicas, seconds=seconds, latency_count=latency, backlog=burst, drain_s=300, **kw)
if not kw:   # an older checkout: its backlog rows are the burst's stand-in
    res["in_flight"] = {}
print("RESULT " + json.dumps(res, default=str))
"""


def station_main(args, trees) -> int:
    """``--station``: the launched stations of both checkouts, alternately (see the docstring)."""
    import os

    runs: dict[str, list] = {k: [] for k in trees}
    for n in range(args.rounds):
        for key in (("A", "B") if n % 2 == 0 else ("B", "A")):
            load0 = os.getloadavg()[0]
            proc = subprocess.run([str(trees[key] / ".venv" / "bin" / "python"), "-c", STATION_RUN, args.captures,
                                   str(args.seconds), str(args.burst), str(args.latency), str(args.replicas)],
                                  cwd=trees[key], capture_output=True, text=True, timeout=1800)
            line = [x for x in proc.stdout.splitlines() if x.startswith("RESULT ")]
            if proc.returncode or not line:
                print(f"bench_ab: the station of {trees[key]} failed:\n{proc.stderr[-2000:]}", file=sys.stderr)
                return 1
            res = json.loads(line[-1][len("RESULT "):])
            res["load"] = [round(load0, 1), round(os.getloadavg()[0], 1)]
            runs[key].append(res)
            lat, pv = res["latency_ms"], res["preview_ms"]["one_in_flight"]
            burst = (res.get("in_flight") or {}).get(str(args.burst)) or {}
            print(f"round {n + 1} {key}: latency p50 {lat['p50']} p95 {lat['p95']} ms, preview p50 {pv['p50']} ms, "
                  f"burst of {args.burst} preview p50 {(burst.get('preview_ms') or {}).get('p50')} p95 "
                  f"{(burst.get('preview_ms') or {}).get('p95')} ms, {res['per_min']}/min, load {res['load']}", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps({"trees": {k: str(v) for k, v in trees.items()}, "runs": runs}, default=str))
    print(f"A = {trees['A']}, B = {trees['B']}: {args.rounds} station launches each, alternating, "
          f"{args.replicas} landmark replica(s)")
    for key, rs in runs.items():
        def med(get):
            vals = [v for v in (get(r) for r in rs) if v is not None]
            return percentile(vals, 50)
        print(f"  {key}: median over launches: latency p50 {med(lambda r: r['latency_ms']['p50'])} "
              f"p95 {med(lambda r: r['latency_ms']['p95'])} ms; preview one in flight p50 "
              f"{med(lambda r: r['preview_ms']['one_in_flight']['p50'])} ms, burst of {args.burst} p50 "
              f"{med(lambda r: ((r.get('in_flight') or {}).get(str(args.burst)) or {}).get('preview_ms', {}).get('p50'))} "
              f"ms; throughput {med(lambda r: r['per_min'])}/min; peak PSS {med(lambda r: r['peak_pss_mb_station'])} MB; "
              f"load {min(x for r in rs for x in r['load'])}-{max(x for r in rs for x in r['load'])}")
    return 0


def percentile(values, q):
    import numpy as np

    return round(float(np.percentile(values, q)), 1) if values else None


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("captures", help="a folder of capture folders (e.g. `avatarbooth synth --same-station`)")
    ap.add_argument("--a", required=True, help="checkout A (e.g. main), with its .venv")
    ap.add_argument("--b", required=True, help="checkout B (e.g. a branch), with its .venv")
    ap.add_argument("--rounds", type=int, default=3, help="passes over the captures (default 3)")
    ap.add_argument("--json", default=None, help="also write every run's figures here")
    ap.add_argument("--station", action="store_true", help="compare the launched stations, not the in-process pipelines")
    ap.add_argument("--seconds", type=float, default=20.0, help="--station: the backlog's window per launch (default 20)")
    ap.add_argument("--burst", type=int, default=8, help="--station: captures requested at once (default 8)")
    ap.add_argument("--latency", type=int, default=6, help="--station: captures one at a time per launch (default 6)")
    ap.add_argument("--replicas", type=int, default=1, help="--station: landmark detector replicas (default 1)")
    args = ap.parse_args()
    caps = sorted(str(p.resolve()) for p in Path(args.captures).iterdir() if (p / "capture.json").is_file())
    if not caps:
        print(f"bench_ab: {args.captures} holds no capture folders; make some with `avatarbooth synth`", file=sys.stderr)
        return 2
    trees = {"A": Path(args.a).resolve(), "B": Path(args.b).resolve()}
    if args.station:
        return station_main(args, trees)
    procs = {}
    for key, tree in trees.items():
        py = tree / ".venv" / "bin" / "python"
        if not py.is_file():
            print(f"bench_ab: {py} is missing; run `bash tools/setup.sh` in {tree}", file=sys.stderr)
            return 2
        procs[key] = subprocess.Popen([str(py), str(Path(__file__).resolve()), "--worker"], cwd=tree, text=True,
                                      stdin=subprocess.PIPE, stdout=subprocess.PIPE)
    try:
        for p in procs.values():
            if not json.loads(p.stdout.readline() or "{}").get("ready"):
                raise RuntimeError("a worker did not start (see its error above)")

        def run(key, folder):
            procs[key].stdin.write(folder + "\n")
            procs[key].stdin.flush()
            return json.loads(procs[key].stdout.readline())

        for key in trees:   # warm-up: the first capture of a process pays first-touch costs
            run(key, caps[0])
        rows: dict[str, list] = {k: [] for k in trees}
        n = 0
        for _ in range(args.rounds):
            for folder in caps:
                for key in (("A", "B") if n % 2 == 0 else ("B", "A")):
                    rows[key].append(run(key, folder))
                n += 1
    finally:
        for p in procs.values():
            if p.stdin:
                p.stdin.close()
            p.wait(60)
    if args.json:
        Path(args.json).write_text(json.dumps({"trees": {k: str(v) for k, v in trees.items()}, "rows": rows}))
    loads = [r["load"] for k in rows for r in rows[k]]
    print(f"A = {trees['A']}, B = {trees['B']}: {len(caps)} captures x {args.rounds}, alternating; "
          f"load average (1 min) {min(loads):.1f}-{max(loads):.1f}")
    print(f"{'node':18s} {'A wall p50/p95':>17s} {'B wall p50/p95':>17s} {'A cpu p50':>10s} {'B cpu p50':>10s} {'A/B cpu':>8s}")
    nodes = sorted({name for k in rows for r in rows[k] for name in r["node_ms"]})
    for name in nodes + ["(processing)"]:
        if name == "(processing)":
            wall = {k: [r["processing_ms"] for r in rows[k] if r["processing_ms"]] for k in rows}
            cpu = {k: [r["cpu_ms"] for r in rows[k]] for k in rows}
        else:
            wall = {k: [r["node_ms"][name] for r in rows[k] if name in r["node_ms"]] for k in rows}
            cpu = {k: [r["node_cpu_ms"][name] for r in rows[k] if name in r["node_cpu_ms"]] for k in rows}
        a, b = percentile(cpu["A"], 50), percentile(cpu["B"], 50)
        ratio = f"{a / b:.2f}" if a and b else "-"
        wa, wb = (f"{percentile(wall[k], 50)} / {percentile(wall[k], 95)}" for k in ("A", "B"))
        print(f"{name:18s} {wa:>17s} {wb:>17s} {a!s:>10s} {b!s:>10s} {ratio:>8s}")
    for key in rows:
        parts: dict[str, list] = {}
        for r in rows[key]:
            for p, v in r["landmark_parts_ms"].items():
                parts.setdefault(p, []).append(v)
        print(f"  landmarks {key}, both photos, p50 ms: " + ", ".join(f"{p} {percentile(v, 50)}" for p, v in parts.items()))
    return 0


if __name__ == "__main__":
    if sys.argv[1:] == ["--worker"]:
        worker()
        raise SystemExit(0)
    raise SystemExit(main())
