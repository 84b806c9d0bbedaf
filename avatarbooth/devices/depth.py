"""Depth sensors of the station (paper §3: a Kinect v2 for the whole body; RealSense as a substitute).

Both adapters deliver the DESIGN depth map: (424, 512) uint16 millimetres, 0 = no reading, in the
depth camera intrinsics of ``calibration.json``. A Kinect v2 frame already is that; a RealSense
frame is resampled into those intrinsics (:func:`resample_depth`: same optical centre, another
pinhole, nearest neighbour so no depth is invented across silhouette edges).

Drivers are optional extras, imported lazily: ``pip install avatarbooth[realsense]``
(pyrealsense2) and ``pip install avatarbooth[kinect]`` (pylibfreenect2, which needs libfreenect2
built on the machine). A missing driver raises :class:`DepthDriverMissing` naming the extra.
"""
from __future__ import annotations

import importlib
import time

import numpy as np

DEPTH_SIZE = (512, 424)  # (width, height)


class DepthDriverMissing(RuntimeError):
    """The Python driver of a depth sensor is not installed."""


class DepthDeviceError(RuntimeError):
    """No sensor, or the sensor failed; the message says what to check."""


def _import(module: str, extra: str, what: str):
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise DepthDriverMissing(f"{what} needs the `{module}` driver, which is not installed ({exc}); "
                                 f"install it with `pip install avatarbooth[{extra}]`") from None


# --- pure functions ----------------------------------------------------------------------------
def resample_depth(depth_mm: np.ndarray, K_src: np.ndarray, K_dst: np.ndarray,
                   size_dst: tuple[int, int] = DEPTH_SIZE) -> np.ndarray:
    """Re-project a depth map into other pinhole intrinsics of the same camera (same centre and axes).

    z is unchanged by a change of intrinsics, so every destination pixel takes the depth of the
    source pixel its ray hits: u_s = fx_s (u - cx_d) / fx_d + cx_s (same for v). Rays outside
    the source image read 0 (no data).

    Args:
        depth_mm: (H_s, W_s) uint16 millimetres.
        K_src, K_dst: (3, 3) intrinsics of the source frame and of the wanted frame.
        size_dst: (width, height) of the wanted frame.
    Returns:
        (height, width) uint16 millimetres.
    """
    import cv2

    w, h = size_dst
    u, v = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    mx = (K_src[0, 0] * (u - K_dst[0, 2]) / K_dst[0, 0] + K_src[0, 2]).astype(np.float32)
    my = (K_src[1, 1] * (v - K_dst[1, 2]) / K_dst[1, 1] + K_src[1, 2]).astype(np.float32)
    src = np.ascontiguousarray(depth_mm, dtype=np.uint16)
    return cv2.remap(src, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def to_millimetres(raw: np.ndarray, scale_m: float) -> np.ndarray:
    """Sensor units times ``scale_m`` metres/unit -> uint16 mm (saturating; 0 stays 0)."""
    mm = np.rint(np.asarray(raw, np.float64) * (scale_m * 1000.0))
    return np.clip(mm, 0, 65535).astype(np.uint16)


# --- RealSense ---------------------------------------------------------------------------------
def list_realsense() -> list[dict]:
    """Attached RealSense devices ([] when none or when pyrealsense2 is not installed)."""
    try:
        rs = importlib.import_module("pyrealsense2")
    except ImportError:
        return []
    out = []
    try:
        for d in rs.context().query_devices():
            info = lambda k: d.get_info(k) if d.supports(k) else ""  # noqa: E731
            out.append({"kind": "realsense", "name": info(rs.camera_info.name),
                        "serial": info(rs.camera_info.serial_number), "firmware": info(rs.camera_info.firmware_version),
                        "usb": info(rs.camera_info.usb_type_descriptor)})
    except Exception as exc:  # noqa: BLE001 - a broken librealsense install must not break `devices`
        out.append({"kind": "realsense", "error": str(exc)})
    return out


class RealSenseSource:
    """A RealSense depth stream delivering frames in the station's depth intrinsics.

    Args:
        K_dst: (3, 3) target intrinsics (calibration.json ``depth.K``); None = the sensor's own.
        serial: which device ("" = the first); stream: (width, height, fps) of the depth stream.
    """

    def __init__(self, serial: str = "", K_dst: np.ndarray | None = None, size_dst=DEPTH_SIZE,
                 stream=(848, 480, 30), timeout_ms: int = 2000):
        rs = _import("pyrealsense2", "realsense", "the RealSense depth grabber")
        self.rs = rs
        devices = list_realsense()
        if not devices or "error" in devices[0]:
            raise DepthDeviceError("no RealSense camera found: check it is plugged into a USB 3 port "
                                   + (f"({devices[0]['error']})" if devices else ""))
        if serial and serial not in [d.get("serial") for d in devices]:
            raise DepthDeviceError(f"RealSense serial {serial} not found (attached: {[d.get('serial') for d in devices]}); "
                                   "fix depth serial in the launch file")
        self.serial = serial or devices[0]["serial"]
        self.pipe = rs.pipeline()
        cfg = rs.config()
        cfg.enable_device(self.serial)
        cfg.enable_stream(rs.stream.depth, int(stream[0]), int(stream[1]), rs.format.z16, int(stream[2]))
        try:
            profile = self.pipe.start(cfg)
        except RuntimeError as exc:
            raise DepthDeviceError(f"RealSense {self.serial} would not start streaming ({exc}); "
                                   "replug it or close other programs using it") from None
        self.scale_m = float(profile.get_device().first_depth_sensor().get_depth_scale())
        intr = profile.get_stream(rs.stream.depth).as_video_stream_profile().get_intrinsics()
        self.K_src = np.array([[intr.fx, 0, intr.ppx], [0, intr.fy, intr.ppy], [0, 0, 1.0]])
        self.src_size = (int(intr.width), int(intr.height))
        self.src_dist = list(intr.coeffs)[:5]
        self.K_dst = self.K_src if K_dst is None else np.asarray(K_dst, float)
        self.size_dst = tuple(size_dst)
        self.timeout_ms = int(timeout_ms)

    def set_target(self, K_dst: np.ndarray) -> None:
        """Deliver frames in these (3, 3) intrinsics from now on."""
        self.K_dst = np.asarray(K_dst, float)

    def factory_intrinsics(self) -> dict:
        """The sensor's own (factory-calibrated) depth intrinsics of its stream."""
        K = self.K_src
        return {"image_size": list(self.src_size), "fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2],
                "dist": (list(self.src_dist) + [0.0] * 5)[:5]}

    def grab(self) -> tuple[np.ndarray, float]:
        """One frame: ((424, 512) uint16 mm in the target intrinsics, wall time of the frame)."""
        try:
            frames = self.pipe.wait_for_frames(self.timeout_ms)
        except RuntimeError as exc:
            raise DepthDeviceError(f"RealSense {self.serial} sent no frame within {self.timeout_ms} ms ({exc}); "
                                   "check its USB cable") from None
        wall = time.time()
        depth = frames.get_depth_frame()
        mm = to_millimetres(np.asanyarray(depth.get_data()), self.scale_m)
        return resample_depth(mm, self.K_src, self.K_dst, self.size_dst), wall

    def close(self) -> None:
        try:
            self.pipe.stop()
        except Exception:  # noqa: BLE001
            pass


# --- Kinect v2 (libfreenect2) ------------------------------------------------------------------
def list_kinect() -> list[dict]:
    """Attached Kinect v2 sensors ([] when none or when pylibfreenect2 is not installed)."""
    try:
        f2 = importlib.import_module("pylibfreenect2")
    except ImportError:
        return []
    try:
        fn = f2.Freenect2()
        return [{"kind": "kinect2", "name": "Kinect v2", "serial": _text(fn.getDeviceSerialNumber(i))}
                for i in range(fn.enumerateDevices())]
    except Exception as exc:  # noqa: BLE001
        return [{"kind": "kinect2", "error": str(exc)}]


def _text(s) -> str:
    return s.decode() if isinstance(s, (bytes, bytearray)) else str(s)


def _pipeline(f2, name: str):
    order = {"opengl": ["OpenGLPacketPipeline", "CpuPacketPipeline"], "opencl": ["OpenCLPacketPipeline", "CpuPacketPipeline"],
             "cpu": ["CpuPacketPipeline"]}.get(name, ["OpenGLPacketPipeline", "OpenCLPacketPipeline", "CpuPacketPipeline"])
    for cls in order:
        if hasattr(f2, cls):
            try:
                return getattr(f2, cls)()
            except Exception:  # noqa: BLE001 - no GPU: try the next
                continue
    raise DepthDeviceError("libfreenect2 offers no packet pipeline (OpenGL, OpenCL or CPU); rebuild libfreenect2")


class Kinect2Source:
    """A Kinect v2 depth stream through pylibfreenect2: (424, 512) float mm -> uint16 mm.

    The frame is the sensor's own 512x424 image; ``K_dst`` (the calibration's depth K) is used
    to resample only if it differs from the factory intrinsics by more than ``resample_tol_px``.
    libfreenect2 delivers every image mirrored left-right (OpenKinect/libfreenect2 issue #172; its
    IR intrinsics describe that mirrored image); with ``unmirror`` (default) the frame is flipped
    back to a true pinhole view and the factory intrinsics follow (cx -> 511 - cx, p2 -> -p2).
    """

    def __init__(self, serial: str = "", K_dst: np.ndarray | None = None, pipeline: str = "auto",
                 timeout_ms: int = 2000, resample_tol_px: float = 0.5, unmirror: bool = True):
        f2 = _import("pylibfreenect2", "kinect", "the Kinect v2 depth grabber")
        self.f2 = f2
        self.fn = f2.Freenect2()
        n = self.fn.enumerateDevices()
        if n == 0:
            raise DepthDeviceError("no Kinect v2 found: check its power supply and that it is on a USB 3 port")
        serials = [_text(self.fn.getDeviceSerialNumber(i)) for i in range(n)]
        if serial and serial not in serials:
            raise DepthDeviceError(f"Kinect v2 serial {serial} not found (attached: {serials}); fix depth serial in the launch file")
        self.serial = serial or serials[0]
        self.device = self.fn.openDevice(self.serial, pipeline=_pipeline(f2, pipeline))
        self.listener = f2.SyncMultiFrameListener(f2.FrameType.Ir | f2.FrameType.Depth)
        self.device.setIrAndDepthFrameListener(self.listener)
        self.device.startStreams(rgb=False, depth=True)
        ir = self.device.getIrCameraParams()
        self.unmirror = bool(unmirror)
        cx, p2 = (511.0 - float(ir.cx), -float(ir.p2)) if self.unmirror else (float(ir.cx), float(ir.p2))
        self.params = {"image_size": [512, 424], "fx": float(ir.fx), "fy": float(ir.fy), "cx": cx,
                       "cy": float(ir.cy), "dist": [float(ir.k1), float(ir.k2), float(ir.p1), p2, float(ir.k3)]}
        self.K_src = np.array([[ir.fx, 0, cx], [0, ir.fy, ir.cy], [0, 0, 1.0]], float)
        self.resample_tol_px = resample_tol_px
        self.set_target(self.K_src if K_dst is None else K_dst)
        self.timeout_ms = int(timeout_ms)

    def set_target(self, K_dst: np.ndarray) -> None:
        """Deliver frames in these (3, 3) intrinsics (resampled only if they differ from the factory ones)."""
        self.K_dst = np.asarray(K_dst, float)
        self.resample = float(np.abs(self.K_dst - self.K_src).max()) > self.resample_tol_px

    def factory_intrinsics(self) -> dict:
        return dict(self.params)

    def grab(self) -> tuple[np.ndarray, float]:
        try:
            try:
                frames = self.listener.waitForNewFrame(self.timeout_ms)
            except TypeError:  # older pylibfreenect2: no timeout argument
                frames = self.listener.waitForNewFrame()
        except Exception as exc:  # noqa: BLE001
            raise DepthDeviceError(f"Kinect v2 {self.serial} sent no frame ({exc}); check its USB 3 cable and power") from None
        if not frames:
            raise DepthDeviceError(f"Kinect v2 {self.serial} sent no frame within {self.timeout_ms} ms; check its USB 3 cable")
        wall = time.time()
        try:
            arr = np.asarray(frames["depth"].asarray(np.float32), dtype=np.float32).reshape(424, 512).copy()
        finally:
            self.listener.release(frames)
        mm = np.clip(np.rint(np.nan_to_num(arr, nan=0.0, posinf=0.0, neginf=0.0)), 0, 65535).astype(np.uint16)
        if self.unmirror:
            mm = np.ascontiguousarray(mm[:, ::-1])
        if self.resample:
            mm = resample_depth(mm, self.K_src, self.K_dst, DEPTH_SIZE)
        return mm, wall

    def close(self) -> None:
        try:
            self.device.stop()
            self.device.close()
        except Exception:  # noqa: BLE001
            pass


class SimulatedDepthSource:
    """A stand-in sensor serving a recording's ``depth.png`` (for a station demo without hardware)."""

    def __init__(self, serial: str = "", K_dst: np.ndarray | None = None, recording: str = "", **_):
        from pathlib import Path

        from avatarbooth.recording import decode_depth_png

        path = Path(recording) / "depth.png"
        if not path.is_file():
            raise DepthDeviceError(f"simulated depth sensor: {path} not found; set `simulate` to a capture folder")
        self.frame = decode_depth_png(path.read_bytes(), str(path))
        self.serial = serial or "SIM-DEPTH"
        self.K_dst = K_dst

    def set_target(self, K_dst) -> None:
        self.K_dst = K_dst

    def factory_intrinsics(self) -> dict:
        return dict(__import__("avatarbooth.devices.calibrate", fromlist=["KINECT2_FACTORY"]).KINECT2_FACTORY)

    def grab(self) -> tuple[np.ndarray, float]:
        return self.frame.copy(), time.time()

    def close(self) -> None:
        pass


def _sdk_source(name: str):
    """A source class of ``depth_sdk`` (Orbbec, Azure Kinect), imported when first opened."""
    def make(**kw):
        from avatarbooth.devices import depth_sdk

        return getattr(depth_sdk, name)(**kw)
    return make


SOURCES = {"realsense": RealSenseSource, "kinect": Kinect2Source, "kinect2": Kinect2Source, "sim": SimulatedDepthSource,
           "orbbec": _sdk_source("OrbbecSource"), "azure-kinect": _sdk_source("AzureKinectSource")}


def open_depth_source(kind: str, serial: str = "", K_dst: np.ndarray | None = None, recorded: str = "", **kw):
    """A depth source by kind ("realsense" | "kinect" | "orbbec" | "azure-kinect"); ``recorded`` = a
    recorded SDK frame (orbbec, azure-kinect) replayed through the same decode path.
    Raises DepthDriverMissing / DepthDeviceError."""
    if kind not in SOURCES:
        raise ValueError(f"unknown depth device {kind!r}; use one of {sorted(set(SOURCES) - {'kinect2'})}")
    if recorded:
        from avatarbooth.devices.recorded_sdk import open_recorded_source

        try:
            return open_recorded_source(kind, recorded, serial=serial, K_dst=K_dst, **kw)
        except ValueError as exc:
            raise DepthDeviceError(str(exc)) from None
    return SOURCES[kind](serial=serial, K_dst=K_dst, **kw)


def list_depth_devices() -> list[dict]:
    from avatarbooth.devices.depth_sdk import list_k4a, list_orbbec

    return list_realsense() + list_kinect() + list_orbbec() + list_k4a()
