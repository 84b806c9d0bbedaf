"""Today's time-of-flight depth sensors: Orbbec Femto (pyorbbecsdk) and Azure Kinect (pyk4a) (paper §3).

Both deliver the station's DepthFrame like ``depth.py``'s RealSense and Kinect v2 adapters: a
(424, 512) uint16 millimetre map (0 = no reading) in the calibration's depth intrinsics, resampled
from the sensor's own pinhole (:func:`avatarbooth.devices.depth.resample_depth`), with the sensor's
factory intrinsics, its depth scale and, when the SDK registers it, the colour image in the depth
geometry.

Each backend has one pure *decode* function turning the SDK's frame objects into a
:class:`DecodedDepth` - :func:`decode_orbbec_frames` (``pyorbbecsdk`` FrameSet + OBCameraParam:
Y16 depth, ``get_depth_scale()`` millimetres per unit, intrinsics ``fx fy cx cy width height``,
distortion ``k1..k6 p1 p2``) and :func:`decode_k4a_capture` (``pyk4a`` PyK4ACapture + Calibration:
``depth`` uint16 mm, ``transformed_color`` BGRA registered to depth, ``get_camera_matrix`` /
``get_distortion_coefficients`` of the depth camera). The sources open the device, feed the
decode function and resample; ``recorded_sdk.py`` replays recorded frames through the same decode.

Drivers are optional extras: ``pip install avatarbooth[orbbec]`` (pyorbbecsdk) and
``pip install avatarbooth[azure-kinect]`` (pyk4a, which needs Microsoft's Azure Kinect Sensor SDK
libraries, ``libk4a``, on the machine).
"""
from __future__ import annotations

import importlib
import time
from dataclasses import dataclass

import numpy as np

from avatarbooth.devices.depth import (DEPTH_SIZE, DepthDeviceError, _import, resample_depth,
                                       to_millimetres)


@dataclass
class DecodedDepth:
    """One sensor frame in the sensor's own geometry.

    depth_mm: (H, W) uint16 millimetres; K: (3, 3) pinhole of that frame; dist: [k1, k2, p1, p2, k3];
    depth_scale_mm: millimetres per raw unit; colour: (H, W, 3) uint8 RGB registered to the depth
    pixels, or None; timestamp_us: the device's frame time (microseconds, device clock)."""

    depth_mm: np.ndarray
    K: np.ndarray
    dist: list
    depth_scale_mm: float
    colour: np.ndarray | None = None
    timestamp_us: int = 0

    def intrinsics(self) -> dict:
        """{image_size, fx, fy, cx, cy, dist} as calibration.json's depth camera takes them."""
        h, w = self.depth_mm.shape
        return {"image_size": [int(w), int(h)], "fx": float(self.K[0, 0]), "fy": float(self.K[1, 1]),
                "cx": float(self.K[0, 2]), "cy": float(self.K[1, 2]), "dist": [float(v) for v in self.dist]}


def _pinhole(fx, fy, cx, cy) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], float)


# --- Orbbec (pyorbbecsdk) ---------------------------------------------------------------------
def decode_orbbec_frames(frames, camera_param, aligned_to_colour: bool = False) -> DecodedDepth:
    """pyorbbecsdk FrameSet + OBCameraParam -> DecodedDepth.

    The depth frame is Y16 (``get_data()`` bytes, ``get_width()`` x ``get_height()``) in units of
    ``get_depth_scale()`` mm. Its pinhole is ``camera_param.depth_intrinsic`` - or
    ``rgb_intrinsic`` when the SDK aligned depth to colour (``aligned_to_colour``; then the colour
    frame, RGB888 or MJPG, is registered to the depth pixels and returned)."""
    depth = frames.get_depth_frame()
    if depth is None:
        raise DepthDeviceError("the Orbbec sensor sent a frame set without depth")
    w, h = int(depth.get_width()), int(depth.get_height())
    raw = np.frombuffer(bytes(depth.get_data()), dtype="<u2")
    if raw.size != w * h:
        raise DepthDeviceError(f"Orbbec depth frame has {raw.size} values for {w}x{h}: not a Y16 frame; "
                               "select a Y16 depth profile")
    scale_mm = float(depth.get_depth_scale())
    mm = to_millimetres(raw.reshape(h, w), scale_mm / 1000.0)
    intr = camera_param.rgb_intrinsic if aligned_to_colour else camera_param.depth_intrinsic
    dis = camera_param.rgb_distortion if aligned_to_colour else camera_param.depth_distortion
    if (int(intr.width), int(intr.height)) != (w, h):
        raise DepthDeviceError(f"Orbbec intrinsics are for {intr.width}x{intr.height} but the depth frame is {w}x{h}")
    colour = None
    if aligned_to_colour:
        colour = _orbbec_colour(frames.get_color_frame(), (w, h))
    return DecodedDepth(mm, _pinhole(intr.fx, intr.fy, intr.cx, intr.cy),
                        [float(dis.k1), float(dis.k2), float(dis.p1), float(dis.p2), float(dis.k3)], scale_mm,
                        colour, int(depth.get_timestamp_us()) if hasattr(depth, "get_timestamp_us") else 0)


def _orbbec_colour(frame, size) -> np.ndarray | None:
    """An Orbbec colour frame (RGB888 or MJPG) -> (H, W, 3) uint8 RGB; None when absent or another format."""
    if frame is None:
        return None
    w, h = int(frame.get_width()), int(frame.get_height())
    data = np.frombuffer(bytes(frame.get_data()), np.uint8)
    fmt = str(frame.get_format()).rsplit(".", 1)[-1].upper()
    if fmt == "RGB" and data.size == w * h * 3:
        rgb = data.reshape(h, w, 3)
    elif fmt == "MJPG":
        import cv2

        bgr = cv2.imdecode(data, cv2.IMREAD_COLOR)
        if bgr is None:
            return None
        rgb = bgr[:, :, ::-1]
    else:
        return None
    return np.ascontiguousarray(rgb) if (w, h) == tuple(size) else None


def list_orbbec() -> list[dict]:
    """Attached Orbbec sensors with name, serial, firmware ([] when none or pyorbbecsdk is absent)."""
    try:
        ob = importlib.import_module("pyorbbecsdk")
    except ImportError:
        return []
    out = []
    try:
        devices = ob.Context().query_devices()
        for i in range(devices.get_count()):
            info = devices.get_device_by_index(i).get_device_info()
            out.append({"kind": "orbbec", "name": info.get_name(), "serial": info.get_serial_number(),
                        "firmware": info.get_firmware_version()})
    except Exception as exc:  # noqa: BLE001 - a broken SDK install must not break `devices`
        out.append({"kind": "orbbec", "error": str(exc)})
    return out


def attached_serials(found: list[dict], serial: str, name: str, device: str, advice: str) -> list[str]:
    """The serials of the attached sensors (``found``: a ``list_*`` answer, whose first row holds an
    ``error`` when the SDK saw none); DepthDeviceError saying what to check when none is attached,
    or when the launch file's ``serial`` is not among them."""
    if not found or "error" in found[0]:
        raise DepthDeviceError(f"no {device} found: {advice} " + (f"({found[0]['error']})" if found else ""))
    serials = [d["serial"] for d in found]
    if serial and serial not in serials:
        raise DepthDeviceError(f"{name} serial {serial} not found (attached: {serials}); fix depth serial in the launch file")
    return serials


class _ResamplingSource:
    """Shared tail of the SDK sources: deliver the decoded frame in the target intrinsics."""

    def set_target(self, K_dst) -> None:
        """Deliver frames in these (3, 3) intrinsics (512x424) from now on."""
        self.K_dst = None if K_dst is None else np.asarray(K_dst, float)

    def factory_intrinsics(self) -> dict:
        """The sensor's own intrinsics of its depth mode (read from the first frame)."""
        return self.last.intrinsics()

    def grab(self) -> tuple[np.ndarray, float]:
        """One frame: ((424, 512) uint16 mm in the target intrinsics, wall time of the frame)."""
        decoded, wall = self.read()
        self.last = decoded
        if self.K_dst is None:
            return decoded.depth_mm, wall
        return resample_depth(decoded.depth_mm, decoded.K, self.K_dst, self.size_dst), wall

    def registered_colour(self) -> np.ndarray | None:
        """The last frame's colour registered to its depth pixels (RGB, sensor geometry), if any."""
        return self.last.colour


class OrbbecSource(_ResamplingSource):
    """An Orbbec Femto/Astra depth stream (pyorbbecsdk), e.g. Femto Bolt NFOV unbinned 640x576 Y16.

    Args:
        serial: which device ("" = the first); stream: (width, height, fps) of the Y16 depth profile;
        align: have the SDK align depth to colour (hardware D2C) and deliver the registered colour;
        pipeline: an already-made pipeline (a recorded one from ``recorded_sdk``) instead of a device.
    """

    def __init__(self, serial: str = "", K_dst=None, size_dst=DEPTH_SIZE, stream=(640, 576, 15),
                 align: bool = False, timeout_ms: int = 2000, pipeline=None):
        self.timeout_ms, self.align, self.size_dst = int(timeout_ms), bool(align), tuple(size_dst)
        if pipeline is None:
            pipeline, self.serial = self._open(serial, stream)
        else:
            self.serial = serial or getattr(pipeline, "serial", "RECORDED")
        self.pipe = pipeline
        self.camera_param = pipeline.get_camera_param()
        self.set_target(K_dst)
        self.last = self.read()[0]

    def _open(self, serial: str, stream):
        ob = _import("pyorbbecsdk", "orbbec", "the Orbbec depth grabber")
        serials = attached_serials(list_orbbec(), serial, "Orbbec", "Orbbec sensor",
                                   "check its USB 3 cable (and the power supply of a Femto Mega)")
        devices = ob.Context().query_devices()
        device = devices.get_device_by_serial_number(serial or serials[0])
        pipe = ob.Pipeline(device)
        cfg = ob.Config()
        profiles = pipe.get_stream_profile_list(ob.OBSensorType.DEPTH_SENSOR)
        try:
            cfg.enable_stream(profiles.get_video_stream_profile(int(stream[0]), int(stream[1]), ob.OBFormat.Y16, int(stream[2])))
        except Exception:  # noqa: BLE001 - that mode is not offered: the sensor's default depth profile
            cfg.enable_stream(profiles.get_default_video_stream_profile())
        if self.align:
            cfg.enable_stream(pipe.get_stream_profile_list(ob.OBSensorType.COLOR_SENSOR).get_default_video_stream_profile())
            cfg.set_align_mode(ob.OBAlignMode.HW_MODE)
        try:
            pipe.start(cfg)
        except Exception as exc:  # noqa: BLE001
            raise DepthDeviceError(f"Orbbec {serial or serials[0]} would not start streaming ({exc}); "
                                   "replug it or close other programs using it") from None
        return pipe, serial or serials[0]

    def read(self) -> tuple[DecodedDepth, float]:
        frames = self.pipe.wait_for_frames(self.timeout_ms)
        if frames is None:
            raise DepthDeviceError(f"Orbbec {self.serial} sent no frame within {self.timeout_ms} ms; check its USB 3 cable")
        return decode_orbbec_frames(frames, self.camera_param, self.align), time.time()

    def close(self) -> None:
        try:
            self.pipe.stop()
        except Exception:  # noqa: BLE001
            pass


# --- Azure Kinect (pyk4a) ---------------------------------------------------------------------
def decode_k4a_capture(capture, calibration, depth_calibration_type) -> DecodedDepth:
    """pyk4a PyK4ACapture + Calibration -> DecodedDepth.

    ``capture.depth`` is (H, W) uint16 millimetres (depth scale 1 mm); ``capture.transformed_color``
    is the colour image (BGRA) registered to the depth camera, when a colour stream runs.
    The pinhole is ``calibration.get_camera_matrix(DEPTH)``; its Brown-Conrady coefficients
    ``get_distortion_coefficients(DEPTH)`` are [k1, k2, p1, p2, k3, k4, k5, k6]."""
    depth = capture.depth
    if depth is None:
        raise DepthDeviceError("the Azure Kinect sent a capture without depth; is the depth mode OFF or passive IR?")
    depth = np.ascontiguousarray(depth, dtype=np.uint16)
    K = np.asarray(calibration.get_camera_matrix(depth_calibration_type), float).reshape(3, 3)
    d = [float(v) for v in np.asarray(calibration.get_distortion_coefficients(depth_calibration_type)).ravel()]
    colour = None
    try:
        bgra = capture.transformed_color
    except Exception:  # noqa: BLE001 - no colour stream: pyk4a raises when it cannot transform
        bgra = None
    if bgra is not None and np.asarray(bgra).shape[:2] == depth.shape:
        colour = np.ascontiguousarray(np.asarray(bgra)[:, :, 2::-1])
    return DecodedDepth(depth, K, (d + [0.0] * 5)[:5], 1.0, colour, int(getattr(capture, "depth_timestamp_usec", 0) or 0))


def list_k4a() -> list[dict]:
    """Attached Azure Kinects with serial ([] when none or pyk4a is absent). pyk4a does not expose the
    firmware version; the Azure Kinect Viewer or ``AzureKinectFirmwareTool -q`` shows it."""
    try:
        k4a = importlib.import_module("pyk4a")
    except ImportError:
        return []
    out = []
    try:
        for i in range(k4a.connected_device_count()):
            dev = k4a.PyK4A(device_id=i)
            dev.open()
            try:
                out.append({"kind": "azure-kinect", "name": "Azure Kinect DK", "serial": dev.serial,
                            "firmware": "not reported by pyk4a (AzureKinectFirmwareTool -q shows it)"})
            finally:
                dev.close()
    except Exception as exc:  # noqa: BLE001
        out.append({"kind": "azure-kinect", "error": str(exc)})
    return out


K4A_DEPTH_MODES = ("NFOV_2X2BINNED", "NFOV_UNBINNED", "WFOV_2X2BINNED", "WFOV_UNBINNED")


class AzureKinectSource(_ResamplingSource):
    """An Azure Kinect DK depth stream (pyk4a), NFOV unbinned 640x576 by default.

    Args:
        serial: which device ("" = the first); depth_mode: one of K4A_DEPTH_MODES; colour: also run
        the 720p colour camera and deliver it registered to depth; device: an opened device (a
        recorded one from ``recorded_sdk``) instead of the SDK's.
    """

    def __init__(self, serial: str = "", K_dst=None, size_dst=DEPTH_SIZE, depth_mode: str = "NFOV_UNBINNED",
                 colour: bool = False, timeout_ms: int = 2000, device=None, calibration_type=None):
        self.timeout_ms, self.size_dst = int(timeout_ms), tuple(size_dst)
        if device is None:
            device, calibration_type = self._open(serial, depth_mode, colour)
        self.device, self.calibration_type = device, calibration_type
        self.serial = serial or str(getattr(device, "serial", ""))
        self.set_target(K_dst)
        self.last = self.read()[0]

    def _open(self, serial: str, depth_mode: str, colour: bool):
        k4a = _import("pyk4a", "azure-kinect", "the Azure Kinect depth grabber")
        if depth_mode not in K4A_DEPTH_MODES:
            raise DepthDeviceError(f"Azure Kinect depth_mode {depth_mode!r}; use one of {list(K4A_DEPTH_MODES)}")
        serials = attached_serials(list_k4a(), serial, "Azure Kinect", "Azure Kinect",
                                   "check its power supply, its USB 3 cable and that libk4a is installed")
        cfg = k4a.Config(depth_mode=getattr(k4a.DepthMode, depth_mode),
                         color_resolution=k4a.ColorResolution.RES_720P if colour else k4a.ColorResolution.OFF,
                         synchronized_images_only=bool(colour))
        dev = k4a.PyK4A(cfg, device_id=serials.index(serial) if serial else 0)
        try:
            dev.start()
        except Exception as exc:  # noqa: BLE001
            raise DepthDeviceError(f"Azure Kinect {serial or serials[0]} would not start ({exc}); replug it or close "
                                   "the Azure Kinect Viewer") from None
        return dev, k4a.CalibrationType.DEPTH

    def read(self) -> tuple[DecodedDepth, float]:
        try:
            capture = self.device.get_capture(timeout=self.timeout_ms)
        except Exception as exc:  # noqa: BLE001 - pyk4a raises K4ATimeoutException
            raise DepthDeviceError(f"Azure Kinect {self.serial} sent no frame within {self.timeout_ms} ms ({exc}); "
                                   "check its USB 3 cable and power") from None
        return decode_k4a_capture(capture, self.device.calibration, self.calibration_type), time.time()

    def close(self) -> None:
        try:
            self.device.stop()
        except Exception:  # noqa: BLE001
            pass
