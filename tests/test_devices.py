"""Depth adapters (RealSense / Kinect v2 through fakes of their drivers), the depth nodes, `avatarbooth devices`."""
from __future__ import annotations

import json
import subprocess
import sys
import time
import types

import numpy as np
import pytest

from avatarbooth.cameras import Calibration, Camera, intrinsics, look_at
from avatarbooth.devices import depth as D
from avatarbooth.devices.calibrate import KINECT2_FACTORY, depth_camera_from_factory
from avatarbooth.recording import decode_depth_png, encode_depth_png

K_RS = np.array([[421.0, 0, 424.5], [0, 421.0, 239.0], [0, 0, 1]])   # a D435-like 848x480 depth stream
K_KIN = depth_camera_from_factory().K


def _plane_depth(K, size, z_of_x):
    """Depth of the surface z = z_of_x(X) seen by a camera at the origin (mm, uint16)."""
    w, h = size
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    xn = (u - K[0, 2]) / K[0, 0]
    z = z_of_x(xn)
    return np.round(z * 1000).astype(np.uint16)


def test_resample_depth_keeps_geometry():
    # a slanted wall z = 2 + 0.5 x/z ... use z depending on the ray direction: z = 2 / (1 - 0.3 xn)
    zf = lambda xn: 2.0 / (1 - 0.3 * xn)  # noqa: E731 - the plane z = 2 + 0.3 X
    src = _plane_depth(K_RS, (848, 480), zf)
    out = D.resample_depth(src, K_RS, K_KIN, (512, 424))
    truth = _plane_depth(K_KIN, (512, 424), zf)
    valid = out > 0
    assert out.shape == (424, 512) and out.dtype == np.uint16
    assert valid.mean() > 0.95                      # the D435's field of view covers the Kinect's (almost)
    assert np.abs(out[valid].astype(int) - truth[valid]).max() <= 12   # nearest neighbour on a slant
    narrow = np.array([[450.0, 0, 212], [0, 450.0, 120], [0, 0, 1]])   # a source narrower than the target
    out2 = D.resample_depth(D.resample_depth(truth, K_KIN, narrow, (424, 240)), narrow, K_KIN, (512, 424))
    assert not out2[:, 0].any() and out2[212, 256] > 0          # rays outside the source read 0


def test_to_millimetres():
    assert D.to_millimetres(np.array([0, 1000, 70000]), 0.001).tolist() == [0, 1000, 65535]
    assert D.to_millimetres(np.array([4000]), 0.00025).tolist() == [1000]


# --- fakes of the drivers ---------------------------------------------------------------------
def fake_pyrealsense2(n_devices=1, depth_units=0.001):
    rs = types.ModuleType("pyrealsense2")
    rs.camera_info = types.SimpleNamespace(name="name", serial_number="serial", firmware_version="fw", usb_type_descriptor="usb")
    rs.stream = types.SimpleNamespace(depth="depth")
    rs.format = types.SimpleNamespace(z16="z16")

    class Dev:
        def supports(self, k):
            return True

        def get_info(self, k):
            return {"name": "Intel RealSense D435", "serial": "RS123", "fw": "5.13", "usb": "3.2"}[k]

        def first_depth_sensor(self):
            return types.SimpleNamespace(get_depth_scale=lambda: depth_units)

    class Ctx:
        def query_devices(self):
            return [Dev() for _ in range(n_devices)]

    intr = types.SimpleNamespace(width=848, height=480, fx=K_RS[0, 0], fy=K_RS[1, 1], ppx=K_RS[0, 2], ppy=K_RS[1, 2],
                                 coeffs=[0, 0, 0, 0, 0])

    class Profile:
        def get_device(self):
            return Dev()

        def get_stream(self, s):
            return types.SimpleNamespace(as_video_stream_profile=lambda: types.SimpleNamespace(get_intrinsics=lambda: intr))

    class Pipe:
        started = None

        def start(self, cfg):
            Pipe.started = cfg
            return Profile()

        def wait_for_frames(self, timeout_ms):
            raw = _plane_depth(K_RS, (848, 480), lambda xn: 2.5 + 0 * xn).astype(np.float64) / (depth_units * 1000)
            frame = types.SimpleNamespace(get_data=lambda: raw.astype(np.uint16))
            return types.SimpleNamespace(get_depth_frame=lambda: frame)

        def stop(self):
            pass

    class Config:
        def __init__(self):
            self.calls = []

        def enable_device(self, s):
            self.calls.append(("device", s))

        def enable_stream(self, *a):
            self.calls.append(("stream", a))

    rs.context, rs.pipeline, rs.config = Ctx, Pipe, Config
    return rs


def fake_pylibfreenect2(n_devices=1):
    f2 = types.ModuleType("pylibfreenect2")
    f2.FrameType = types.SimpleNamespace(Color=1, Ir=2, Depth=4)
    ir = types.SimpleNamespace(fx=365.456, fy=365.456, cx=254.878, cy=205.395, k1=0.09, k2=-0.27, k3=0.095, p1=0.0, p2=0.0)

    class Frame:
        def asarray(self, dtype=np.float32):
            a = np.full((424, 512), 2100.4, np.float32)
            a[:10] = 0
            a[-1, -1] = np.nan
            return a

    class Listener:
        def __init__(self, types_):
            self.released = 0

        def waitForNewFrame(self, ms=None):
            return {"depth": Frame(), "ir": Frame()}

        def release(self, frames):
            self.released += 1

    class Device:
        def setIrAndDepthFrameListener(self, l):
            self.listener = l

        def startStreams(self, rgb=True, depth=True):
            assert not rgb and depth

        def getIrCameraParams(self):
            return ir

        def stop(self):
            pass

        def close(self):
            pass

    class Freenect2:
        def enumerateDevices(self):
            return n_devices

        def getDeviceSerialNumber(self, i):
            return b"KIN%03d" % i

        def openDevice(self, serial, pipeline=None):
            assert pipeline is not None
            return Device()

    f2.Freenect2, f2.SyncMultiFrameListener = Freenect2, Listener
    f2.CpuPacketPipeline = lambda: "cpu"
    return f2


def test_realsense_source_with_fake(monkeypatch):
    monkeypatch.setitem(sys.modules, "pyrealsense2", fake_pyrealsense2())
    assert D.list_realsense()[0]["serial"] == "RS123"
    src = D.RealSenseSource(K_dst=K_KIN)
    depth, wall = src.grab()
    assert depth.shape == (424, 512) and abs(wall - time.time()) < 5
    assert np.median(depth[depth > 0]) == 2500
    assert src.factory_intrinsics()["fx"] == pytest.approx(421.0)
    src.close()
    monkeypatch.setitem(sys.modules, "pyrealsense2", fake_pyrealsense2(n_devices=0))
    with pytest.raises(D.DepthDeviceError, match="no RealSense camera found"):
        D.RealSenseSource()


def test_kinect_source_with_fake(monkeypatch):
    monkeypatch.setitem(sys.modules, "pylibfreenect2", fake_pylibfreenect2())
    assert D.list_kinect() == [{"kind": "kinect2", "name": "Kinect v2", "serial": "KIN000"}]
    src = D.Kinect2Source(K_dst=K_KIN)
    assert not src.resample  # the calibration holds the factory values: no resampling
    depth, _ = src.grab()
    assert depth.dtype == np.uint16 and depth[100, 100] == 2100 and depth[0, 0] == 0
    assert depth[-1, 0] == 0 and depth[-1, -1] == 2100   # libfreenect2's mirrored frame flipped back
    assert src.listener.released == 1
    assert src.factory_intrinsics()["cx"] == pytest.approx(511 - 254.878)
    raw = D.Kinect2Source(K_dst=None, unmirror=False)
    assert raw.factory_intrinsics()["cx"] == pytest.approx(254.878) and raw.grab()[0][-1, -1] == 0
    with pytest.raises(D.DepthDeviceError, match="serial NOPE not found"):
        D.Kinect2Source(serial="NOPE")
    monkeypatch.setitem(sys.modules, "pylibfreenect2", fake_pylibfreenect2(n_devices=0))
    with pytest.raises(D.DepthDeviceError, match="no Kinect v2 found"):
        D.Kinect2Source()


@pytest.mark.parametrize("kind,module,extra", [("kinect", "pylibfreenect2", "kinect"), ("realsense", "pyrealsense2", "realsense")])
def test_missing_driver_names_the_extra(monkeypatch, kind, module, extra):
    monkeypatch.setitem(sys.modules, module, None)  # import fails
    with pytest.raises(D.DepthDriverMissing, match=rf"pip install avatarbooth\[{extra}\]"):
        D.open_depth_source(kind)
    assert (D.list_kinect() if kind == "kinect" else D.list_realsense()) == []


# --- the depth nodes ----------------------------------------------------------------------------
@pytest.fixture
def station(tmp_path):
    K = intrinsics(12790.0, (3456, 5184))
    R, t = look_at(np.array([0, 1.8, 2.0]), np.array([0, 1.65, 0]))
    calib = Calibration({"c1": Camera((3456, 5184), K, np.zeros(5), R, t, "A"), "c2": Camera((3456, 5184), K, np.zeros(5), R, t, "B")},
                        depth_camera_from_factory(KINECT2_FACTORY, serial="KIN000"))
    calib.save(tmp_path / "calibration.json")
    (tmp_path / "background.png").write_bytes(encode_depth_png(np.full((424, 512), 3000, np.uint16)))
    return tmp_path


@pytest.mark.parametrize("impl", ["kinect", "realsense"])
def test_depth_node_writes_store_then_publishes(monkeypatch, station, impl):
    from avatarbooth.messages import Trigger
    from avatarbooth.runtime.testing import InlineNode

    monkeypatch.setitem(sys.modules, "pylibfreenect2", fake_pylibfreenect2())
    monkeypatch.setitem(sys.modules, "pyrealsense2", fake_pyrealsense2())
    if impl == "kinect":
        from avatarbooth.nodes.depth_grabber.kinect import DepthGrabberKinect as cls
    else:
        from avatarbooth.nodes.depth_grabber.realsense import DepthGrabberRealSense as cls
    node = InlineNode(cls, {"calibration": str(station / "calibration.json")})
    store = station / "captures" / "c-1"
    t0 = time.time()
    frame = node.run({"Trigger": Trigger(subject="s", requested_at=t0, store_dir=str(store))})[0]
    assert frame.depth.shape == (424, 512) and frame.depth.dtype == np.uint16
    assert (frame.background == 3000).all() and frame.depth_camera["image_size"] == [512, 424]
    assert np.array_equal(decode_depth_png((store / "depth.png").read_bytes()), frame.depth)
    assert (store / "background.png").is_file() and Calibration.load(store / "calibration.json").depth.serial == "KIN000"
    timing = json.loads((store / "depth_timing.json").read_text())
    assert timing["frame_time"] >= t0 and timing["device"] == impl
    node.close()


def test_depth_node_setup_fails_fast(monkeypatch, station):
    from avatarbooth.nodes.depth_grabber.kinect import DepthGrabberKinect

    monkeypatch.setitem(sys.modules, "pylibfreenect2", None)
    with pytest.raises(RuntimeError, match=r"depth_grabber \(kinect\).*pip install avatarbooth\[kinect\]"):
        DepthGrabberKinect({"calibration": str(station / "calibration.json")}).setup()
    monkeypatch.setitem(sys.modules, "pylibfreenect2", fake_pylibfreenect2())
    (station / "background.png").unlink()
    with pytest.raises(RuntimeError, match="calibrate background"):
        DepthGrabberKinect({"calibration": str(station / "calibration.json")}).setup()


# --- avatarbooth devices ------------------------------------------------------------------------
def _cli(*args, timeout=90):
    return subprocess.run([sys.executable, "-m", "avatarbooth.cli", *args], capture_output=True, text=True, timeout=timeout)


def test_devices_json_lists_nothing_without_devices():
    p = _cli("devices", "--json")
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    assert set(out) == {"cameras", "depth", "camera_stanza"} and isinstance(out["cameras"], list) and isinstance(out["depth"], list)
    if not out["cameras"]:
        assert out["camera_stanza"] == ""   # a launch-file stanza only for cameras found


def test_devices_json_with_simulated_cameras(tmp_path):
    (tmp_path / "c1.jpg").write_bytes(b"\xff\xd8one\xff\xd9")
    (tmp_path / "c2.jpg").write_bytes(b"\xff\xd8two\xff\xd9")
    out = json.loads(_cli("devices", "--json", "--sim", str(tmp_path)).stdout)
    assert sorted(c["serial"] for c in out["cameras"]) == ["SIM-C1", "SIM-C2"]
    assert all(c["model"] == "Canon EOS 60D" and c["battery_percent"] == 100 for c in out["cameras"])


def test_check_names_every_missing_device(station, repo_root, monkeypatch):
    launch = repo_root / "launch" / "station.yaml"
    (station / "station").mkdir()
    for f in ("calibration.json", "background.png"):
        (station / f).rename(station / "station" / f)
    monkeypatch.chdir(station)
    monkeypatch.setitem(sys.modules, "pylibfreenect2", None)
    from avatarbooth.devices.preflight import missing_devices_in_file
    from avatarbooth.devices.sim_camera import SimulatedBus

    problems = missing_devices_in_file(launch, usb_backend=SimulatedBus([]))
    text = "\n".join(problems)
    assert len(problems) == 2
    assert "camera c1 (serial A) not found on USB" in text and "camera c2 (serial B) not found on USB" in text
    assert "pip install avatarbooth[kinect]" in text
