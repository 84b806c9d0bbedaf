"""The operator console in a real browser over a real station (DESIGN.md "Next").

launch/replay.yaml runs on one synthetic capture (seed 3, DSLR scale 0.25); `avatarbooth console`
serves the page on a free port; headless Chromium (avatarbooth/console/browser_drive.mjs) submits a
capture the replay station cannot take (a player fails it: stage, reason, Retake shown; the
retake fails alike), then one replaying the recording, sees its QA advice and "exported" in the
queue with its landmark preview image (face crop and 68 points) and its room code in the advice panel, opens its 3-D preview (three-vrm) and takes a screenshot. Skips without Chromium or tools/js.
"""
from __future__ import annotations

import concurrent.futures
import json
import re
import os
import selectors
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from avatarbooth.gltf.browser import browser_available
from avatarbooth.gltf.validate import js_tools_dir

from .runtime_helpers import StationProc, env, short_run_dir, wait_gone

ok, why = browser_available()
pytestmark = [pytest.mark.browser, pytest.mark.skipif(not ok, reason=why), pytest.mark.timeout(300)]

REPO = Path(__file__).resolve().parents[1]
DRIVER = REPO / "avatarbooth" / "console" / "browser_drive.mjs"
#: where the screenshot is copied for a person to look at (outside the repo, outside pytest's tmp)
SHOT_COPY = Path(tempfile.gettempdir()) / f"avatarbooth-console-{os.getuid()}.png"


def read_line(proc: subprocess.Popen, timeout_s: float) -> str:
    """The first stdout line of ``proc`` within ``timeout_s`` (its stderr in the error otherwise)."""
    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    try:
        if not sel.select(timeout_s):
            raise TimeoutError(f"no line from {proc.args[3:5]} within {timeout_s:.0f} s")
        line = proc.stdout.readline()
    finally:
        sel.close()
    if not line:
        raise RuntimeError(f"console exited {proc.wait(5)}: {proc.stderr.read()[-2000:]}")
    return line


def wait_coordinator(client, timeout_s: float) -> None:
    t_end = time.time() + timeout_s
    while True:
        try:
            if client.request("coordinator", {"cmd": "ping"}, timeout_s=2).get("ok"):
                return
        except TimeoutError:
            pass
        if time.time() > t_end:
            raise TimeoutError(f"the coordinator did not answer within {timeout_s:.0f} s")
        time.sleep(0.1)


def test_console_drives_a_capture_to_its_preview(tmp_path):
    from avatarbooth.synth.commands import synthesize

    caps = tmp_path / "caps"
    # the recording is rendered while the station starts (it is needed only by the second capture)
    synth = concurrent.futures.ThreadPoolExecutor(1).submit(synthesize, caps, 1, seed=3, dslr_scale=0.25)
    out, store, run = tmp_path / "out", tmp_path / "store", short_run_dir(tmp_path)
    shots = tmp_path / "shots"
    shots.mkdir()

    try:
        station = StationProc(REPO / "launch" / "replay.yaml", run, "--out", str(out), "--store", str(store),
                              "--run", str(run), "--quiet")
    finally:
        synth.result(timeout=120)
    (recording,) = [p.name for p in caps.iterdir() if (p / "capture.json").is_file()]
    console = None
    pids = station.pids()
    try:
        wait_coordinator(station.client, 60)
        console = subprocess.Popen([sys.executable, "-m", "avatarbooth.cli", "console", "--run", str(run), "--recordings",
                                    str(caps), "--port", "0", "--json"], env=env(), text=True,
                                   stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
        started = json.loads(read_line(console, 30))
        assert started["station"]["running"] and started["recordings"] == 1 and started["host"] == "127.0.0.1"

        proc = subprocess.run(["node", str(DRIVER), started["url"], str(shots), str(js_tools_dir()), recording],
                              capture_output=True, text=True, timeout=240)
        try:
            report = json.loads(proc.stdout.strip().splitlines()[-1])
        except (ValueError, IndexError):
            pytest.fail(f"driver exit {proc.returncode}, no report: {proc.stderr[-2000:]}")
        if report.get("screenshot") and Path(report["screenshot"]).is_file():
            shutil.copyfile(report["screenshot"], SHOT_COPY)
        assert proc.returncode == 0 and "error" not in report, (report.get("error"), report.get("logs"))
        print("driver steps (ms since the page opened):", [(s["name"], s["ms"]) for s in report["steps"]])
        print(f"submit -> advice {report['adviceMs']} ms, -> landmark preview loaded {report['landmarksMs']} ms, "
              f"-> exported {report['exportedMs']} ms")

        # 1. the capture without a recording failed at the player; stage, reason, Retake on the page
        failed, retake = report["failed"], report["retake"]
        # (whichever player refuses first names itself)
        assert re.match(r"Failed at (dslr_trigger|depth_grabber): .*recording", failed["failure"]), failed["failure"]
        assert failed["queueRetake"] == 1
        assert retake["capture_id"] != failed["capture_id"] and retake["subject"] == "Grace Hopper"
        assert "Retake of" in retake["message"]

        # 2. the replayed capture: exported in the queue, its QA advice shown as the station has it
        ex = report["exported"]
        assert ex["queueState"] == "exported"
        from avatarbooth.web import room_code

        assert ex["roomCode"] == room_code(ex["capture_id"])      # the code the VR room accepts for it
        from avatarbooth.runtime.client import StationClient

        client = StationClient.find(run)
        rows = {r["capture_id"]: r for r in client.request("coordinator", {"cmd": "status"})["captures"]}
        row = rows[ex["capture_id"]]
        assert row["state"] == "exported" and row["subject"] == "Ada Lovelace" and row["overrides"] == {"gender": "female"}
        bad = [q for q in row["qa"] if not q["ok"]]
        assert len(ex["advice"]) == len(bad) and all(q["check"] in a for q, a in zip(bad, ex["advice"]))
        assert ex["passed"].split()[0] in (str(len(row["qa"]) - len(bad)), "All")
        # the landmark preview (face crop + 68 points, written by the landmark detector into the store)
        lm = report["landmarks"]
        assert lm["withAdvice"], "the advice was shown before its landmark preview was listed"
        assert lm["src"].startswith(f"/api/preview/{ex['capture_id']}?v=") and "Ada Lovelace" in lm["alt"]
        assert lm["naturalHeight"] == 480 and 100 < lm["naturalWidth"] < 1000 and lm["shownWidth"] > 50
        preview = store / ex["capture_id"] / "landmarks_preview.jpg"
        assert preview.read_bytes()[:2] == b"\xff\xd8"
        shutil.copyfile(preview, SHOT_COPY.with_name(SHOT_COPY.stem + "-landmarks.jpg"))
        retake_row = rows[retake["capture_id"]]
        assert retake_row["subject"] == "Grace Hopper" and retake_row["state"] == "failed"
        assert retake_row["notes"] == f"retake of {failed['capture_id']}"

        # 3. the 3-D preview: the .vrm through three-vrm, drawn, turning until Front view stopped it
        pv = report["preview"]
        assert pv["url"] == f"/out/{ex['capture_id']}/avatar.vrm" and pv["isVrm"]
        assert pv["bones"] >= 15 and pv["expressions"] >= 12 and 1.4 < pv["height"] < 2.1
        assert pv["foreground"] > 2000, "the preview drew (almost) nothing"
        assert pv["turned"] > 0 and pv["frontView"] == "true"
        assert Path(report["screenshot"]).stat().st_size > 20_000
    finally:
        if console is not None and console.poll() is None:
            console.send_signal(signal.SIGTERM)
            try:
                console.wait(timeout=10)
            except subprocess.TimeoutExpired:
                os.killpg(console.pid, signal.SIGKILL)
                console.wait(timeout=5)
        if console is not None:
            console.stdout.close()
            console.stderr.close()
        try:
            station.stop()
        finally:
            assert wait_gone(pids, 10) == []
    assert console.returncode == 0
