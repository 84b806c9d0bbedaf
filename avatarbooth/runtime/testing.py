"""Run a node's ``process`` in-process, without sockets — for stage unit tests.

    from avatarbooth.runtime.testing import run_inline, InlineNode
    outputs = run_inline(FaceFitter, {"FaceLandmarks": landmarks_msg}, params={}, overrides={})
    shape = outputs[0]                         # a FaceShape

    node = InlineNode(FaceFitter, params={})   # setup() once, then many captures
    node.run({"FaceLandmarks": msg1}); node.run({"FaceLandmarks": msg2})

By default every input and output goes through the real wire codec (encode + strict decode),
so a message that would be refused on the wire (wrong dtype, shape, undeclared output) fails
here too. ``StageFailure`` propagates as in the runtime; the runtime turns it into a failed
capture with that reason.
"""
from __future__ import annotations

import time

from avatarbooth.messages import Message, MessageError, TraceEntry, decode, encode, make_envelope

from .node import Context, Node, check_outputs


def _wire(msg: Message, capture_id: str, overrides: dict) -> tuple:
    env = make_envelope(msg, capture_id, producer="test", overrides=overrides)
    frames = [bytes(f) for f in encode(msg, env)]
    return decode(frames)


class InlineNode:
    """One node instance, set up once, run on many captures in-process."""

    def __init__(self, node_cls, params: dict | None = None, *, replica: int = 0, setup: bool = True):
        if isinstance(node_cls, Node):
            self.node = node_cls
            if params is not None:
                self.node.params = dict(params)
        else:
            self.node = node_cls(params or {}, replica=replica)
        if setup:
            self.node.setup()
        self.published: list[Message] = []
        self.logs: list[dict] = []

    def run(self, inputs: dict[str, Message], *, overrides: dict | None = None, capture_id: str = "test-capture",
            roundtrip: bool = True) -> list[Message]:
        node = self.node
        overrides = dict(overrides or {})
        missing = [s for s in node.inputs if s not in inputs]
        extra = [s for s in inputs if s not in node.inputs]
        if missing or extra:
            raise MessageError(f"{node.name} consumes {node.inputs}; got {sorted(inputs)} (missing {missing}, unexpected {extra})")
        envelopes = {}
        decoded = {}
        for schema, msg in inputs.items():
            if not isinstance(msg, Message) or msg.schema != schema:
                raise MessageError(f"input {schema!r} must be a {schema} message, got {type(msg).__name__}")
            if roundtrip:
                envelopes[schema], decoded[schema] = _wire(msg, capture_id, overrides)
            else:
                decoded[schema] = msg
        ctx = Context(capture_id, overrides=overrides, params=node.params, node=node.name, replica=node.replica,
                      envelopes=envelopes, logger=self._log, publisher=self._publish)
        t0 = time.time()
        result = node.process(decoded, ctx)
        outputs = check_outputs(node, result)
        self.last_trace = TraceEntry(stage=node.name, replica=node.replica, started_at=t0, ms=(time.time() - t0) * 1e3)
        if roundtrip:
            outputs = [_wire(m, capture_id, overrides)[1] for m in outputs]
        return outputs

    def _log(self, message, level="info", **fields):
        self.logs.append({"message": message, "level": level, **fields})

    def _publish(self, msg, capture_id=None, **kw):
        self.published.append(msg)

    def close(self):
        self.node.teardown()


def run_inline(node_cls, inputs: dict[str, Message], params: dict | None = None, overrides: dict | None = None, *,
               capture_id: str = "test-capture", roundtrip: bool = True) -> list[Message]:
    """setup() + process() of one node on one capture's inputs; returns the output messages."""
    runner = InlineNode(node_cls, params)
    try:
        return runner.run(inputs, overrides=overrides, capture_id=capture_id, roundtrip=roundtrip)
    finally:
        runner.close()
