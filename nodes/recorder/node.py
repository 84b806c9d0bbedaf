"""recorder: every message of the station, frames included, into one MCAP file (lossless).

Unlike ``avatarbooth bus record`` (a tap on the telemetry PUB, which may drop under load), this node
is a consumer group on the work path: the bus delivers it every stored message and waits for its
acknowledgement, so nothing is missed. Parameter ``path`` (default ``${run}/messages.mcap``).
"""
from __future__ import annotations

from pathlib import Path

from avatarbooth.messages import encode
from avatarbooth.runtime import Node


class Recorder(Node):
    """Every stored message (a consumer of all topics) -> one MCAP file, acknowledged only once written."""

    name = "recorder"
    inputs = ["*"]
    outputs = []
    join = False

    def setup(self):
        from avatarbooth.runtime.mcaprec import McapRecorder

        station = self.params.get("station") or {}
        path = self.params.get("path") or str(Path(station.get("run_dir", ".")) / "messages.mcap")
        self.rec = McapRecorder(path)

    def process(self, inputs, ctx):
        for schema, msg in inputs.items():
            self.rec.write(encode(msg, ctx.envelopes[schema]))
        return []

    def teardown(self):
        path = self.rec.close()
        self.log(f"wrote {self.rec.count} messages to {path}")
