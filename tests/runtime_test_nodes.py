"""Small test-only nodes for the runtime's integration tests (never shipped as stages).

They speak the real schemas so the real coordinator, players and bus run unchanged; the
"algorithms" are placeholders with an optional ``sleep_s`` to make a stage slow.
"""
from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np

from avatarbooth.recording import write_bytes_atomic
from avatarbooth.messages import AvatarReady, BodyShape, FaceLandmarks, FaceShape, FaceTexture, StereoPair
from avatarbooth.runtime import Node, StageFailure


def _append(path, line):
    if path:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        try:
            os.write(fd, (line + "\n").encode())
        finally:
            os.close(fd)


class FakeLandmarks(Node):
    name = "landmark_detector"
    inputs = ["StereoPair"]
    outputs = ["FaceLandmarks"]

    def process(self, inputs, ctx):
        pair = inputs["StereoPair"]
        if pair.c1_jpeg.startswith(b"HANG"):
            time.sleep(3600)
        if pair.c1_jpeg.startswith(b"NOFACE"):
            raise StageFailure("no face found in c1.jpg — ask the subject to face the cameras and capture again")
        time.sleep(float(self.params.get("sleep_s", 0.0)))
        _append(self.params.get("log"), f"{ctx.capture_id} {os.getpid()}")
        return FaceLandmarks(points_2d=np.zeros((2, 68, 2)), landmarks_3d=np.zeros((68, 3)), reprojection_px=np.zeros(68),
                             best_camera="c1", qa=[{"check": "sharpness", "ok": True, "value": 1.0, "limit": 0.5, "advice": ""}],
                             crop=np.zeros((8, 8, 3), np.uint8), crop_offset=[0, 0], crop_points=np.zeros((68, 2)),
                             calibration=pair.calibration, backend="dlib")


class FakeFace(Node):
    name = "face_fitter"
    inputs = ["FaceLandmarks"]
    outputs = ["FaceShape"]

    def process(self, inputs, ctx):
        return FaceShape(weights={"head_size": 0.5}, rotation=np.eye(3), translation=np.zeros(3), ipd_mm=63.0)


class FakeTexture(Node):
    name = "texture_builder"
    inputs = ["FaceLandmarks"]
    outputs = ["FaceTexture"]

    def process(self, inputs, ctx):
        return FaceTexture(png=b"\x89PNG" + bytes(int(self.params.get("png_bytes", 100))), camera="c1", skin_tone=[1, 2, 3])


class FakeBody(Node):
    name = "body_fitter"
    inputs = ["DepthFrame", "FaceLandmarks"]
    outputs = ["BodyShape"]

    def process(self, inputs, ctx):
        d = inputs["DepthFrame"].depth
        return BodyShape(height_m=1.75, height_method="fake", weights={"female": 1.0 if ctx.overrides.get("gender") == "female" else 0.0},
                         gender={"label": ctx.overrides.get("gender", "male")}, qa=[], heights_m={"depth_px": int(d.shape[0])})


class FakeExporter(Node):
    name = "exporter"
    inputs = ["FaceShape", "FaceTexture", "BodyShape"]
    outputs = ["AvatarReady"]

    def process(self, inputs, ctx):
        out = Path(self.params.get("out_dir") or self.params["station"]["out"]) / ctx.capture_id
        out.mkdir(parents=True, exist_ok=True)
        write_bytes_atomic(out / "avatar.json", json.dumps({"capture_id": ctx.capture_id}).encode())
        _append(self.params.get("log"), ctx.capture_id)
        return AvatarReady(files={"json": str(out / "avatar.json")}, ipd_mm=inputs["FaceShape"].ipd_mm,
                           height_m=inputs["BodyShape"].height_m, subject="")


class Source(Node):
    """Publishes ``count`` StereoPairs of ``nbytes`` each as fast as the bus takes them (on start)."""

    name = "source"
    inputs = []
    outputs = ["StereoPair"]

    def start(self, runtime):
        self.rt = runtime
        self.sent = 0

    def tick(self):
        n = int(self.params.get("count", 10))
        t_end = time.time() + 0.05
        while self.sent < n and time.time() < t_end:
            blob = bytes([self.sent % 256]) * int(self.params.get("nbytes", 1 << 20))
            self.rt.publish(StereoPair(c1_jpeg=blob, c2_jpeg=b"", calibration={}), f"src-{self.sent:04d}")
            self.sent += 1
            _append(self.params.get("log"), f"sent {self.sent}")


class SlowSink(Node):
    """Consumes StereoPairs slowly; logs each capture id it finished."""

    name = "sink"
    inputs = ["StereoPair"]
    outputs = []

    def process(self, inputs, ctx):
        first = not getattr(self, "_started", False)
        self._started = True
        time.sleep(float(self.params.get("first_sleep_s" if first else "sleep_s", 0.05) or self.params.get("sleep_s", 0.05)))
        blob = inputs["StereoPair"].c1_jpeg
        ok = len(blob) == int(self.params.get("nbytes", 1 << 20)) and blob[:1] * len(blob) == blob
        _append(self.params.get("log"), f"{ctx.capture_id} {'ok' if ok else 'corrupt'}")
        return []


class Crasher(Node):
    """Exits the process on a StereoPair whose c1 starts with CRASH (a poison item)."""

    name = "crasher"
    inputs = ["StereoPair"]
    outputs = ["FaceLandmarks"]

    def process(self, inputs, ctx):
        if inputs["StereoPair"].c1_jpeg.startswith(b"CRASH"):
            os._exit(9)
        raise ValueError("not a crash item")


class FailingSetup(Node):
    name = "broken"
    inputs = ["StereoPair"]
    outputs = []

    def setup(self):
        raise RuntimeError("camera c2 (serial 123) not found on USB: check that it is switched on")


class SlowSetup(Node):
    """A setup() that takes a minute (a model or a device that is slow to open); touches ``flag`` first."""

    name = "slow_setup"
    inputs = ["StereoPair"]
    outputs = []

    def setup(self):
        _append(self.params.get("flag"), "in setup")
        time.sleep(60)
