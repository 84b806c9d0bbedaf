"""depth_grabber · player: replays the depth map and background plate of a recorded capture."""
from __future__ import annotations

from avatarbooth.runtime import Node, StageFailure

from . import DepthRecordingError, copy_recorded_files, depth_frame_from_folder
from ..dslr_trigger import same_folder


class DepthPlayer(Node):
    """Trigger -> DepthFrame read from ``Trigger.recording``, written to ``Trigger.store_dir`` first."""

    name = "depth_grabber"
    inputs = ["Trigger"]
    outputs = ["DepthFrame"]

    def process(self, inputs, ctx):
        trigger = inputs["Trigger"]
        if not trigger.recording:
            raise StageFailure("the depth_grabber player replays recordings only and this capture names none; "
                               "pass a recording folder or launch the station with impl: realsense or kinect")
        try:
            frame = depth_frame_from_folder(trigger.recording)
        except DepthRecordingError as exc:
            raise StageFailure(str(exc)) from None
        if trigger.store_dir and not same_folder(trigger.store_dir, trigger.recording):
            copy_recorded_files(trigger.recording, trigger.store_dir, ("depth.png", "background.png"))
        return [frame]
