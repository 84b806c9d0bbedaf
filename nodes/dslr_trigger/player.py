"""dslr_trigger · player: replays the two JPEGs of a recorded capture (``impl: player``)."""
from __future__ import annotations

from avatarbooth.runtime import Node, StageFailure

from . import StereoRecordingError, same_folder, stereo_pair_from_folder, write_stereo_pair


class DslrPlayer(Node):
    """Trigger -> StereoPair read from ``Trigger.recording``, written to ``Trigger.store_dir`` first."""

    name = "dslr_trigger"
    inputs = ["Trigger"]
    outputs = ["StereoPair"]

    def process(self, inputs, ctx):
        trigger = inputs["Trigger"]
        if not trigger.recording:
            raise StageFailure("the dslr_trigger player replays recordings only and this capture names none; "
                               "pass a recording folder (avatarbooth capture --recording DIR) or launch the station with impl: ptp")
        try:
            pair = stereo_pair_from_folder(trigger.recording)
        except StereoRecordingError as exc:
            raise StageFailure(str(exc)) from None
        if trigger.store_dir and not same_folder(trigger.store_dir, trigger.recording):
            write_stereo_pair(trigger.store_dir, pair)
        return [pair]
