"""The real-device station graph over real processes: the ptp dslr_trigger on simulated EOS bodies and
the kinect depth_grabber on a stand-in sensor, with the runtime's test stages; and the fail-fast launch."""
from __future__ import annotations

import importlib
import json
import subprocess

import pytest
import yaml

importlib.import_module("tests.runtime_helpers")
from tests.runtime_helpers import PY, StationProc, env, fake_graph, make_recording, short_run_dir  # noqa: E402

pytestmark = pytest.mark.timeout(120)


def _device_graph(tmp_path, rec, ptp_params=None):
    graph = fake_graph(tmp_path)
    doc = yaml.safe_load(graph.read_text())
    (tmp_path / "station").mkdir(exist_ok=True)
    calib = rec / "calibration.json"
    for nd in doc["nodes"]:
        if nd["name"] == "dslr_trigger":
            nd.update(impl="ptp", restart="never", params={"serials": {"c1": "C1", "c2": "C2"}, "calibration": str(calib),
                                                         "usb_backend": "sim", "sim_recording": str(rec), "deadline_s": 5,
                                                         "usb_timeout_ms": 500, **(ptp_params or {})})
        if nd["name"] == "depth_grabber":
            nd.update(impl="kinect", restart="never", params={"calibration": str(calib), "background": str(rec / "background.png"),
                                                            "simulate": str(rec)})
    graph.write_text(yaml.safe_dump(doc))
    return graph


def test_capture_through_the_device_nodes(tmp_path):
    rec = make_recording(tmp_path / "rec", c1=b"\xff\xd8" + bytes(range(256)) * 300 + b"\xff\xd9")
    st = StationProc(_device_graph(tmp_path, rec), short_run_dir(tmp_path))
    try:
        rep = st.client.request("coordinator", {"cmd": "capture", "subject": "Live Subject"}, timeout_s=20)
        assert "error" not in rep, rep
        row = st.client.wait_terminal([rep["capture_id"]], 60)[0]
        assert row["state"] == "exported", row
        store = next((tmp_path / "store").glob(f"*{rep['capture_id']}*"))
        assert (store / "c1.jpg").read_bytes() == (rec / "c1.jpg").read_bytes()
        assert (store / "depth.png").is_file() and (store / "background.png").is_file()
        timing = json.loads((store / "dslr_timing.json").read_text())
        assert timing["serials"] == {"c1": "C1", "c2": "C2"} and "c1_c2" in timing["trigger_skew_ms"]
        skew = [q for q in row["qa"] if q["check"] == "trigger_skew_ms"]   # reported for every capture
        assert len(skew) == 1 and skew[0]["value"] == timing["trigger_skew_ms"]
    finally:
        st.stop()


def test_launch_without_devices_fails_fast_naming_the_device(tmp_path):
    rec = make_recording(tmp_path / "rec")
    graph = _device_graph(tmp_path, rec)
    doc = yaml.safe_load(graph.read_text())
    for nd in doc["nodes"]:
        if nd["name"] == "dslr_trigger":
            nd["params"].pop("usb_backend")   # the machine's libusb: no EOS body is attached here
    graph.write_text(yaml.safe_dump(doc))
    p = subprocess.run([PY, "-m", "avatarbooth.cli", "launch", str(graph), "--run", str(short_run_dir(tmp_path))],
                       env=env(), capture_output=True, text=True, timeout=90)
    assert p.returncode != 0
    out = p.stdout + p.stderr
    assert "dslr_trigger" in out and "camera c1 (serial C1) not found on USB" in out and "camera c2 (serial C2)" in out, out[-2000:]


def test_launcher_names_every_missing_device_before_starting_anything(tmp_path, monkeypatch):
    """The launcher's preflight: both cameras and the depth driver named in one error, no process spawned."""
    import sys

    from avatarbooth.devices.sim_camera import SimulatedBus
    from avatarbooth.launch.launchfile import LaunchError, load_launch
    from avatarbooth.launch.launcher import Launcher

    rec = make_recording(tmp_path / "rec")
    graph = _device_graph(tmp_path, rec)
    doc = yaml.safe_load(graph.read_text())
    for nd in doc["nodes"]:
        if nd["name"] == "depth_grabber":
            nd["params"].pop("simulate")      # the real Kinect driver, which is absent (blocked below)
    graph.write_text(yaml.safe_dump(doc))
    monkeypatch.setitem(sys.modules, "pylibfreenect2", None)
    station = load_launch(graph, run_dir=str(short_run_dir(tmp_path)))
    for nd in station.nodes:
        if nd.name == "dslr_trigger":
            nd.params["usb_backend"] = SimulatedBus([])   # a USB bus with no EOS body on it
    launcher = Launcher(station, quiet=True)
    with pytest.raises(LaunchError) as err:
        launcher.start()
    text = str(err.value)
    assert "2 device node(s) cannot start" in text
    assert "camera c1 (serial C1) not found on USB" in text and "camera c2 (serial C2) not found on USB" in text
    assert "pip install avatarbooth[kinect]" in text
    assert launcher.procs == []                        # failed before the bus or any node was spawned


def test_trigger_skew_over_the_limit_is_advice_naming_the_skew():
    from avatarbooth.nodes.coordinator.node import trigger_skew_check

    ok = trigger_skew_check({"c1_c2": 4.0, "depth_c1": 30.0}, 20.0)
    late = trigger_skew_check({"c1_c2": -45.0}, 20.0)
    assert ok["ok"] and ok["advice"] == "" and ok["value"]["depth_c1"] == 30.0
    assert not late["ok"] and "45 ms apart" in late["advice"]
