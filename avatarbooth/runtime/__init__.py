"""The station runtime: nodes as processes exchanging typed messages over ZeroMQ.

What a stage needs (docs/CONTRACTS.md "Nodes and messages")::

    from avatarbooth.runtime import Node, StageFailure
    from avatarbooth.messages import FaceLandmarks, FaceShape

    class FaceFitter(Node):
        name = "face_fitter"
        inputs = ["FaceLandmarks"]          # several names: the bus joins them by capture
        outputs = ["FaceShape"]
        def setup(self):                    # once per process; self.params = launch-file params
            ...
        def process(self, inputs, ctx):     # {schema: message}; ctx.capture_id, ctx.run_id,
            ...                             # ctx.overrides, ctx.params, ctx.envelopes, ctx.log()
            return [FaceShape(...)]

    raise StageFailure("no face found in c2.jpg — ask the subject to face the cameras")

Unit tests without sockets (through the real codec, so wire errors show up here)::

    from avatarbooth.runtime.testing import InlineNode, run_inline
    out = run_inline(FaceFitter, {"FaceLandmarks": msg}, params={}, overrides={})
    node = InlineNode(FaceFitter, params={}); node.run({"FaceLandmarks": msg})

Modules: ``node`` (the API), ``testing`` (inline runs), ``inprocess`` (a launch file's nodes in
one process: the transport of ``avatarbooth process``, ``evaluate`` and ``bench``), ``protocol`` (bus protocol, endpoints,
CURVE), ``bus`` (the broker: acked, redelivered, byte-bounded work queues, joins),
``worker`` (one node process), ``lifecycle`` (signals, parent death, readiness), ``client``
(talking to a running station), ``mcaprec`` (MCAP record/read), ``commands`` (the CLI),
``bench`` (transport benchmark). The launcher is ``avatarbooth.launch.launcher``.
"""
from .node import Context, Node, StageFailure, check_outputs  # noqa: F401

__all__ = ["Node", "StageFailure", "Context"]
