"""dslr_trigger · ptp: the two Canon EOS DSLRs over PTP/USB (paper §3, §3.2).

Trigger -> StereoPair. ``setup()`` finds both bodies on USB (vendor 0x04A9, still-image class),
assigns them to c1/c2 by the serials in the launch file, opens their sessions and sets/checks the
fixed settings of §3.2 (capture to the computer, large fine JPEG, MF, fixed WB and exposure,
battery); it raises a clear error naming each missing camera, so a station launched with no
cameras attached fails fast. ``process()`` releases both together (one thread each), downloads
both JPEGs, writes them to the capture store (``Trigger.store_dir``) *before* publishing, and
reports the trigger skew between c1, c2 and the depth frame.

Launch parameters::

    serials: {c1: "...", c2: "..."}   # EOS serial numbers (``avatarbooth devices --json`` lists them);
                                      # empty = those in calibration.json (calibrate stereo --serial-c1/-c2)
    calibration: station/calibration.json
    deadline_s: 10                    # per capture, all retries included
    object_timeout_s: 3               # wait for the new-object event after a release
    usb_timeout_ms: 3000
    max_skew_ms: 20                   # above it the capture is logged with a warning
    keepalive_s: 30                   # KeepDeviceOn + event drain while idle
    settings: {aperture: 0x40, shutter: 0x6D, iso: 0x48, white_balance: 1, min_battery_percent: 30}
    usb_backend: null                 # null = libusb; "sim" = simulated bodies serving sim_recording
    sim_recording: ""                 # a capture folder whose c1.jpg / c2.jpg the simulated bodies serve
"""
from __future__ import annotations

import json
import os
import time
from pathlib import Path

from avatarbooth.messages import StereoPair
from avatarbooth.runtime import Node, StageFailure

DEPTH_TIMING_FILE = "depth_timing.json"   # written by the depth_grabber device nodes
DSLR_TIMING_FILE = "dslr_timing.json"


def write_stereo_to_store(store_dir: str | os.PathLike, pair: StereoPair, extra: dict | None = None) -> Path:
    """Write the raw DSLR capture into the store folder before it is published (DESIGN rule 5):
    c1.jpg, c2.jpg, calibration.json through the runtime's shared helper
    (``nodes/dslr_trigger/__init__.py: write_stereo_pair``), then ``dslr_timing.json``."""
    from avatarbooth.cameras import write_json_atomic
    from avatarbooth.nodes.dslr_trigger import write_stereo_pair

    folder = write_stereo_pair(store_dir, pair)
    if extra is not None:
        write_json_atomic(folder / DSLR_TIMING_FILE, json.loads(json.dumps(extra, default=str)))
    return folder


def _read_depth_time(store_dir: str, wait_s: float = 0.0) -> float | None:
    """The depth frame's wall time, if the depth grabber wrote it into the store folder."""
    if not store_dir:
        return None
    path = Path(store_dir) / DEPTH_TIMING_FILE
    end = time.monotonic() + wait_s
    while True:
        try:
            return float(json.loads(path.read_text())["frame_time"])
        except (OSError, ValueError, KeyError, TypeError):
            if time.monotonic() >= end:
                return None
            time.sleep(0.02)


def _settings(params: dict):
    from avatarbooth.devices.eos import CameraSettings

    s = dict(params.get("settings") or {})
    known = set(CameraSettings.__dataclass_fields__)
    bad = sorted(set(s) - known)
    if bad:
        raise ValueError(f"dslr_trigger settings: unknown key(s) {bad}; use {sorted(known - {'image_format'})}")
    return CameraSettings(**{k: (int(v, 0) if isinstance(v, str) and k != "image_format" else v) for k, v in s.items()})


def make_backend(params: dict):
    """The pyusb backend to use: an IBackend given by a test, the simulator ("sim"), or None (libusb)."""
    backend = params.get("usb_backend")
    if backend in (None, "", "libusb"):
        return None
    if backend == "sim":
        from avatarbooth.devices.sim_camera import SimulatedBus, SimulatedEOS

        rec = Path(params.get("sim_recording") or "")
        serials = params.get("serials") or {}
        cams = []
        for i, role in enumerate(("c1", "c2")):
            f = rec / f"{role}.jpg"
            if not f.is_file():
                raise RuntimeError(f"dslr_trigger (ptp, simulated): {f} not found; set sim_recording to a capture folder")
            cams.append(SimulatedEOS(serials.get(role) or f"SIM-{role.upper()}", f.read_bytes(), address=5 + i))
        return SimulatedBus(cams)
    return backend  # an object implementing usb.backend.IBackend


class CameraPairNode(Node):
    """What every DSLR-pair implementation of dslr_trigger shares (paper §3): release both bodies
    together within the capture's deadline, measure the trigger skew, write both JPEGs to the
    capture store before publishing the StereoPair, keep the bodies awake while idle.

    A subclass opens ``self.rig`` (``capture(deadline_s)``, ``keep_alive()``, ``close()``) and sets
    ``self.calibration`` and ``self.session_warnings`` in ``setup``; :meth:`camera_metadata`
    adds what it knows of each body to the stored timing record.
    """

    name = "dslr_trigger"
    inputs = ["Trigger"]
    outputs = ["StereoPair"]
    #: named in errors: "dslr_trigger (ptp)", "dslr_trigger (gphoto2)"
    implementation = ""

    def camera_metadata(self) -> dict | None:
        """Per camera what the backend reports (model, serial, port, focal length), or None."""
        return None

    def process(self, inputs, ctx):
        from avatarbooth.devices.eos import CaptureError, trigger_skew_ms
        from avatarbooth.recording import now_iso

        trig = inputs["Trigger"]
        if trig.recording:
            raise StageFailure(f"the {self.implementation} dslr_trigger drives real cameras and cannot replay a "
                               "recording; launch the replay station for recordings")
        deadline = float(ctx.params.get("deadline_s", 10.0))
        if ctx.deadline:
            deadline = max(1.0, min(deadline, ctx.deadline - time.time() - 1.0))
        try:
            shots = self.rig.capture(deadline)
        except CaptureError as exc:
            raise StageFailure(str(exc)) from None
        captured_at = now_iso()
        skew = trigger_skew_ms(shots, trig.requested_at or None, _read_depth_time(trig.store_dir, wait_s=0.1))
        limit = float(ctx.params.get("max_skew_ms", 20.0))
        if abs(skew.get("c1_c2", 0.0)) > limit:
            ctx.log(f"trigger skew c1-c2 {skew['c1_c2']:.1f} ms exceeds {limit:.0f} ms; a moving subject may not "
                    "triangulate well", level="warning")
        serials = {r: s.serial for r, s in shots.items()}
        timings = {r: s.timings_ms for r, s in shots.items()}
        cameras = self.camera_metadata()
        pair = StereoPair(c1_jpeg=shots["c1"].jpeg, c2_jpeg=shots["c2"].jpeg, calibration=self.calibration,
                          serials=serials, captured_at=captured_at, trigger_skew_ms=skew)
        record = {"serials": serials, "timings_ms": timings, "trigger_skew_ms": skew, "captured_at": captured_at,
                  "warnings": self.session_warnings}
        if cameras is not None:
            record["cameras"] = cameras
        if trig.store_dir:
            write_stereo_to_store(trig.store_dir, pair, record)
        ctx.log("stereo pair captured", serials=serials, timings_ms=timings, trigger_skew_ms=skew,
                **({"cameras": cameras} if cameras is not None else {}))
        return [pair]

    def tick(self) -> None:
        """Every ``keepalive_s`` (30 s) while idle: keep both bodies awake and drain their events."""
        now = time.monotonic()
        last = getattr(self, "_last_keepalive", None)
        if last is None or now - last < float(self.params.get("keepalive_s", 30.0)):
            self._last_keepalive = last if last is not None else now
            return
        self._last_keepalive = now
        for problem in self.rig.keep_alive():
            self.log(problem, level="warning")

    def teardown(self) -> None:
        rig = getattr(self, "rig", None)
        if rig is not None:
            rig.close()


class DSLRTriggerPTP(CameraPairNode):
    """Trigger -> StereoPair from the two EOS bodies (setup opens and checks them; see the module docstring)."""

    implementation = "ptp"

    def setup(self) -> None:
        from avatarbooth.cameras import Calibration, CalibrationError
        from avatarbooth.devices.eos import CaptureError, StereoRig

        p = self.params
        problems = []
        try:
            self.calibration = Calibration.load(p["calibration"]).to_dict() if p.get("calibration") else {}
        except CalibrationError as exc:
            problems.append(str(exc))
        serials = {k: str(v) for k, v in (p.get("serials") or {}).items() if v}
        for role in ("c1", "c2"):  # unset in the launch file: the serials calibrate stereo recorded
            if not serials.get(role) and getattr(self, "calibration", None):
                serials[role] = self.calibration["cameras"][role].get("serial", "")
        self.rig = StereoRig(serials, _settings(p), backend=make_backend(p),
                             timeout_ms=int(p.get("usb_timeout_ms", 3000)),
                             object_timeout_s=float(p.get("object_timeout_s", 3.0)))
        try:
            warnings = self.rig.open()
        except CaptureError as exc:
            raise RuntimeError("dslr_trigger (ptp): " + "; ".join([str(exc)] + problems)) from None
        if problems:
            self.rig.close()
            raise RuntimeError("dslr_trigger (ptp): " + "; ".join(problems))
        for w in warnings:
            self.log(w, level="warning")
        if self.calibration:
            for role, cam in self.rig.cameras.items():
                want = self.calibration["cameras"][role].get("serial", "")
                if want and want != cam.serial:
                    self.log(f"calibration.json has serial {want} for {role} but the camera there is {cam.serial}; "
                             "recalibrate or fix the serials", level="warning")
        self.session_warnings = warnings


NODE = DSLRTriggerPTP
