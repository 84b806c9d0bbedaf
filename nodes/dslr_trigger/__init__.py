"""dslr_trigger: Trigger -> StereoPair (paper §3). Implementations, chosen by ``impl`` in a launch file:

| impl | module | what |
|---|---|---|
| ``player`` | ``player.py`` | replays ``Trigger.recording`` (a capture folder in the recording format) |
| ``ptp`` | ``ptp.py`` (devices part) | the two Canon EOS bodies over PTP/USB |
| ``gphoto2`` | ``gphoto2.py`` (devices part) | any libgphoto2 camera pair, backend chosen per camera |

Shared helpers: read a StereoPair from a capture folder, write one into the capture store
(before it is published: DESIGN.md Messages rule 5), and the players' base ``RecordingPlayer``.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

from avatarbooth.messages import StereoPair
from avatarbooth.recording import RecordingError, read_json, write_bytes_atomic
from avatarbooth.runtime import Node, StageFailure


class StereoRecordingError(ValueError):
    """A capture folder cannot give a StereoPair; the text names the folder and the file."""


def stereo_pair_from_folder(folder: str | os.PathLike) -> StereoPair:
    """c1.jpg, c2.jpg, calibration.json, capture.json (serials, captured_at) of a folder -> StereoPair."""
    from avatarbooth.cameras import Calibration, CalibrationError

    folder = Path(folder)
    if not folder.is_dir():
        raise StereoRecordingError(f"{folder}: no such capture folder; check the recording path")
    for name in ("c1.jpg", "c2.jpg", "calibration.json"):
        if not (folder / name).is_file():
            raise StereoRecordingError(f"{folder}: {name} is missing; this folder is not a complete capture")
    try:
        calibration = Calibration.load(folder / "calibration.json").to_dict()
    except CalibrationError as exc:
        raise StereoRecordingError(f"{folder}/calibration.json: {exc}") from None
    meta = {}
    if (folder / "capture.json").is_file():
        try:
            meta = read_json(folder / "capture.json")
        except RecordingError as exc:
            raise StereoRecordingError(str(exc)) from None
        if not isinstance(meta, dict):
            raise StereoRecordingError(f"{folder}/capture.json: expected a JSON object")
    serials = meta.get("serials") if isinstance(meta.get("serials"), dict) else {}
    return StereoPair(c1_jpeg=(folder / "c1.jpg").read_bytes(), c2_jpeg=(folder / "c2.jpg").read_bytes(),
                      calibration=calibration, serials={k: str(v) for k, v in serials.items() if k in ("c1", "c2")},
                      captured_at=str(meta.get("captured_at", "")), trigger_skew_ms={})


def write_stereo_pair(store_dir: str | os.PathLike, pair: StereoPair) -> Path:
    """Write c1.jpg, c2.jpg and calibration.json of ``pair`` into a store folder, atomically."""
    folder = Path(store_dir)
    folder.mkdir(parents=True, exist_ok=True)
    write_bytes_atomic(folder / "c1.jpg", bytes(pair.c1_jpeg))
    write_bytes_atomic(folder / "c2.jpg", bytes(pair.c2_jpeg))
    write_bytes_atomic(folder / "calibration.json", json.dumps(pair.calibration, indent=2).encode())
    return folder


class RecordingPlayer(Node):
    """Base of the players: Trigger -> the message read from ``Trigger.recording``, whose raw files
    are written to ``Trigger.store_dir`` before it is published (DESIGN.md Messages rule 5).

    A subclass sets ``name``, ``outputs``, ``live_impls`` (the device impl words, for the error of a
    capture without a recording) and the two hooks ``read(folder)`` and ``to_store(recording, message,
    store_dir)``; ``read`` raises a ``ValueError`` naming the folder and the file."""

    inputs = ["Trigger"]
    live_impls = ""

    def read(self, folder: str):
        raise NotImplementedError

    def to_store(self, recording: str, message, store_dir: str) -> None:
        raise NotImplementedError

    def process(self, inputs, ctx):
        trigger = inputs["Trigger"]
        if not trigger.recording:
            raise StageFailure(f"the {self.name} player replays recordings only and this capture names none; "
                               f"pass a recording folder (avatarbooth capture --recording DIR) or launch the station "
                               f"with impl: {self.live_impls}")
        try:
            message = self.read(trigger.recording)
        except ValueError as exc:
            raise StageFailure(str(exc)) from None
        if trigger.store_dir and not same_folder(trigger.store_dir, trigger.recording):
            self.to_store(trigger.recording, message, trigger.store_dir)
        return [message]


def same_folder(a: str | os.PathLike, b: str | os.PathLike) -> bool:
    try:
        return Path(a).resolve() == Path(b).resolve()
    except OSError:
        return False
