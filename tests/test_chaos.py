"""Chaos: the real replay station (launch/replay.yaml, every real stage its own process, the bus
with its journal) with three subjects in flight, and a SIGKILL at a random (seeded) moment of,
in turn, the bus, each node's replica, and the whole station (launcher and every process at
once, as a power cut would). After each kill the station restarts — the launcher restarts a
killed process by its policy; a killed station is launched again on the same folders — and
every capture must end exported or failed with a reason: never silently missing, never twice.

Captures lost = not terminal within the deadline, failed without a reason, or exported without
its avatar file. Duplicates = a capture whose terminal transition the coordinator logged more
than once, or that OUT/index.json lists twice. Recovery = from the kill until the killed part
serves again (the bus answers with a new pid and every replica registered; a replica is ready
again; a relaunched station is up). Drain = from the kill until the trial's captures are terminal.

The default run has 5 trials: the bus, the coordinator, a device node, the exporter (each restarted
by the launcher) and the whole station (launched again); on a quiet 2-core machine they take
about 40 s. ``-m slow`` runs 22 (every target twice, the model-loading stages included).
"""
from __future__ import annotations

import json
import os
import random
import signal
import sqlite3
import statistics
import time
from pathlib import Path

import pytest

from tests.runtime_helpers import StationProc, alive, short_run_dir, wait_gone

REPO = Path(__file__).resolve().parents[1]
REPLAY = REPO / "launch" / "replay.yaml"
#: every kill target of the replay station, in turn
TARGETS = ["bus", "coordinator.0", "dslr_trigger.0", "depth_grabber.0", "landmark_detector.0", "landmark_detector.1",
           "face_fitter.0", "texture_builder.0", "body_fitter.0", "exporter.0", "station"]


class Chaos:
    def __init__(self, captures: Path, tmp: Path, seed: int):
        self.recordings = sorted(p for p in captures.iterdir() if (p / "capture.json").is_file())
        self.out, self.store, self.run = tmp / "out", tmp / "store", short_run_dir(tmp)
        self.rng = random.Random(seed)
        self.st = None
        self.rows = []

    def launch(self):
        self.st = StationProc(REPLAY, self.run, "--out", str(self.out), "--store", str(self.store), "--run", str(self.run),
                              timeout=240)

    def procs(self) -> dict:
        return {f"{p['name']}.{p['replica']}": p for p in json.loads((self.run / "station.json").read_text())["processes"]}

    def catalogue(self, ids) -> dict:
        db = sqlite3.connect(f"file:{self.store / 'catalogue.sqlite'}?mode=ro", uri=True, timeout=5)
        try:
            q = f"SELECT capture_id, state, stage, reason FROM captures WHERE capture_id IN ({','.join('?' * len(ids))})"
            return {r[0]: r[1:] for r in db.execute(q, list(ids))}
        finally:
            db.close()

    def submit(self, trial: int) -> list[str]:
        ids = []
        for k, rec in enumerate(self.recordings):
            rep = self.st.client.request("coordinator", {"cmd": "capture", "recording": str(rec), "capture_id": f"t{trial:02d}-{k}"},
                                         timeout_s=30)
            assert "error" not in rep, rep
            ids.append(rep["capture_id"])
        return ids

    def kill(self, target: str) -> float:
        """SIGKILL the target; returns the recovery time (until it serves again)."""
        t0 = time.time()
        if target == "station":
            pids = [p["pid"] for p in self.procs().values() if p["pid"]] + [self.st.p.pid]
            for pid in pids:
                try:
                    os.kill(pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
            self.st.p.wait(timeout=10)
            assert not wait_gone(pids, 10), "a process of the killed station survived"
            self.launch()
            return time.time() - t0
        key = "bus.0" if target == "bus" else target
        old = self.procs()[key]
        os.kill(old["pid"], signal.SIGKILL)
        n_workers = sum(1 for k in self.procs() if k != "bus.0")
        t_end = time.time() + 120
        while time.time() < t_end:
            time.sleep(0.1)
            try:
                if target == "bus":
                    stats = self.st.client.request("ctl", {"cmd": "stats"}, timeout_s=1)
                    workers = self.st.client.request("ctl", {"cmd": "workers"}, timeout_s=1)["workers"]
                    if stats["pid"] != old["pid"] and len(workers) >= n_workers:
                        return time.time() - t0
                else:
                    new = self.procs()[key]
                    if new["pid"] != old["pid"] and new["state"] == "ready" and alive(new["pid"]):
                        return time.time() - t0
            except (TimeoutError, ValueError, KeyError, OSError):
                continue
        raise AssertionError(f"{target} did not come back within 120 s after its kill")

    def wait_terminal(self, ids, timeout_s=240) -> dict:
        t_end = time.time() + timeout_s
        rows = {}
        while time.time() < t_end:
            try:
                rows = self.catalogue(ids)
            except sqlite3.Error:
                rows = {}
            if len(rows) == len(ids) and all(r[0] in ("exported", "failed") for r in rows.values()):
                break
            time.sleep(0.2)
        return rows

    def terminal_log_counts(self) -> dict:
        """capture id -> how many times the coordinator logged it reaching a terminal state (every restart's log)."""
        counts: dict = {}
        for f in sorted((self.run / "logs").glob("coordinator.*.log*")):
            for line in f.read_text(errors="replace").splitlines():
                try:
                    msg = json.loads(line).get("message", "")
                except ValueError:
                    continue
                parts = msg.split()
                if len(parts) >= 3 and parts[0] == "capture" and parts[2] in ("exported", "failed"):
                    counts[parts[1]] = counts.get(parts[1], 0) + 1
        return counts

    def trial(self, i: int, target: str) -> dict:
        ids = self.submit(i)
        delay = self.rng.uniform(0.3, 3.0)   # warm stages take ~4 s for the three captures
        time.sleep(delay)
        in_flight = sum(1 for r in self.catalogue(ids).values() if r[0] not in ("exported", "failed"))
        t_kill = time.time()
        recovery = self.kill(target)
        rows = self.wait_terminal(ids)
        drain = time.time() - t_kill
        lost = [c for c in ids if c not in rows or rows[c][0] not in ("exported", "failed")
                or (rows[c][0] == "failed" and not rows[c][2])
                or (rows[c][0] == "exported" and not (self.out / c / "avatar.glb").is_file())]
        return {"trial": i, "target": target, "delay_s": delay, "in_flight": in_flight, "ids": ids, "rows": rows,
                "lost": lost, "recovery_s": recovery, "drain_s": drain}

    def run_trials(self, targets: list[str]) -> list[dict]:
        self.launch()
        try:
            results = [self.trial(i, t) for i, t in enumerate(targets)]
        finally:
            self.st.stop(timeout=20)
        counts = self.terminal_log_counts()
        index = json.loads((self.out / "index.json").read_text()) if (self.out / "index.json").is_file() else {"avatars": []}
        listed = [a["capture_id"] for a in index.get("avatars", [])]
        for r in results:
            r["duplicates"] = [c for c in r["ids"] if counts.get(c, 0) > 1 or listed.count(c) > 1]
        return results


def table(results: list[dict]) -> str:
    kills: dict = {}
    for r in results:
        kills[r["target"]] = kills.get(r["target"], 0) + 1
    states = [s[0] for r in results for s in r["rows"].values()]
    lines = [f"chaos: {len(results)} trials, 3 captures each, kills by target: "
             + ", ".join(f"{k} {v}" for k, v in kills.items()),
             f"{'trial':>5} {'target':<20} {'kill at':>8} {'in flight':>9} {'recovery':>9} {'drain':>7}  states",
             *[f"{r['trial']:>5} {r['target']:<20} {r['delay_s']:>7.1f}s {r['in_flight']:>9} {r['recovery_s']:>8.1f}s "
               f"{r['drain_s']:>6.1f}s  " + " ".join(f"{c}={s[0]}" + (f"({s[1]}: {s[2][:60]})" if s[0] == 'failed' else '')
                                                    for c, s in sorted(r["rows"].items()))
               for r in results],
             f"captures: {len(states)}, exported {states.count('exported')}, failed with a reason {states.count('failed')}; "
             f"lost {sum(len(r['lost']) for r in results)}, duplicates {sum(len(r['duplicates']) for r in results)}; "
             f"mean recovery {statistics.mean(r['recovery_s'] for r in results):.1f} s, "
             f"mean drain {statistics.mean(r['drain_s'] for r in results):.1f} s"]
    return "\n".join(lines)


def check(results, capsys):
    with capsys.disabled():
        print("\n" + table(results))
    assert not [r for r in results if r["lost"]], [(r["target"], r["lost"], r["rows"]) for r in results if r["lost"]]
    assert not [r for r in results if r["duplicates"]], [(r["target"], r["duplicates"]) for r in results if r["duplicates"]]


@pytest.mark.timeout(600)
def test_chaos_five_kills_no_capture_lost_or_doubled(station_captures, tmp_path, capsys):
    results = Chaos(station_captures, tmp_path, seed=16).run_trials(
        ["bus", "coordinator.0", "dslr_trigger.0", "exporter.0", "station"])
    check(results, capsys)
    # the journal made every crash free: every capture of every trial exported
    assert all(s[0] == "exported" for r in results for s in r["rows"].values()), table(results)


@pytest.mark.slow
@pytest.mark.timeout(3600)
def test_chaos_every_target_twice(station_captures, tmp_path, capsys):
    results = Chaos(station_captures, tmp_path, seed=1616).run_trials(TARGETS * 2)
    check(results, capsys)
