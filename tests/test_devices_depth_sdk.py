"""Orbbec (pyorbbecsdk) and Azure Kinect (pyk4a) depth backends on recorded SDK frames.

Neither SDK is installed here and no sensor is attached. The fixtures in tests/fixtures/depth/ are
synthetic frames (an empty booth: floor and back wall; ``tools/make_depth_fixtures.py``) written in
each SDK's native layout - Y16 data with pyorbbecsdk's OBCameraParam intrinsics and depth scale;
pyk4a's uint16 mm depth, BGRA ``transformed_color`` and depth calibration - and read back by
``recorded_sdk`` as objects with the SDK's attribute names. What runs for real is each backend's
decode (SDK objects -> DecodedDepth), the resampling into the station's 512x424 depth camera, the
depth_grabber node, ``calibrate background`` and ``devices``; what does not is the SDK itself.
"""
from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest
import yaml

from tests.runtime_helpers import PY, env

FIXTURES = __import__("pathlib").Path(__file__).parent / "fixtures" / "depth"
ORBBEC = FIXTURES / "orbbec_femto_nfov_binned.npz"
K4A = FIXTURES / "azure_kinect_nfov_binned.npz"
SCENE = {"height_m": 1.05, "tilt_deg": -8.0, "wall_m": 3.2}


def _truth(meta_K, size=(320, 288)):
    from avatarbooth.devices.recorded_sdk import synthetic_room_depth

    return synthetic_room_depth(np.asarray(meta_K, float), size, **SCENE)


def test_fixtures_are_small_and_regenerate_byte_for_byte(tmp_path):
    for f in FIXTURES.iterdir():
        assert f.stat().st_size < 16_000, f
    p = subprocess.run([PY, "tools/make_depth_fixtures.py", str(tmp_path)], env=env(), capture_output=True, text=True,
                       timeout=60, cwd=FIXTURES.parents[2])
    assert p.returncode == 0, p.stderr
    for name in ("orbbec_femto_nfov_binned", "azure_kinect_nfov_binned"):
        assert json.loads((tmp_path / f"{name}.json").read_text()) == json.loads((FIXTURES / f"{name}.json").read_text())
        with np.load(tmp_path / f"{name}.npz") as a, np.load(FIXTURES / f"{name}.npz") as b:
            assert a.files == b.files and all(np.array_equal(a[k], b[k]) for k in a.files)


def test_orbbec_decode_applies_the_depth_scale_and_the_sdk_intrinsics():
    from avatarbooth.devices.depth_sdk import decode_orbbec_frames
    from avatarbooth.devices.recorded_sdk import RecordedOrbbecPipeline

    pipe = RecordedOrbbecPipeline(ORBBEC)
    d = decode_orbbec_frames(pipe.wait_for_frames(100), pipe.get_camera_param())
    assert d.depth_mm.shape == (288, 320) and d.depth_mm.dtype == np.uint16 and d.depth_scale_mm == 0.5
    assert d.intrinsics() == {"image_size": [320, 288], "fx": 252.3, "fy": 252.4, "cx": 160.6, "cy": 166.2,
                              "dist": [0.41, -0.02, 0.0001, -0.00004, -0.001]}   # k1 k2 p1 p2 k3 of OBCameraDistortion
    truth = _truth(d.K)
    ok = d.depth_mm > 0
    assert ok.mean() > 0.9
    assert np.abs(d.depth_mm[ok] - truth[ok]).max() <= 1.0        # raw units of 0.5 mm -> mm
    assert d.colour is None and d.timestamp_us == 1234567


def test_orbbec_decode_names_a_frame_that_is_not_y16():
    from avatarbooth.devices.depth import DepthDeviceError
    from avatarbooth.devices.depth_sdk import decode_orbbec_frames
    from avatarbooth.devices.recorded_sdk import RecordedOrbbecPipeline

    pipe = RecordedOrbbecPipeline(ORBBEC)
    frames = pipe.wait_for_frames(100)
    frames._depth._data = frames._depth._data[:, :100].astype(np.uint8)   # an 8-bit frame of another size
    with pytest.raises(DepthDeviceError, match="not a Y16 frame"):
        decode_orbbec_frames(frames, pipe.get_camera_param())


def test_azure_kinect_decode_gives_depth_and_registered_colour():
    from avatarbooth.devices.depth_sdk import decode_k4a_capture
    from avatarbooth.devices.recorded_sdk import RecordedK4ADevice

    dev = RecordedK4ADevice(K4A)
    d = decode_k4a_capture(dev.get_capture(timeout=100), dev.calibration, dev.calibration_type)
    assert d.depth_scale_mm == 1.0 and d.dist == [0.45, -0.01, 0.0002, -0.0001, 0.0]   # k1 k2 p1 p2 k3 of pyk4a's 8
    ok = d.depth_mm > 0
    assert np.abs(d.depth_mm[ok].astype(float) - _truth(d.K)[ok]).max() <= 0.5
    assert d.colour.shape == (288, 320, 3)
    assert tuple(d.colour[280, 160]) == (128, 128, 128)          # bottom row: the floor, grey
    assert tuple(d.colour[20, 160]) == (220, 190, 150)           # top row: the wall, beige, BGRA -> RGB


@pytest.mark.parametrize("kind, fixture", [("orbbec", ORBBEC), ("azure-kinect", K4A)])
def test_depth_grabber_node_delivers_the_station_depth_frame(tmp_path, kind, fixture):
    from avatarbooth.cameras import Calibration, Camera, intrinsics
    from avatarbooth.devices.calibrate import depth_camera_from_factory
    from avatarbooth.launch.launchfile import IMPLS
    from avatarbooth.messages import Trigger
    from avatarbooth.recording import encode_depth_png
    from avatarbooth.runtime.testing import run_inline
    from avatarbooth.runtime.worker import resolve_node_class

    cam = lambda s, size: Camera(size, intrinsics(1000.0, size), serial=s)  # noqa: E731
    Calibration({"c1": cam("C1", (64, 96)), "c2": cam("C2", (64, 96))}, depth_camera_from_factory()).save(tmp_path / "calibration.json")
    (tmp_path / "background.png").write_bytes(encode_depth_png(np.full((424, 512), 3000, np.uint16)))
    node_cls = resolve_node_class(IMPLS["depth_grabber"][kind])
    params = {"calibration": str(tmp_path / "calibration.json"), "recorded": str(fixture)}
    store = tmp_path / "store"
    out = run_inline(node_cls, {"Trigger": Trigger(subject="S", store_dir=str(store))}, params=params)
    frame = out[0]
    assert frame.depth.shape == (424, 512) and frame.depth.dtype == np.uint16 and (frame.depth > 0).mean() > 0.5
    assert frame.serial == json.loads(fixture.with_suffix(".json").read_text())["serial"]
    assert (store / "depth.png").is_file() and json.loads((store / "depth_timing.json").read_text())["device"] == kind
    assert (store / "depth_colour.png").is_file() == (kind == "azure-kinect")   # registered colour when present


@pytest.mark.parametrize("kind, fixture", [("orbbec", ORBBEC), ("azure-kinect", K4A)])
def test_calibrate_background_recovers_the_sensor_height_and_tilt(tmp_path, kind, fixture):
    from avatarbooth.cameras import Calibration, Camera, intrinsics
    from avatarbooth.devices.calibrate import depth_camera_from_factory

    cam = lambda s, size: Camera(size, intrinsics(1000.0, size), serial=s)  # noqa: E731
    calib = tmp_path / "calibration.json"
    Calibration({"c1": cam("C1", (64, 96)), "c2": cam("C2", (64, 96))}, depth_camera_from_factory()).save(calib)
    p = subprocess.run([PY, "-m", "avatarbooth.cli", "calibrate", "background", "--device", kind, "--recorded", str(fixture),
                        "--calibration", str(calib), "--frames", "3", "--json"], env=env(), capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 0, p.stderr
    rep = json.loads(p.stdout)
    assert abs(rep["height_m"] - SCENE["height_m"]) < 0.02 and abs(rep["tilt_deg"] - SCENE["tilt_deg"]) < 1.0, rep
    assert (tmp_path / "background.png").is_file()


def test_devices_prints_serial_firmware_and_stanza_of_each_sensor():
    p = subprocess.run([PY, "-m", "avatarbooth.cli", "devices", "--recorded-depth", str(ORBBEC), str(K4A), "--json"],
                       env=env(), capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    depth = {d["kind"]: d for d in json.loads(p.stdout)["depth"] if "recorded" in d}
    assert depth["orbbec"]["serial"] == "CL8F25300EX" and depth["orbbec"]["firmware"] == "1.0.9"
    assert depth["azure-kinect"]["serial"] == "000123201712"
    for kind, d in depth.items():
        node = yaml.safe_load(d["stanza"])[0]
        assert node["name"] == "depth_grabber" and node["impl"] == kind and node["params"]["serial"] == d["serial"]


def test_a_missing_sdk_names_the_extra_to_install(monkeypatch):
    import sys

    from avatarbooth.devices.depth import DepthDriverMissing, open_depth_source

    for module, extra in (("pyorbbecsdk", "orbbec"), ("pyk4a", "azure-kinect")):
        monkeypatch.setitem(sys.modules, module, None)
        with pytest.raises(DepthDriverMissing, match=rf"pip install avatarbooth\[{extra}\]"):
            open_depth_source(extra)
