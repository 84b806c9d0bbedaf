"""Recorded depth-SDK frames: files written in each SDK's native layout and read back as objects with
the SDK's attribute names, so a recording replays through the backend's real decode path
(``depth_sdk.decode_orbbec_frames`` / ``decode_k4a_capture``) on a machine without the sensor.

A recording is two files beside each other: ``NAME.npz`` (``depth``: the raw Y16 frame, (H, W)
uint16 in SDK units; optional ``colour``: RGB888 for Orbbec, BGRA for Azure Kinect) and
``NAME.json`` (which SDK, serial, firmware and the SDK's intrinsics structure - pyorbbecsdk's
OBCameraParam ``depth_intrinsic {fx fy cx cy width height}`` / ``depth_distortion {k1..k6 p1 p2}``
and depth scale; pyk4a's depth ``camera_matrix`` and 8 ``distortion`` coefficients).

:func:`synthetic_room_depth` renders the floor and back wall of an empty booth seen by a tilted
sensor, from which ``tools/make_depth_fixtures.py`` writes the test recordings.
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np


def synthetic_room_depth(K: np.ndarray, size: tuple[int, int], height_m: float, tilt_deg: float,
                         wall_m: float) -> np.ndarray:
    """Depth along the optical axis (mm, float) of a floor and a back wall seen by a pinhole camera.

    The camera is ``height_m`` above the floor, pitched by ``tilt_deg`` (+ = up), and the wall is
    ``wall_m`` in front of it, perpendicular to the floor. In camera coordinates (x right, y down,
    z forward) the floor's up normal is n = (0, -cos t, sin t) and the wall's normal b = (0, sin t,
    cos t); the ray d = ((u - cx)/fx, (v - cy)/fy, 1) meets the floor at depth -h / (n.d) and the
    wall at W / (b.d); the nearer positive hit is kept, 0 where the ray meets neither.
    Returns (H, W) float64 millimetres for size = (W, H)."""
    w, h = size
    t = math.radians(tilt_deg)
    u, v = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    dx, dy = (u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1]
    nd = -math.cos(t) * dy + math.sin(t)
    bd = math.sin(t) * dy + math.cos(t)
    with np.errstate(divide="ignore", invalid="ignore"):
        floor = np.where(nd < 0, -height_m / nd, np.inf)
        wall = np.where(bd > 0, wall_m / bd, np.inf)
    z = np.minimum(floor, wall)
    return np.where(np.isfinite(z), z * 1000.0, 0.0)


def write_recording(stem: str | Path, depth_raw: np.ndarray, meta: dict, colour: np.ndarray | None = None) -> tuple[Path, Path]:
    """``stem``.npz (raw frame, compressed) and ``stem``.json (``meta``); returns both paths."""
    stem = Path(stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    arrays = {"depth": np.ascontiguousarray(depth_raw, dtype="<u2")}
    if colour is not None:
        arrays["colour"] = np.ascontiguousarray(colour, np.uint8)
    np.savez_compressed(stem.with_suffix(".npz"), **arrays)
    stem.with_suffix(".json").write_text(json.dumps(meta, indent=2) + "\n")
    return stem.with_suffix(".npz"), stem.with_suffix(".json")


def read_recording(path: str | Path, sdk: str) -> tuple[dict, dict]:
    """(arrays, meta) of a recording given as its .npz, .json or stem; the error names the file."""
    stem = Path(path)
    stem = stem.with_suffix("") if stem.suffix in (".npz", ".json") else stem
    npz, js = stem.with_suffix(".npz"), stem.with_suffix(".json")
    for f in (npz, js):
        if not f.is_file():
            raise ValueError(f"recorded {sdk} frame: {f} not found; give the .npz of a recording written by "
                             "tools/make_depth_fixtures.py (with its .json beside it)")
    meta = json.loads(js.read_text())
    if meta.get("sdk") != sdk:
        raise ValueError(f"{js} is a {meta.get('sdk')!r} recording, not {sdk!r}; use the matching --device")
    with np.load(npz) as z:
        arrays = {k: z[k] for k in z.files}
    return arrays, meta


# --- pyorbbecsdk ------------------------------------------------------------------------------
class _OrbbecVideoFrame:
    def __init__(self, data: np.ndarray, fmt: str, scale: float = 1.0, timestamp_us: int = 0):
        self._data, self._fmt, self._scale, self._ts = data, fmt, scale, timestamp_us

    def get_width(self) -> int:
        return int(self._data.shape[1])

    def get_height(self) -> int:
        return int(self._data.shape[0])

    def get_data(self) -> bytes:
        return self._data.tobytes()

    def get_format(self) -> str:
        return f"OBFormat.{self._fmt}"

    def get_depth_scale(self) -> float:
        return self._scale

    def get_timestamp_us(self) -> int:
        return self._ts


class _OrbbecFrameSet:
    def __init__(self, depth, colour):
        self._depth, self._colour = depth, colour

    def get_depth_frame(self):
        return self._depth

    def get_color_frame(self):
        return self._colour


class RecordedOrbbecPipeline:
    """A pyorbbecsdk ``Pipeline`` replaying one recorded frame set: ``get_camera_param()`` and
    ``wait_for_frames(timeout_ms)`` as the SDK names them."""

    def __init__(self, path: str | Path):
        arrays, meta = read_recording(path, "pyorbbecsdk")
        self.serial, self.firmware = meta.get("serial", ""), meta.get("firmware", "")
        self.aligned_to_colour = bool(meta.get("aligned_to_colour", False))
        cp = meta["camera_param"]
        self._param = SimpleNamespace(**{k: SimpleNamespace(**v) for k, v in cp.items()})
        self._depth = _OrbbecVideoFrame(arrays["depth"], meta.get("format", "Y16"), float(meta["depth_scale"]),
                                        int(meta.get("timestamp_us", 0)))
        self._colour = _OrbbecVideoFrame(arrays["colour"], "RGB") if "colour" in arrays else None

    def get_camera_param(self):
        return self._param

    def wait_for_frames(self, timeout_ms: int):
        return _OrbbecFrameSet(self._depth, self._colour)

    def stop(self) -> None:
        pass


# --- pyk4a ------------------------------------------------------------------------------------
class _K4ACalibration:
    def __init__(self, depth: dict):
        self._K = np.asarray(depth["camera_matrix"], float)
        self._dist = np.asarray(depth["distortion"], float)

    def get_camera_matrix(self, camera) -> np.ndarray:
        return self._K.copy()

    def get_distortion_coefficients(self, camera) -> np.ndarray:
        return self._dist.copy()


class RecordedK4ADevice:
    """A pyk4a ``PyK4A`` replaying one recorded capture: ``serial``, ``calibration`` and
    ``get_capture(timeout=...)`` whose capture has ``depth``, ``transformed_color`` and
    ``depth_timestamp_usec``."""

    calibration_type = "DEPTH"

    def __init__(self, path: str | Path):
        arrays, meta = read_recording(path, "pyk4a")
        self.serial = meta.get("serial", "")
        self.depth_mode = meta.get("depth_mode", "")
        self.calibration = _K4ACalibration(meta["calibration"]["depth"])
        self._capture = SimpleNamespace(depth=arrays["depth"], transformed_color=arrays.get("colour"),
                                        depth_timestamp_usec=int(meta.get("depth_timestamp_usec", 0)))

    def get_capture(self, timeout: int = -1):
        return self._capture

    def stop(self) -> None:
        pass


def open_recorded_source(kind: str, path: str | Path, serial: str = "", K_dst=None, **kw):
    """An OrbbecSource / AzureKinectSource whose SDK object is a recorded one (same decode path)."""
    from avatarbooth.devices.depth_sdk import AzureKinectSource, OrbbecSource

    if kind == "orbbec":
        pipe = RecordedOrbbecPipeline(path)
        return OrbbecSource(serial=serial or pipe.serial, K_dst=K_dst, align=pipe.aligned_to_colour, pipeline=pipe,
                            timeout_ms=kw.get("timeout_ms", 2000))
    if kind == "azure-kinect":
        dev = RecordedK4ADevice(path)
        return AzureKinectSource(serial=serial or dev.serial, K_dst=K_dst, device=dev, calibration_type=dev.calibration_type,
                                 timeout_ms=kw.get("timeout_ms", 2000))
    raise ValueError(f"no recorded-frame reader for depth device {kind!r}; use orbbec or azure-kinect")
