"""Helpers of the runtime integration tests: tiny recordings, launch files, a station in a subprocess."""
from __future__ import annotations

import atexit
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

TESTS = Path(__file__).resolve().parent
PY = sys.executable


def make_recording(folder: Path, capture_id="rec", subject="Test Subject", c1=b"\xff\xd8fake-jpeg-c1", serial_c1=None) -> Path:
    """A minimal capture folder in the recording format (the players do not decode the JPEGs)."""
    from avatarbooth.cameras import Calibration, Camera, intrinsics
    from avatarbooth.recording import Capture, write_capture

    cam = lambda s, size: Camera(size, intrinsics(1000.0, size), serial=s)  # noqa: E731
    cal = Calibration({"c1": cam("C1", (64, 96)), "c2": cam("C2", (64, 96))}, cam("D", (512, 424)))
    depth = np.full((424, 512), 2000, np.uint16)
    meta = {"capture_id": capture_id, "subject": subject,
            "serials": {"c1": serial_c1 or "C1", "c2": "C2", "depth": "D"}}
    write_capture(folder, Capture(meta, cal, c1, b"\xff\xd8fake-jpeg-c2", depth, depth.copy()))
    return folder


def fake_graph(tmp: Path, *, landmark_replicas=1, landmark_sleep=0.0, hb=0.4, log=None, export_log=None, extra_nodes=(),
               bus=None, deadline=30.0) -> Path:
    """Launch file of the real coordinator + players with the test-only fake stages."""
    nodes = [
        {"name": "coordinator", "impl": "default", "params": {"max_in_flight": 8}},
        {"name": "dslr_trigger", "impl": "player"},
        {"name": "depth_grabber", "impl": "player"},
        {"name": "landmark_detector", "module": "tests.runtime_test_nodes:FakeLandmarks", "replicas": landmark_replicas,
         "params": {"sleep_s": landmark_sleep, "log": str(log or "")}, "restart": "never"},
        {"name": "face_fitter", "module": "tests.runtime_test_nodes:FakeFace"},
        {"name": "texture_builder", "module": "tests.runtime_test_nodes:FakeTexture"},
        {"name": "body_fitter", "module": "tests.runtime_test_nodes:FakeBody"},
        {"name": "exporter", "module": "tests.runtime_test_nodes:FakeExporter", "params": {"log": str(export_log or "")}},
        *extra_nodes,
    ]
    doc = {"station": {"name": "t", "run_dir": str(short_run_dir(tmp)), "out": str(tmp / "out"), "store": str(tmp / "store"),
                       "capture_deadline_s": deadline},
           "bus": {"heartbeat_s": hb, "liveness": 3, "join_deadline_s": deadline, **(bus or {})},
           "nodes": nodes}
    path = tmp / "graph.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


def short_run_dir(tmp: Path) -> Path:
    """ipc:// paths must stay under 107 characters: a short directory beside the tmp dir."""
    key = str(abs(hash(str(tmp))) % 10**8)
    d = Path(tempfile.gettempdir()) / f"abrt-{os.getuid()}-{key}"
    if not d.exists():
        d.mkdir()
        atexit.register(shutil.rmtree, d, True)   # removed when the test process ends
    return d


def env() -> dict:
    e = dict(os.environ)
    e["PYTHONPATH"] = os.pathsep.join([str(TESTS.parent), e.get("PYTHONPATH", "")])
    return e


class StationProc:
    """``avatarbooth launch FILE`` in a subprocess; waits until station.json appears."""

    def __init__(self, launch: Path, run_dir: Path, *args, timeout=60.0):
        self.run_dir = run_dir
        state = run_dir / "station.json"
        if state.exists():
            state.unlink()
        self.p = subprocess.Popen([PY, "-m", "avatarbooth.runtime.commands", "launch", str(launch), *args], env=env(),
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
        t_end = time.time() + timeout
        while not state.exists():
            if self.p.poll() is not None:
                out, err = self.p.communicate()
                raise RuntimeError(f"launcher exited {self.p.returncode}: {err.decode()[-3000:]}")
            if time.time() > t_end:
                self.kill()
                raise TimeoutError("station did not come up")
            time.sleep(0.05)
        from avatarbooth.runtime.client import StationClient

        self.client = StationClient.find(run_dir)

    def pids(self) -> list[int]:
        return [p["pid"] for p in json.loads((self.run_dir / "station.json").read_text())["processes"]]

    def stop(self, sig=signal.SIGINT, timeout=10.0) -> int:
        if self.p.poll() is None:
            self.p.send_signal(sig)
        try:
            return self.p.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.kill()
            raise

    def kill(self):
        try:
            os.killpg(self.p.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        self.p.wait(timeout=5)


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:   # a zombie is dead for our purposes
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False


def wait_gone(pids, timeout) -> list[int]:
    t_end = time.time() + timeout
    while time.time() < t_end:
        left = [p for p in pids if alive(p)]
        if not left:
            return []
        time.sleep(0.05)
    return [p for p in pids if alive(p)]
