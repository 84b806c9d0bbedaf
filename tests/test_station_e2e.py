"""The real station end to end: `launch/replay.yaml` with every real stage as its own process.

Synthetic captures (at half the DSLR resolution, to keep the suite fast) are replayed through
the players, the landmark detector, face fitter, texture builder, body fitter and exporter over
the real bus (ipc:// sockets). Checked: every capture reaches `exported`, every `.glb` and
`.vrm` passes the Khronos glTF Validator, and a stage process SIGKILLed mid-run costs nothing —
its work is redelivered and every capture still ends exported (DESIGN, transport rule 4).
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.runtime_helpers import StationProc, env, short_run_dir, wait_gone

REPO = Path(__file__).resolve().parents[1]
REPLAY = REPO / "launch" / "replay.yaml"


@pytest.fixture(scope="module")
def captures(station_captures) -> Path:
    return station_captures


def test_launched_station_exports_every_capture_with_valid_files(captures, tmp_path):
    out, store, run = tmp_path / "out", tmp_path / "store", short_run_dir(tmp_path)
    proc = subprocess.run(
        [sys.executable, "-m", "avatarbooth.cli", "launch", str(REPLAY), "--recordings", str(captures),
         "--out", str(out), "--store", str(store), "--run", str(run)],
        env=env(), capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:] + proc.stdout[-2000:]
    assert "3 exported, 0 failed of 3" in proc.stdout
    index = json.loads((out / "index.json").read_text())
    assert len(index["avatars"]) == 3
    files = [out / a[k] for a in index["avatars"] for k in ("glb", "vrm")]
    assert all(f.is_file() for f in files)
    for a in index["avatars"]:
        truth = json.loads((captures / a["capture_id"] / "truth.json").read_text())
        assert abs(a["height_m"] - truth["height_m"]) < 0.025, a
    from avatarbooth.gltf.validate import khronos_available, validate_files

    ok, why = khronos_available()
    assert ok, why

    reports = validate_files(files)
    bad = [(r["file"], r["khronos"], [c for c in r["checks"] if not c["ok"]]) for r in reports if not r["ok"]]
    assert not bad, bad
    assert all(r["khronos"]["errors"] == 0 for r in reports)


@pytest.mark.slow   # the default run's chaos test kills replicas and stages too
def test_a_stage_killed_mid_run_loses_no_capture(captures, tmp_path):
    out, store, run = tmp_path / "out", tmp_path / "store", short_run_dir(tmp_path)
    st = StationProc(REPLAY, run, "--out", str(out), "--store", str(store), "--run", str(run), timeout=120)
    try:
        folders = sorted(p for p in captures.iterdir() if (p / "capture.json").is_file())
        ids = []
        for i in range(6):  # each recording twice, under new capture ids
            rep = st.client.request("coordinator", {"cmd": "capture", "recording": str(folders[i % len(folders)]),
                                                    "capture_id": f"kill-{i}"}, timeout_s=20)
            assert "error" not in rep, rep
            ids.append(rep["capture_id"])
        # SIGKILL a landmark_detector replica while it holds work (the slow stage, two replicas);
        # a kill that lands just after its item finished redelivers nothing, so try again
        killed = []
        t_end = time.time() + 180
        while time.time() < t_end and len(killed) < 3:
            stats = st.client.request("ctl", {"cmd": "stats"})["groups"]["landmark_detector"]
            if stats["redelivered"] >= 1 or stats["done"] + stats.get("in_flight", 0) >= len(ids):
                break
            busy = [w["pid"] for w in st.client.request("ctl", {"cmd": "workers"})["workers"]
                    if w["group"] == "landmark_detector" and w["in_flight"] > 0 and w["pid"] not in killed]
            if busy:
                os.kill(busy[0], signal.SIGKILL)
                killed.append(busy[0])
                assert not wait_gone([busy[0]], 5)
                time.sleep(0.5)
            time.sleep(0.01)
        assert killed, "no landmark_detector replica ever held work"
        rows = st.client.wait_terminal(ids, timeout_s=240)
        states = {r["capture_id"]: (r["state"], r.get("stage"), r.get("reason")) for r in rows}
        assert len(states) == 6 and all(s[0] == "exported" for s in states.values()), states
        stats = st.client.request("ctl", {"cmd": "stats"})["groups"]
        assert stats["landmark_detector"]["redelivered"] >= 1
        assert stats["exporter"]["done"] == 6
        replicas = [p for p in st.client.processes() if p["name"] == "landmark_detector"]
        assert len(replicas) == 2 and not {p["pid"] for p in replicas} & set(killed)  # restarted by its policy
        assert all((out / cid / "avatar.glb").is_file() for cid in ids)
    finally:
        st.stop()
