"""The recording format: one self-contained folder per capture (DESIGN.md, "Recording format").

| file | content |
|---|---|
| capture.json | capture_id, subject, captured_at (ISO 8601), device serials, free notes |
| calibration.json | the station calibration, copied in so the folder replays alone |
| c1.jpg, c2.jpg | the DSLR JPEGs exactly as the cameras wrote them |
| depth.png, background.png | 16-bit single-channel PNG, millimetres, 0 = no data |
| truth.json | synthetic captures only (height_m, ipd_mm, gender, face_weights, body_weights, landmarks_3d) |
| messages.mcap | optional recording of every message of a station run |

Writers write every file atomically (temporary name, then rename) so a reader never sees half
a file; readers give errors that name the folder, the file and what to do.
"""
from __future__ import annotations

import datetime as _dt
import json
import os
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from avatarbooth.cameras import Calibration, CalibrationError, write_json_atomic
from avatarbooth.imagesize import check_image_header

DEPTH_SHAPE = (424, 512)  # (height, width) of a Kinect-v2-style depth map
#: the largest depth map a reader accepts (a depth sensor gives well under 1 MP; 16 MP is a corrupt header)
MAX_DEPTH_PIXELS = 4096 * 4096


class RecordingError(ValueError):
    """A capture folder is missing a file or holds one that cannot be read."""


@dataclass
class Capture:
    """One capture folder in memory.

    Attributes:
        folder: where it was read from (None when built in memory).
        meta: the capture.json object (capture_id, subject, captured_at, serials, notes).
        calibration: the station calibration.
        c1_jpeg, c2_jpeg: the JPEG bytes of the top and bottom camera.
        depth, background: (H, W) uint16 millimetres, 0 = no reading.
        truth: truth.json for synthetic captures, else None.
    """

    meta: dict
    calibration: Calibration
    c1_jpeg: bytes
    c2_jpeg: bytes
    depth: np.ndarray
    background: np.ndarray
    truth: dict | None = None
    folder: Path | None = field(default=None, compare=False)

    @property
    def capture_id(self) -> str:
        return str(self.meta.get("capture_id", ""))

    @property
    def subject(self) -> str:
        return str(self.meta.get("subject", ""))


def now_iso() -> str:
    """The current time as ISO 8601 with the UTC offset."""
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="milliseconds")


def encode_depth_png(depth: np.ndarray) -> bytes:
    """(H, W) uint16 millimetres -> 16-bit single-channel PNG bytes."""
    import cv2

    depth = np.asarray(depth)
    if depth.dtype != np.uint16 or depth.ndim != 2:
        raise ValueError(f"depth must be a 2-D uint16 array in millimetres, got {depth.dtype} {depth.shape}")
    ok, buf = cv2.imencode(".png", depth)
    if not ok:
        raise ValueError("could not encode depth PNG")
    return buf.tobytes()


def decode_depth_png(data: bytes, where: str = "depth.png") -> np.ndarray:
    """16-bit single-channel PNG bytes -> (H, W) uint16 millimetres."""
    import cv2

    check_image_header(data, MAX_DEPTH_PIXELS, where, RecordingError)
    try:
        arr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED) if data else None
    except cv2.error:
        arr = None
    if arr is None:
        raise RecordingError(f"{where}: not a readable PNG (empty or corrupt file); record the capture again")
    if arr.dtype != np.uint16 or arr.ndim != 2:
        raise RecordingError(f"{where}: must be a 16-bit single-channel PNG in millimetres, got {arr.dtype} with shape {arr.shape}")
    return arr


def write_bytes_atomic(path: str | os.PathLike, data, *, fsync: bool = False) -> int:
    """Write ``data`` (bytes, or an iterable of bytes chunks) to ``path`` atomically.

    The bytes go to a uniquely named temporary file in the same folder, then a rename puts it in
    place, so a reader sees the old file or the whole new one, never half of it; on any failure
    (a full disk among them) the temporary file is removed and the error raised. With ``fsync``
    the file's bytes reach the disk before the rename. Returns the number of bytes written.
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp.{os.getpid()}.{uuid.uuid4().hex[:8]}")
    chunks = [data] if isinstance(data, (bytes, bytearray, memoryview)) else data
    n = 0
    try:
        with open(tmp, "wb") as fh:
            for chunk in chunks:
                fh.write(chunk)
                n += len(chunk)
            if fsync:
                fh.flush()
                os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return n


def write_capture(folder: str | os.PathLike, capture: Capture) -> Path:
    """Write a capture folder (creating it); every file is written atomically. Returns the folder."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    write_bytes_atomic(folder / "c1.jpg", bytes(capture.c1_jpeg))
    write_bytes_atomic(folder / "c2.jpg", bytes(capture.c2_jpeg))
    write_bytes_atomic(folder / "depth.png", encode_depth_png(capture.depth))
    write_bytes_atomic(folder / "background.png", encode_depth_png(capture.background))
    capture.calibration.save(folder / "calibration.json")
    if capture.truth is not None:
        write_json_atomic(folder / "truth.json", capture.truth)
    meta = dict(capture.meta)
    meta.setdefault("captured_at", now_iso())
    write_json_atomic(folder / "capture.json", meta)  # last: its presence marks a complete folder
    return folder


def _need(folder: Path, name: str) -> Path:
    p = folder / name
    if not p.is_file():
        raise RecordingError(f"{folder}: {name} is missing; this folder is not a complete capture")
    return p


def read_capture_meta(folder: str | os.PathLike) -> dict:
    """capture.json of a capture folder (capture_id defaults to the folder's name), raising
    RecordingError that names the folder and what is wrong."""
    folder = Path(folder)
    if not folder.is_dir():
        raise RecordingError(f"{folder}: no such capture folder")
    meta = read_json(_need(folder, "capture.json"))
    if not isinstance(meta, dict):
        raise RecordingError(f"{folder}/capture.json: expected a JSON object")
    meta.setdefault("capture_id", folder.name)
    return meta


def read_capture(folder: str | os.PathLike) -> Capture:
    """Read a capture folder, raising RecordingError that names the folder and the bad file."""
    folder = Path(folder)
    meta = read_capture_meta(folder)

    def need(name: str) -> Path:
        return _need(folder, name)

    try:
        calibration = Calibration.load(need("calibration.json"))
    except CalibrationError as exc:
        raise RecordingError(str(exc)) from None
    c1 = need("c1.jpg").read_bytes()
    c2 = need("c2.jpg").read_bytes()
    depth = decode_depth_png(need("depth.png").read_bytes(), f"{folder}/depth.png")
    background = decode_depth_png(need("background.png").read_bytes(), f"{folder}/background.png")
    truth = None
    if (folder / "truth.json").is_file():
        truth = read_json(folder / "truth.json")
        if not isinstance(truth, dict):
            raise RecordingError(f"{folder}/truth.json: expected a JSON object")
    return Capture(meta, calibration, c1, c2, depth, background, truth, folder)


def read_json(path: str | os.PathLike):
    """A JSON file of a capture folder, RecordingError naming it when it is not UTF-8 JSON."""
    try:
        return json.loads(Path(path).read_bytes())
    except (ValueError, RecursionError) as exc:   # JSONDecodeError and UnicodeDecodeError are ValueErrors
        raise RecordingError(f"{path}: not valid JSON ({str(exc)[:200]}); restore the file or record the capture again") from None


def list_captures(root: str | os.PathLike) -> list[Path]:
    """Capture folders directly under ``root`` (those holding a capture.json), sorted by name.

    ``root`` may itself be a capture folder, in which case it is the only one listed.
    """
    root = Path(root)
    if (root / "capture.json").is_file():
        return [root]
    return sorted(p for p in root.iterdir() if (p / "capture.json").is_file()) if root.is_dir() else []
