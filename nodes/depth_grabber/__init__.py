"""depth_grabber: Trigger -> DepthFrame (paper §3). Implementations, chosen by ``impl``:

| impl | module | what |
|---|---|---|
| ``player`` | ``player.py`` | replays ``Trigger.recording`` (depth.png + background.png) |
| ``realsense`` / ``kinect`` | ``realsense.py`` / ``kinect.py`` (devices part) | the depth sensor |
| ``orbbec`` / ``azure-kinect`` | ``orbbec.py`` / ``azure_kinect.py`` (devices part) | Orbbec Femto, Azure Kinect |

Shared helpers: read a DepthFrame from a capture folder, write one into the capture store.
"""
from __future__ import annotations

import os
from pathlib import Path

from avatarbooth.messages import DepthFrame

from avatarbooth.recording import write_bytes_atomic


class DepthRecordingError(ValueError):
    """A capture folder cannot give a DepthFrame; the text names the folder and the file."""


def depth_frame_from_folder(folder: str | os.PathLike) -> DepthFrame:
    """depth.png, background.png, calibration.json["depth"] of a capture folder -> DepthFrame."""
    from avatarbooth.cameras import Calibration, CalibrationError
    from avatarbooth.recording import RecordingError, decode_depth_png, read_json

    folder = Path(folder)
    if not folder.is_dir():
        raise DepthRecordingError(f"{folder}: no such capture folder; check the recording path")
    for name in ("depth.png", "background.png", "calibration.json"):
        if not (folder / name).is_file():
            raise DepthRecordingError(f"{folder}: {name} is missing; this folder is not a complete capture")
    try:
        calibration = Calibration.load(folder / "calibration.json")
        depth = decode_depth_png((folder / "depth.png").read_bytes(), f"{folder}/depth.png")
        background = decode_depth_png((folder / "background.png").read_bytes(), f"{folder}/background.png")
    except (CalibrationError, RecordingError) as exc:
        raise DepthRecordingError(str(exc)) from None
    if depth.shape != background.shape:
        raise DepthRecordingError(f"{folder}: depth.png {depth.shape} and background.png {background.shape} differ in size")
    serial = calibration.depth.serial
    if (folder / "capture.json").is_file():
        try:
            meta = read_json(folder / "capture.json")
            serial = str((meta.get("serials") or {}).get("depth", serial))
        except (RecordingError, AttributeError):
            pass
    return DepthFrame(depth=depth, background=background, depth_camera=calibration.depth.to_dict(), serial=serial)


def write_depth_frame(store_dir: str | os.PathLike, frame: DepthFrame) -> Path:
    """Write depth.png and background.png of ``frame`` into a store folder, atomically."""
    from avatarbooth.recording import encode_depth_png

    folder = Path(store_dir)
    folder.mkdir(parents=True, exist_ok=True)
    for name, arr in (("depth.png", frame.depth), ("background.png", frame.background)):
        write_bytes_atomic(folder / name, encode_depth_png(arr))
    return folder


def copy_recorded_files(recording: str | os.PathLike, store_dir: str | os.PathLike, names) -> Path:
    """Copy files of a recording into a store folder byte for byte (atomically), e.g. the depth PNGs."""
    src, folder = Path(recording), Path(store_dir)
    folder.mkdir(parents=True, exist_ok=True)
    for name in names:
        write_bytes_atomic(folder / name, (src / name).read_bytes())
    return folder
