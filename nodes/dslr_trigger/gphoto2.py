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



from .ptp import CameraPairNode, _settings, make_backend


class DSLRTriggerGPhoto(CameraPairNode):
    """Trigger -> StereoPair from c1/c2 on libgphoto2 (or, per camera, the EOS PTP client)."""

    implementation = "gphoto2"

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

    def camera_metadata(self) -> dict:
        return self.rig.metadata()


NODE = DSLRTriggerGPhoto
