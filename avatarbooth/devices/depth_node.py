"""The shared body of the depth_grabber device nodes (``nodes/depth_grabber/{realsense,kinect,orbbec,azure_kinect}.py``).

Trigger -> DepthFrame (paper §3): grab one depth map in the calibration's depth intrinsics, write
``depth.png`` / ``background.png`` (and ``depth_timing.json`` with the frame's wall time, which the
DSLR node reads for the trigger skew) into the capture store *before* publishing.

Launch parameters::

    calibration: station/calibration.json   # depth intrinsics + pose (calibrate stereo / background)
    background: station/background.png      # D_bg from `avatarbooth calibrate background`
    serial: ""                               # which sensor ("" = the only one)
    frames: 1                                # >1: median of that many frames (less noise, more latency)
    timeout_ms: 2000
    simulate: ""                             # a capture folder: serve its depth.png (no sensor; demos, tests)
    unmirror: true                           # kinect: flip libfreenect2's mirrored frames to a true view
    recorded: ""                             # orbbec / azure-kinect: a recorded SDK frame (.npz + .json)
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from avatarbooth.messages import DepthFrame
from avatarbooth.runtime import Node, StageFailure

DEPTH_TIMING_FILE = "depth_timing.json"
DEPTH_COLOUR_FILE = "depth_colour.png"   # registered colour of orbbec (align) / azure-kinect (colour)


def write_depth_to_store(store_dir, frame: DepthFrame, calibration: dict | None, timing: dict) -> Path:
    """depth.png + background.png through the runtime's shared helper
    (``nodes/depth_grabber/__init__.py: write_depth_frame``), calibration.json if absent, and
    ``depth_timing.json`` (the frame's wall time, read by the DSLR node for the trigger skew)."""
    from avatarbooth.cameras import write_json_atomic
    from avatarbooth.nodes.depth_grabber import write_depth_frame

    folder = write_depth_frame(store_dir, frame)
    if calibration and not (folder / "calibration.json").exists():
        write_json_atomic(folder / "calibration.json", calibration)
    write_json_atomic(folder / DEPTH_TIMING_FILE, timing)
    return folder


class DepthGrabberDevice(Node):
    """Base of the device implementations; subclasses set ``kind`` ("realsense" | "kinect" | "orbbec" | "azure-kinect")."""

    name = "depth_grabber"
    inputs = ["Trigger"]
    outputs = ["DepthFrame"]
    kind = ""

    def source_kwargs(self) -> dict:
        kw = {"timeout_ms": int(self.params.get("timeout_ms", 2000))}
        if self.params.get("recorded"):   # orbbec / azure-kinect: a recorded SDK frame through the real decode
            kw["recorded"] = str(self.params["recorded"])
        return kw

    def setup(self) -> None:
        from avatarbooth.cameras import Calibration, CalibrationError
        from avatarbooth.devices.depth import DepthDeviceError, DepthDriverMissing, open_depth_source
        from avatarbooth.recording import RecordingError, decode_depth_png

        p = self.params
        where = f"depth_grabber ({self.kind})"
        try:  # the sensor first: with nothing attached, say so before anything else
            if p.get("simulate"):  # a stand-in sensor serving a recording's depth.png
                self.source = open_depth_source("sim", serial=str(p.get("serial") or ""), recording=str(p["simulate"]))
            else:
                self.source = open_depth_source(self.kind, serial=str(p.get("serial") or ""), **self.source_kwargs())
        except (DepthDriverMissing, DepthDeviceError) as exc:
            raise RuntimeError(f"{where}: {exc}") from None
        if not p.get("calibration"):
            raise RuntimeError(f"{where}: set the `calibration` parameter to the station's calibration.json")
        try:
            self.calibration = Calibration.load(p["calibration"])
        except CalibrationError as exc:
            raise RuntimeError(f"{where}: {exc}") from None
        dcam = self.calibration.depth
        self.source.set_target(dcam.K)
        if p.get("simulate") and not p.get("serial") and dcam.serial:
            self.source.serial = dcam.serial  # the stand-in answers as the calibrated sensor
        bg_path = Path(p.get("background") or Path(p["calibration"]).with_name("background.png"))
        if not bg_path.is_file():
            raise RuntimeError(f"{where}: no background plate {bg_path}; run `avatarbooth calibrate background` "
                               "with nobody on the mark")
        try:
            self.background = decode_depth_png(bg_path.read_bytes(), str(bg_path))
        except RecordingError as exc:
            raise RuntimeError(f"{where}: {exc}") from None
        if self.background.shape != (dcam.image_size[1], dcam.image_size[0]):
            raise RuntimeError(f"{where}: background plate {bg_path} is {self.background.shape[::-1]} but the depth camera "
                               f"is {tuple(dcam.image_size)}; capture the plate again")

    def grab(self) -> tuple[np.ndarray, float]:
        n = max(1, int(self.params.get("frames", 1)))
        if n == 1:
            return self.source.grab()
        from avatarbooth.devices.calibrate import median_plate

        frames, times = zip(*(self.source.grab() for _ in range(n)))
        return median_plate(list(frames)), float(np.median(times))

    def process(self, inputs, ctx):
        from avatarbooth.devices.depth import DepthDeviceError

        trig = inputs["Trigger"]
        if trig.recording:
            raise StageFailure(f"the {self.kind} depth_grabber drives a real sensor and cannot replay a recording; "
                               "launch the replay station for recordings")
        try:
            depth, wall = self.grab()
        except DepthDeviceError as exc:
            raise StageFailure(f"depth sensor: {exc}") from None
        if not depth.any():
            raise StageFailure("depth sensor returned an empty frame: check nothing covers it and the room light")
        cam = self.calibration.depth.to_dict()
        cam["serial"] = cam.get("serial") or self.source.serial
        timing = {"frame_time": wall, "requested_at": trig.requested_at, "serial": self.source.serial, "device": self.kind,
                  "after_trigger_ms": round((wall - trig.requested_at) * 1e3, 3) if trig.requested_at else None}
        frame = DepthFrame(depth=depth, background=self.background, depth_camera=cam, serial=self.source.serial)
        if trig.store_dir:
            write_depth_to_store(trig.store_dir, frame, self.calibration.to_dict(), timing)
            colour = getattr(self.source, "registered_colour", lambda: None)()
            if colour is not None:   # the sensor's colour registered to its depth pixels (sensor geometry)
                from avatarbooth.recording import write_bytes_atomic

                import cv2

                write_bytes_atomic(Path(trig.store_dir) / DEPTH_COLOUR_FILE, cv2.imencode(".png", colour[:, :, ::-1])[1].tobytes())
        ctx.log("depth frame captured", **timing)
        return [frame]

    def teardown(self) -> None:
        src = getattr(self, "source", None)
        if src is not None:
            src.close()
