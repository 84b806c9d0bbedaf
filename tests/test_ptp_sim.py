"""The ptp dslr_trigger against simulated EOS bodies (a pyusb backend): end to end and every recovery path."""
from __future__ import annotations

import importlib
import json
import time

import numpy as np
import pytest

from avatarbooth.cameras import Calibration, Camera, intrinsics, look_at
from avatarbooth.devices import ptp_codec as pc
from avatarbooth.devices.eos import CaptureError, StereoRig, find_eos_devices
from avatarbooth.devices.sim_camera import Faults, SimulatedBus, SimulatedEOS

JPEG1 = b"\xff\xd8\xff\xe0" + bytes(range(256)) * 4000 + b"\xff\xd9"       # ~1 MB, several chunks
JPEG2 = b"\xff\xd8\xff\xe1" + bytes(range(255, -1, -1)) * 3000 + b"\xff\xd9"


def _bus(f1: Faults | None = None, f2: Faults | None = None, **kw):
    c1 = SimulatedEOS("0311C0FFEE01", JPEG1, faults=f1 or Faults(), address=7, **kw)
    c2 = SimulatedEOS("0311C0FFEE02", JPEG2, faults=f2 or Faults(), address=6, **kw)
    return SimulatedBus([c2, c1]), c1, c2   # bus order differs from role order on purpose


SERIALS = {"c1": "0311C0FFEE01", "c2": "0311C0FFEE02"}


def _rig(bus, **kw):
    rig = StereoRig(SERIALS, backend=bus, timeout_ms=300, object_timeout_s=kw.pop("object_timeout_s", 0.5), **kw)
    rig.open()
    rig.cameras["c1"].chunk_size = rig.cameras["c2"].chunk_size = 256 * 1024
    return rig


def test_find_assign_and_configure():
    bus, c1, c2 = _bus()
    assert sorted(d.serial_number for d in find_eos_devices(bus)) == sorted(SERIALS.values())
    rig = _rig(bus)
    assert {r: c.serial for r, c in rig.cameras.items()} == SERIALS
    for sim in (c1, c2):  # session start as libgphoto2 does it, then capture to PC
        names = [n for n, _ in sim.log]
        assert names[:4] == ["OpenSession", "GetDeviceInfo", "EOS_SetRemoteMode", "EOS_SetEventMode"]
        assert sim.props[pc.DPC.CaptureDestination] == pc.CAPTUREDEST_PC
        assert "EOS_PCHDDCapacity" in names
    assert rig.warnings == []
    rig.close()


def test_capture_end_to_end_downloads_both_jpegs():
    bus, c1, c2 = _bus()
    rig = _rig(bus)
    shots = rig.capture(5.0)
    assert shots["c1"].jpeg == JPEG1 and shots["c2"].jpeg == JPEG2
    for s in shots.values():
        assert set(s.timings_ms) >= {"release", "wait_object", "download", "total"}
        assert s.timings_ms["attempts"] == 1
    names = [n for n, _ in c1.log]
    i = names.index("EOS_RemoteReleaseOn")
    assert names[i + 1] == "EOS_RemoteReleaseOff" and "GetPartialObject" in names[i:] and names[-1] == "EOS_TransferComplete"
    assert [p for n, p in c1.log if n == "EOS_RemoteReleaseOn"] == [(3, 1)]
    rig.close()


def test_settings_differences_are_warned():
    bus, c1, c2 = _bus()
    c2.props[pc.DPC.WhiteBalance] = 0          # auto WB
    c2.props[pc.DPC.FocusMode] = 0             # one-shot AF
    c2.props[pc.DPC.AutoExposureMode] = 2      # Av
    c1.battery_percent = 10
    rig = StereoRig(SERIALS, backend=bus, timeout_ms=300)
    warnings = rig.open()
    text = " | ".join(warnings)
    assert "white balance is auto" in text and "autofocus" in text and "not M" in text
    assert "battery at 10%" in text and "c1" in text
    rig.close()


def test_missing_cameras_named_at_setup():
    bus, c1, c2 = _bus()
    bus.cameras = [c1]
    with pytest.raises(CaptureError, match=r"camera c2 \(serial 0311C0FFEE02\) not found on USB"):
        StereoRig(SERIALS, backend=bus, timeout_ms=300).open()
    with pytest.raises(CaptureError) as exc:
        StereoRig(SERIALS, backend=SimulatedBus([]), timeout_ms=300).open()
    assert "camera c1" in str(exc.value) and "camera c2" in str(exc.value)


def test_keep_alive_while_idle():
    bus, c1, c2 = _bus()
    rig = _rig(bus)
    assert rig.keep_alive() == []
    assert ("EOS_KeepDeviceOn", ()) in c1.log and ("EOS_KeepDeviceOn", ()) in c2.log
    c2.drop()
    assert "camera c2 (serial 0311C0FFEE02) did not answer while idle" in rig.keep_alive()[0]
    rig.close()


def test_camera_held_by_another_program_is_explained(monkeypatch):
    import errno as _errno

    import usb.core

    bus, c1, c2 = _bus()

    def busy(self, dev_handle, intf):
        if dev_handle is c2:
            raise usb.core.USBError("Resource busy", errno=_errno.EBUSY)

    monkeypatch.setattr(SimulatedBus, "claim_interface", busy)
    with pytest.raises(CaptureError) as exc:
        StereoRig(SERIALS, backend=bus, timeout_ms=300).open()
    msg = str(exc.value)
    assert "camera c2 (serial 0311C0FFEE02) not found" in msg and "held by another program" in msg and "gvfs" in msg


def test_busy_release_is_retried():
    bus, c1, c2 = _bus(f2=Faults(busy_release=3))
    rig = _rig(bus)
    shots = rig.capture(5.0)
    assert shots["c2"].jpeg == JPEG2
    assert shots["c2"].timings_ms.get("busy_retries", 0) == 3
    assert [n for n, _ in c2.log].count("EOS_RemoteReleaseOn") == 4
    rig.close()


def test_busy_property_set_is_retried():
    bus, c1, c2 = _bus(f1=Faults(busy_setprop=2))
    rig = _rig(bus)
    assert c1.props[pc.DPC.CaptureDestination] == pc.CAPTUREDEST_PC
    rig.close()


def test_missing_object_event_releases_the_pair_again():
    bus, c1, c2 = _bus(f1=Faults(missing_object=1))
    rig = _rig(bus, object_timeout_s=0.3)
    shots = rig.capture(5.0)
    assert shots["c1"].jpeg == JPEG1 and shots["c1"].timings_ms["attempts"] == 2
    assert [n for n, _ in c2.log].count("EOS_RemoteReleaseOn") == 2  # both re-released: a true pair
    rig.close()


def test_late_object_event_is_transferred_off_and_the_pair_retaken():
    bus, c1, c2 = _bus(f2=Faults(late_event=1, late_event_s=0.5))
    rig = _rig(bus, object_timeout_s=0.3)
    first = rig.capture(5.0)
    assert first["c2"].jpeg == JPEG2 and first["c2"].timings_ms["attempts"] == 2   # the pair was released again
    time.sleep(0.6)                                   # the first release's picture is reported now
    second = rig.capture(5.0)
    assert second["c2"].timings_ms["attempts"] == 1
    done = [p[0] for n, p in c2.log if n == "EOS_TransferComplete"]
    assert len(done) == 3 and len(set(done)) == 3      # both captures + the stale picture released
    assert not c2._objects                             # nothing left in the camera's buffer
    rig.close()


def test_missing_object_until_deadline_fails_with_advice():
    bus, c1, c2 = _bus(f2=Faults(missing_object=100))
    rig = _rig(bus, object_timeout_s=0.2)
    with pytest.raises(CaptureError, match=r"camera c2 \(serial 0311C0FFEE02\) did not take a picture: check the lens cap"):
        rig.capture(1.0)
    rig.close()


def test_short_transfer_chunk_is_requested_again():
    bus, c1, c2 = _bus(f1=Faults(short_transfer=2))
    rig = _rig(bus)
    shots = rig.capture(8.0)
    assert shots["c1"].jpeg == JPEG1
    assert shots["c1"].timings_ms.get("chunk_retries") == 2
    rig.close()


@pytest.mark.parametrize("no_zlp", [False, True])
def test_whole_packet_data_phases(no_zlp):
    """Data containers of exactly N x 512 bytes: with the zero-length packet, and without (response runs on)."""
    bus, c1, c2 = _bus(f1=Faults(no_zlp=no_zlp), f2=Faults(no_zlp=no_zlp))
    rig = _rig(bus)
    for cam in rig.cameras.values():
        cam.chunk_size = 512 * 100 - 12
    shots = rig.capture(5.0)
    assert shots["c1"].jpeg == JPEG1 and shots["c2"].jpeg == JPEG2
    rig.close()


def test_camera_dropping_off_the_bus_and_coming_back():
    bus, c1, c2 = _bus(f2=Faults(drop_on="release", reappear_after_s=0.3))
    rig = _rig(bus)
    shots = rig.capture(6.0)
    assert shots["c2"].jpeg == JPEG2 and shots["c2"].timings_ms["attempts"] == 2
    assert [n for n, _ in c2.log].count("OpenSession") == 2  # a new session after the reconnect
    rig.close()


def test_camera_gone_for_good_names_camera_and_cable():
    bus, c1, c2 = _bus(f2=Faults(drop_on="release", reappear_after_s=None))
    rig = _rig(bus)
    t0 = time.monotonic()
    with pytest.raises(CaptureError, match=r"camera c2 \(serial 0311C0FFEE02\) not responding.*check its USB cable"):
        rig.capture(1.5)
    assert time.monotonic() - t0 < 6  # bounded by the deadline
    rig.close()


def test_frozen_camera_fails_within_deadline():
    bus, c1, c2 = _bus()
    rig = _rig(bus)
    c1.faults.hang = True
    with pytest.raises(CaptureError, match=r"camera c1 .*not responding"):
        rig.capture(1.5)
    rig.close()


# --- the node -------------------------------------------------------------------------------
@pytest.fixture
def calibration_file(tmp_path):
    def cam(y, serial):
        R, t = look_at(np.array([0.0, y, 2.0]), np.array([0.0, 1.65, 0.0]))
        return Camera((3456, 5184), intrinsics(12790.0, (3456, 5184)), np.zeros(5), R, t, serial)

    R, t = look_at(np.array([0.0, 1.0, 1.9]), np.array([0.0, 1.0, 0.0]))
    calib = Calibration({"c1": cam(1.80, SERIALS["c1"]), "c2": cam(1.55, SERIALS["c2"])},
                        Camera((512, 424), intrinsics(365.0, (512, 424)), np.zeros(5), R, t, "depth"))
    path = tmp_path / "calibration.json"
    calib.save(path)
    return path


def test_node_writes_store_then_publishes(tmp_path, calibration_file):
    importlib.import_module("avatarbooth.runtime.testing")
    from avatarbooth.messages import Trigger
    from avatarbooth.nodes.dslr_trigger.ptp import DSLRTriggerPTP
    from avatarbooth.runtime.testing import InlineNode

    bus, c1, c2 = _bus()
    node = InlineNode(DSLRTriggerPTP, {"serials": SERIALS, "calibration": str(calibration_file), "usb_backend": bus,
                                       "usb_timeout_ms": 300, "deadline_s": 5})
    store = tmp_path / "store" / "cap-0001"
    store.mkdir(parents=True)
    (store / "depth_timing.json").write_text(json.dumps({"frame_time": time.time()}))
    out = node.run({"Trigger": Trigger(subject="s1", requested_at=time.time(), store_dir=str(store))})
    pair = out[0]
    assert bytes(pair.c1_jpeg) == JPEG1 and bytes(pair.c2_jpeg) == JPEG2
    assert pair.serials == SERIALS
    assert {"c1_c2", "c1", "c2", "depth", "depth_c1"} <= set(pair.trigger_skew_ms)
    assert (store / "c1.jpg").read_bytes() == JPEG1 and (store / "c2.jpg").read_bytes() == JPEG2
    assert Calibration.load(store / "calibration.json").c1.serial == SERIALS["c1"]
    timing = json.loads((store / "dslr_timing.json").read_text())
    assert timing["serials"] == SERIALS and "download" in timing["timings_ms"]["c1"]
    node.close()


def test_node_takes_serials_from_the_calibration(calibration_file):
    from avatarbooth.nodes.dslr_trigger.ptp import DSLRTriggerPTP

    bus, c1, c2 = _bus()
    node = DSLRTriggerPTP({"serials": {"c1": "", "c2": ""}, "calibration": str(calibration_file), "usb_backend": bus,
                           "usb_timeout_ms": 300})
    node.setup()
    assert {r: c.serial for r, c in node.rig.cameras.items()} == SERIALS  # not bus order
    node.teardown()


def test_node_setup_fails_fast_naming_missing_cameras(calibration_file):
    from avatarbooth.nodes.dslr_trigger.ptp import DSLRTriggerPTP

    node = DSLRTriggerPTP({"serials": SERIALS, "calibration": str(calibration_file), "usb_backend": SimulatedBus([])})
    t0 = time.monotonic()
    with pytest.raises(RuntimeError) as exc:
        node.setup()
    assert time.monotonic() - t0 < 2
    msg = str(exc.value)
    assert "camera c1 (serial 0311C0FFEE01) not found on USB" in msg and "camera c2 (serial 0311C0FFEE02)" in msg


def test_node_capture_failure_is_a_stage_failure(tmp_path, calibration_file):
    from avatarbooth.messages import Trigger
    from avatarbooth.nodes.dslr_trigger.ptp import DSLRTriggerPTP
    from avatarbooth.runtime import StageFailure
    from avatarbooth.runtime.testing import InlineNode

    bus, c1, c2 = _bus(f2=Faults(drop_on="release"))
    node = InlineNode(DSLRTriggerPTP, {"serials": SERIALS, "calibration": str(calibration_file), "usb_backend": bus,
                                       "usb_timeout_ms": 300, "deadline_s": 1.0})
    store = tmp_path / "cap"
    with pytest.raises(StageFailure, match="camera c2 .*check its USB cable"):
        node.run({"Trigger": Trigger(subject="s1", requested_at=time.time(), store_dir=str(store))})
    assert not (store / "c1.jpg").exists()  # nothing half-written for a failed capture
    node.close()
