"""dslr_trigger · gphoto2: the DSLR pair with a backend chosen per camera (paper §3).

Trigger -> StereoPair, like ``ptp.py``, for any camera libgphoto2 drives (python-gphoto2, optional
extra ``pip install avatarbooth[gphoto2]``), or per camera the project's Canon EOS PTP client.
``setup()`` opens both bodies (each by serial and/or port; every missing one named), ``process()``
releases them together and downloads both JPEGs (``avatarbooth.devices.pair``), writes them to the
capture store before publishing, and records per camera backend, model, serial, port, focal
length and lens in ``dslr_timing.json`` (``cameras``) beside the timings and the measured skew.

Launch parameters::

    cameras:
      c1: {backend: gphoto2, serial: "", port: ""}   # backend: gphoto2 | ptp; port e.g. "usb:001,007"
      c2: {backend: gphoto2, serial: "", port: ""}
    calibration: station/calibration.json
    deadline_s: 10                    # per capture, retries included
    object_timeout_s: 3
    max_skew_ms: 20                   # above it the capture is logged with a warning
    keepalive_s: 30
    settings: {...}                   # ptp bodies only: the §3.2 EOS settings (see ptp.py)
    usb_backend: null                 # ptp bodies only: "sim" = simulated EOS bodies serving sim_recording
    keep_on_camera: false             # gphoto2 only: leave each picture on the card after the download
    virtual_camera_dir: ""            # gphoto2 only: libgphoto2's virtual camera serving this folder's JPEG
"""
from __future__ import annotations

import time

from avatarbooth.messages import StereoPair
from avatarbooth.runtime import Node, StageFailure

from .ptp import _read_depth_time, _settings, make_backend, write_stereo_to_store


class DSLRTriggerGPhoto(Node):
    """Trigger -> StereoPair from c1/c2 on libgphoto2 (or, per camera, the EOS PTP client)."""

    name = "dslr_trigger"
    inputs = ["Trigger"]
    outputs = ["StereoPair"]

    def setup(self) -> None:
        from avatarbooth.cameras import Calibration, CalibrationError
        from avatarbooth.devices.eos import CaptureError
        from avatarbooth.devices.gphoto import GPhotoMissing, use_virtual_camera
        from avatarbooth.devices.pair import PairRig, camera_specs, open_bodies

        p = self.params
        where = "dslr_trigger (gphoto2)"
        try:
            specs = camera_specs(p)
            if p.get("virtual_camera_dir"):
                use_virtual_camera(p["virtual_camera_dir"])
            self.calibration = Calibration.load(p["calibration"]).to_dict() if p.get("calibration") else {}
            for role, spec in specs.items():   # unset in the launch file: the serials calibrate stereo recorded
                if not spec["serial"] and not spec["port"] and self.calibration:
                    spec["serial"] = self.calibration["cameras"][role].get("serial", "")
            need_usb = any(s["backend"] == "ptp" for s in specs.values())
            bodies, warnings = open_bodies(specs, settings=_settings(p) if need_usb else None,
                                           usb_backend=make_backend(p) if need_usb else None,
                                           timeout_ms=int(p.get("usb_timeout_ms", 3000)),
                                           object_timeout_s=float(p.get("object_timeout_s", 3.0)),
                                           keep_on_camera=bool(p.get("keep_on_camera", False)))
        except (CaptureError, CalibrationError, GPhotoMissing, ValueError) as exc:
            raise RuntimeError(f"{where}: {exc}") from None
        self.rig = PairRig(bodies, object_timeout_s=float(p.get("object_timeout_s", 3.0)))
        for w in warnings:
            self.log(w, level="warning")
        self.session_warnings = warnings

    def process(self, inputs, ctx):
        from avatarbooth.devices.eos import CaptureError, trigger_skew_ms
        from avatarbooth.recording import now_iso

        trig = inputs["Trigger"]
        if trig.recording:
            raise StageFailure("the gphoto2 dslr_trigger drives real cameras and cannot replay a recording; "
                               "launch the replay station for recordings")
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
        cameras = self.rig.metadata()
        pair = StereoPair(c1_jpeg=shots["c1"].jpeg, c2_jpeg=shots["c2"].jpeg, calibration=self.calibration,
                          serials=serials, captured_at=captured_at, trigger_skew_ms=skew)
        if trig.store_dir:
            write_stereo_to_store(trig.store_dir, pair, {"serials": serials, "cameras": cameras, "timings_ms": timings,
                                                         "trigger_skew_ms": skew, "captured_at": captured_at,
                                                         "warnings": self.session_warnings})
        ctx.log("stereo pair captured", serials=serials, cameras=cameras, timings_ms=timings, trigger_skew_ms=skew)
        return [pair]

    def tick(self) -> None:
        """Every ``keepalive_s`` while idle: drain each body's events (and KeepDeviceOn on ptp bodies)."""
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


NODE = DSLRTriggerGPhoto
