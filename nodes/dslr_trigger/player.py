"""dslr_trigger · player: replays the two JPEGs of a recorded capture (``impl: player``)."""
from __future__ import annotations

from . import RecordingPlayer, stereo_pair_from_folder, write_stereo_pair


class DslrPlayer(RecordingPlayer):
    """Trigger -> StereoPair read from ``Trigger.recording``, written to ``Trigger.store_dir`` first."""

    name = "dslr_trigger"
    outputs = ["StereoPair"]
    live_impls = "ptp"

    def read(self, folder):
        return stereo_pair_from_folder(folder)

    def to_store(self, recording, pair, store_dir):
        write_stereo_pair(store_dir, pair)
