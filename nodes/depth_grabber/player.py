"""depth_grabber · player: replays the depth map and background plate of a recorded capture."""
from __future__ import annotations

from . import copy_recorded_files, depth_frame_from_folder
from ..dslr_trigger import RecordingPlayer


class DepthPlayer(RecordingPlayer):
    """Trigger -> DepthFrame read from ``Trigger.recording``; its PNGs copied to ``Trigger.store_dir`` first."""

    name = "depth_grabber"
    outputs = ["DepthFrame"]
    live_impls = "realsense or kinect"

    def read(self, folder):
        return depth_frame_from_folder(folder)

    def to_store(self, recording, frame, store_dir):
        copy_recorded_files(recording, store_dir, ("depth.png", "background.png"))
