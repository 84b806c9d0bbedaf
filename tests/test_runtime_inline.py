"""run_inline: a stage's process() without sockets, through the real codec."""
from __future__ import annotations

import numpy as np
import pytest

from avatarbooth.messages import FaceShape, MessageError, Trigger
from avatarbooth.runtime import Node, StageFailure
from avatarbooth.runtime.testing import InlineNode, run_inline


class Doubler(Node):
    name = "doubler"
    inputs = ["FaceShape"]
    outputs = ["FaceShape"]

    def setup(self):
        self.factor = self.params.get("factor", 2.0)

    def process(self, inputs, ctx):
        s = inputs["FaceShape"]
        if ctx.overrides.get("generic_face"):
            raise StageFailure("generic face requested")
        ctx.log("doubling", ipd=s.ipd_mm)
        return FaceShape(weights={k: v * self.factor for k, v in s.weights.items()}, rotation=s.rotation,
                         translation=s.translation, ipd_mm=s.ipd_mm * self.factor)


def shape():
    return FaceShape(weights={"a": 0.25}, rotation=np.eye(3), translation=np.zeros(3), ipd_mm=60.0)


def test_run_inline_runs_setup_and_process_through_codec():
    out = run_inline(Doubler, {"FaceShape": shape()}, params={"factor": 3.0})
    assert len(out) == 1 and out[0].weights == {"a": 0.75} and out[0].ipd_mm == 180.0


def test_run_inline_propagates_stage_failure_with_overrides():
    with pytest.raises(StageFailure, match="generic face"):
        run_inline(Doubler, {"FaceShape": shape()}, overrides={"generic_face": True})


def test_inline_node_reuses_setup_and_records_logs():
    node = InlineNode(Doubler)
    node.run({"FaceShape": shape()})
    node.run({"FaceShape": shape()})
    assert [r["message"] for r in node.logs] == ["doubling", "doubling"]


def test_wrong_inputs_and_undeclared_outputs_are_refused():
    with pytest.raises(MessageError, match="consumes"):
        run_inline(Doubler, {"Trigger": Trigger(subject="x")})

    class Bad(Doubler):
        def process(self, inputs, ctx):
            return Trigger(subject="x")

    with pytest.raises(MessageError, match="not in its outputs"):
        run_inline(Bad, {"FaceShape": shape()})
