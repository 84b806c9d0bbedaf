"""Camera geometry of the station (paper §3, DESIGN.md "The station" and "Recording format").

Station frame: right-handed, metres, origin on the floor at the subject's mark, +y up, +z toward
the cameras, +x to the subject's left. A camera maps a station point by ``x_cam = R @ x + t``
(OpenCV convention: camera +z forward, +x right, +y down in the image) and projects with ``K``
and the distortion ``dist = [k1, k2, p1, p2, k3]``. Pixel coordinates are 0-based with (0, 0) the
centre of the top-left pixel of the EXIF-oriented image.

``calibration.json`` is ``{"version": 1, "cameras": {"c1": CAM, "c2": CAM}, "depth": CAM}`` with
``CAM = {"image_size": [w, h], "K": 3x3, "dist": [5], "R": 3x3, "t": [3], "serial": str}``.
"""
from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

CALIBRATION_VERSION = 1
STEREO_NAMES = ("c1", "c2")


#: the longest image side a calibration may declare, in pixels (a DSLR is ~6000; more is a corrupt file)
MAX_IMAGE_SIDE = 100_000


class CalibrationError(ValueError):
    """A calibration file or dictionary does not match the format; the message names the field."""


@dataclass
class Camera:
    """A calibrated pinhole camera.

    Attributes:
        image_size: (width, height) in pixels of the oriented image.
        K: (3, 3) intrinsics in pixels.
        dist: (5,) OpenCV distortion coefficients k1, k2, p1, p2, k3.
        R: (3, 3) rotation station -> camera.
        t: (3,) translation station -> camera, metres.
        serial: device serial number ("" when unknown).
    """

    image_size: tuple[int, int]
    K: np.ndarray
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))
    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    t: np.ndarray = field(default_factory=lambda: np.zeros(3))
    serial: str = ""

    @property
    def P(self) -> np.ndarray:
        """(3, 4) projection matrix K [R | t] (undistorted)."""
        return self.K @ np.hstack([self.R, self.t.reshape(3, 1)])

    @property
    def center(self) -> np.ndarray:
        """(3,) camera centre in the station frame, metres: -R^T t."""
        return -self.R.T @ self.t

    @property
    def optical_axis(self) -> np.ndarray:
        """(3,) unit viewing direction in the station frame (camera +z)."""
        return self.R[2].copy()

    @property
    def focal_px(self) -> float:
        """Mean focal length in pixels."""
        return float(0.5 * (self.K[0, 0] + self.K[1, 1]))

    def to_camera(self, X: np.ndarray) -> np.ndarray:
        """(N, 3) station points, metres -> (N, 3) camera-frame points, metres."""
        X = np.asarray(X, dtype=np.float64).reshape(-1, 3)
        return X @ self.R.T + self.t

    def project(self, X: np.ndarray) -> np.ndarray:
        """(N, 3) station points, metres -> (N, 2) pixel coordinates, distortion applied."""
        Xc = self.to_camera(X)
        x = Xc[:, :2] / Xc[:, 2:3]
        if np.any(self.dist):
            k1, k2, p1, p2, k3 = [float(v) for v in self.dist]
            r2 = np.sum(x * x, axis=1, keepdims=True)
            radial = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
            xx, yy = x[:, :1], x[:, 1:2]
            dx = 2 * p1 * xx * yy + p2 * (r2 + 2 * xx * xx)
            dy = p1 * (r2 + 2 * yy * yy) + 2 * p2 * xx * yy
            x = np.hstack([xx * radial + dx, yy * radial + dy])
        return x @ self.K[:2, :2].T + self.K[:2, 2]

    def undistort_points(self, p: np.ndarray) -> np.ndarray:
        """(N, 2) distorted pixels -> (N, 2) undistorted pixels (same K)."""
        p = np.asarray(p, dtype=np.float64).reshape(-1, 2)
        if not np.any(self.dist):
            return p
        import cv2

        out = cv2.undistortPoints(p.reshape(-1, 1, 2), self.K, self.dist, P=self.K)
        return out.reshape(-1, 2)

    def to_dict(self) -> dict:
        return {
            "image_size": [int(self.image_size[0]), int(self.image_size[1])],
            "K": np.asarray(self.K, dtype=float).tolist(),
            "dist": np.asarray(self.dist, dtype=float).reshape(5).tolist(),
            "R": np.asarray(self.R, dtype=float).tolist(),
            "t": np.asarray(self.t, dtype=float).reshape(3).tolist(),
            "serial": str(self.serial),
        }

    @classmethod
    def from_dict(cls, d: dict, where: str = "camera") -> "Camera":
        """Parse a CAM dictionary, raising CalibrationError naming the bad field."""
        if not isinstance(d, dict):
            raise CalibrationError(f"{where}: expected an object with image_size, K, dist, R, t, serial")
        for key in ("image_size", "K", "R", "t"):
            if key not in d:
                raise CalibrationError(f"{where}.{key} is missing")
        size = _array(d["image_size"], (2,), f"{where}.image_size")
        if np.any(size <= 0) or np.any(size != np.round(size)) or np.any(size > MAX_IMAGE_SIDE):
            raise CalibrationError(f"{where}.image_size must be two positive integers [w, h], got {d['image_size']}")
        K = _array(d["K"], (3, 3), f"{where}.K")
        if K[0, 0] <= 0 or K[1, 1] <= 0 or abs(K[2, 2] - 1) > 1e-9 or np.any(K[2, :2] != 0):
            raise CalibrationError(f"{where}.K is not an intrinsic matrix [[fx,s,cx],[0,fy,cy],[0,0,1]] with fx, fy > 0")
        dist = _array(d.get("dist", [0, 0, 0, 0, 0]), (5,), f"{where}.dist")
        R = _array(d["R"], (3, 3), f"{where}.R")
        if np.abs(R @ R.T - np.eye(3)).max() > 1e-5 or np.linalg.det(R) < 0:
            raise CalibrationError(f"{where}.R is not a rotation matrix (orthonormal, det +1)")
        t = _array(d["t"], (3,), f"{where}.t")
        serial = d.get("serial", "")
        if not isinstance(serial, str):
            raise CalibrationError(f"{where}.serial must be a string")
        return cls((int(size[0]), int(size[1])), K, dist, R, t, serial)


def _array(value, shape: tuple[int, ...], where: str) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):   # OverflowError: an integer beyond float range
        raise CalibrationError(f"{where} must be numbers of shape {list(shape)}") from None
    if a.shape != shape:
        raise CalibrationError(f"{where} must have shape {list(shape)}, got {list(a.shape)}")
    if not np.all(np.isfinite(a)):
        raise CalibrationError(f"{where} holds a non-finite number")
    return a


@dataclass
class Calibration:
    """The station's calibration: the stereo DSLRs ``c1`` (top), ``c2`` (bottom) and the depth sensor."""

    cameras: dict[str, Camera]
    depth: Camera

    @property
    def c1(self) -> Camera:
        return self.cameras["c1"]

    @property
    def c2(self) -> Camera:
        return self.cameras["c2"]

    def to_dict(self) -> dict:
        return {
            "version": CALIBRATION_VERSION,
            "cameras": {k: v.to_dict() for k, v in self.cameras.items()},
            "depth": self.depth.to_dict(),
        }

    @classmethod
    def from_dict(cls, d: dict) -> "Calibration":
        if not isinstance(d, dict):
            raise CalibrationError("calibration: expected a JSON object")
        if d.get("version") != CALIBRATION_VERSION:
            raise CalibrationError(f"calibration.version must be {CALIBRATION_VERSION}, got {d.get('version')!r}")
        cams = d.get("cameras")
        if not isinstance(cams, dict):
            raise CalibrationError("calibration.cameras is missing (an object with c1 and c2)")
        cameras = {}
        for name in STEREO_NAMES:
            if name not in cams:
                raise CalibrationError(f"calibration.cameras.{name} is missing")
            cameras[name] = Camera.from_dict(cams[name], f"calibration.cameras.{name}")
        if "depth" not in d:
            raise CalibrationError("calibration.depth is missing")
        return cls(cameras, Camera.from_dict(d["depth"], "calibration.depth"))

    @classmethod
    def load(cls, path: str | os.PathLike) -> "Calibration":
        path = Path(path)
        try:
            d = json.loads(path.read_bytes())
        except FileNotFoundError:
            raise CalibrationError(f"{path}: no calibration file; run `avatarbooth calibrate stereo` or copy one in") from None
        except (ValueError, RecursionError) as exc:   # JSONDecodeError and UnicodeDecodeError are ValueErrors
            raise CalibrationError(f"{path}: not valid JSON ({str(exc)[:200]})") from None
        try:
            return cls.from_dict(d)
        except CalibrationError as exc:
            raise CalibrationError(f"{path}: {exc}") from None

    def save(self, path: str | os.PathLike) -> None:
        write_json_atomic(path, self.to_dict())


def write_json_atomic(path: str | os.PathLike, obj, indent: int = 2) -> None:
    """Write JSON to ``path`` through a temporary file and a rename."""
    from avatarbooth.recording import write_bytes_atomic

    write_bytes_atomic(path, json.dumps(obj, indent=indent).encode())


def look_at(position: np.ndarray, target: np.ndarray, up: np.ndarray = (0.0, 1.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """Extrinsics of a camera at ``position`` looking at ``target`` (station frame, metres).

    Returns ``(R, t)`` with ``x_cam = R @ x + t``; image +y points down (toward -up).
    """
    position = np.asarray(position, float)
    z = np.asarray(target, float) - position
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, float))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return R, -R @ position


def intrinsics(f_px: float, image_size: tuple[int, int]) -> np.ndarray:
    """(3, 3) K for focal length ``f_px`` with the principal point at the image centre."""
    w, h = image_size
    return np.array([[f_px, 0, (w - 1) / 2], [0, f_px, (h - 1) / 2], [0, 0, 1.0]])


def triangulate(cam1: Camera, cam2: Camera, p1: np.ndarray, p2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Triangulate corresponding pixels seen by two cameras (paper §5.1, q_i from p_1,i and p_2,i).

    Args:
        p1, p2: (N, 2) pixel coordinates in cam1 and cam2 (distorted, as detected).
    Returns:
        X: (N, 3) station points, metres (linear DLT on undistorted points).
        err: (N,) RMS reprojection error over the two views, pixels.
    """
    import cv2

    u1 = cam1.undistort_points(p1)
    u2 = cam2.undistort_points(p2)
    Xh = cv2.triangulatePoints(cam1.P, cam2.P, u1.T.astype(np.float64), u2.T.astype(np.float64))
    X = (Xh[:3] / Xh[3]).T
    e1 = np.linalg.norm(cam1.project(X) - np.asarray(p1, float).reshape(-1, 2), axis=1)
    e2 = np.linalg.norm(cam2.project(X) - np.asarray(p2, float).reshape(-1, 2), axis=1)
    return X, np.sqrt(0.5 * (e1**2 + e2**2))


def angle_between(a: np.ndarray, b: np.ndarray) -> float:
    """Angle between two 3-vectors, degrees."""
    a = np.asarray(a, float)
    b = np.asarray(b, float)
    c = float(np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b)))
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))
