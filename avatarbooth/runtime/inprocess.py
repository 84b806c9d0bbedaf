"""The in-process transport: the nodes of a launch file in one process, without sockets.

The station runs each node of a launch file as its own process around the bus
(``avatarbooth.runtime.bus``); ``avatarbooth process``, ``evaluate`` and ``bench`` run the same
node classes, with the same launch parameters, here. :class:`InProcessGraph` does what the bus
and the workers do, in the same order of ideas:

- every message a node returns (or sends with ``ctx.publish``) is encoded by the real wire codec
  and delivered to every node consuming its schema, decoded strictly — a message the bus would
  refuse fails here too. The frames are the codec's zero-copy views of the producer's arrays and
  blobs (an 18 MP JPEG is not copied on encode); decoding gives each consumer its own copy, as a
  node process gets from its socket;
- a node with several inputs is a join: it runs once per run (``run_id``, else ``capture_id``)
  when all of them have arrived;
- ``process`` is called through :func:`avatarbooth.runtime.node.call_process`, so a
  ``StageFailure`` or an exception becomes the same ``StageError`` as in the station (and a
  message that does not decode, the worker's "bad_message" one), and a failed run gets no more
  joins;
- each node's call is appended to the envelope's trace (``TraceEntry``: stage, started_at, ms),
  merged over a join's inputs, so the last message's envelope times every stage of its capture.

Work is delivered in the order it became ready (first in, first out), one node call at a time.
The hooks of nodes that drive themselves (``start``, ``sockets``, ``tick``: the coordinator, a
device on a timer) are not run; leave such nodes out (``leave_out``) and publish what they would.
"""
from __future__ import annotations

import collections
import time
from dataclasses import dataclass, field

from avatarbooth.messages import Message, MessageError, StageError, TraceEntry, decode, encode, make_envelope

from .node import Context, Node, call_process, default_logger, input_views
from .worker import merge_traces, resolve_node_class


@dataclass
class Sent:
    """One message published during a run: its envelope and its encoded frames."""

    envelope: object
    frames: list

    @property
    def schema(self) -> str:
        return self.envelope.schema

    def message(self) -> Message:
        """The message decoded from its frames (a fresh copy each call)."""
        return decode(self.frames)[1]


@dataclass
class GraphRun:
    """What one :meth:`InProcessGraph.run` published, in order, and the nodes' log records."""

    sent: list[Sent] = field(default_factory=list)
    logs: list[dict] = field(default_factory=list)
    #: joins left incomplete when no work was left: {node: [the inputs it never got]}
    unjoined: dict = field(default_factory=dict)
    started_at: float = 0.0
    finished_at: float = 0.0

    def last(self, schema: str) -> Sent | None:
        """The last message of ``schema`` published, or None."""
        for s in reversed(self.sent):
            if s.schema == schema:
                return s
        return None

    def errors(self) -> list[StageError]:
        return [s.message() for s in self.sent if s.schema == "StageError"]

    def trace(self) -> list[TraceEntry]:
        """Every node call of the run (stage = node name), in time order."""
        return merge_traces([s.envelope.trace for s in self.sent])


class InProcessGraph:
    """The nodes of a launch file (``avatarbooth.launch.launchfile.Station``), set up in this process.

    ``leave_out`` names nodes not to run (default: the coordinator and the recorder, which
    need the station's sockets). Each node is made as the worker makes it
    (``resolve_node_class`` of its ``module:``/``impl:`` target, its launch ``params``) and set
    up once; one instance stands for all its replicas.
    """

    def __init__(self, station, leave_out=("coordinator", "recorder")):
        self.station = station
        self.nodes: dict[str, Node] = {}
        for spec in station.nodes:
            if spec.name in leave_out:
                continue
            cls = resolve_node_class(spec.target)
            self.nodes[spec.name] = cls(spec.params, name=spec.name, replica=0)
        self._run: GraphRun | None = None
        for node in self.nodes.values():
            node.log = self._logger(node.name)
            node.setup()

    def consumers(self, schema: str) -> list[Node]:
        return [n for n in self.nodes.values() if schema in n.inputs or "*" in n.inputs]

    def close(self) -> None:
        for node in self.nodes.values():
            node.teardown()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # ------------------------------------------------------------------ running
    def run(self, messages: list[Message], capture_id: str, *, run_id: str = "", overrides: dict | None = None,
            producer: str = "coordinator") -> GraphRun:
        """Publish ``messages`` (as ``producer``, for one capture) and run every node they reach
        until no work is left; returns everything published."""
        run = self._run = GraphRun(started_at=time.time())
        self._queue: collections.deque = collections.deque()
        self._pending: dict[tuple, dict[str, Sent]] = {}
        self._failed: set = set()
        run_id = run_id or capture_id
        overrides = dict(overrides or {})
        trace = [TraceEntry(stage=producer, started_at=run.started_at, ms=0.0)]
        try:
            for msg in messages:
                self._publish(msg, producer, capture_id, run_id, overrides, trace)
            while self._queue:
                node, parts = self._queue.popleft()
                self._work(node, parts)
            for (name, _), parts in self._pending.items():
                run.unjoined[name] = [s for s in self.nodes[name].inputs if s not in parts]
        finally:
            self._run = None
        run.finished_at = time.time()
        return run

    def _publish(self, msg: Message, producer: str, capture_id: str, run_id: str, overrides: dict, trace,
                 route: bool = True) -> None:
        env = make_envelope(msg, capture_id, producer=producer, run_id=run_id, trace=trace, overrides=overrides)
        sent = Sent(env, encode(msg, env))
        self._run.sent.append(sent)
        if not route:
            return
        run_key = env.run_id or env.capture_id
        if sent.schema == "StageError":       # the run failed: no join of it runs any more
            self._failed.add(run_key)
            for key in [k for k in self._pending if k[1] == run_key]:
                del self._pending[key]
        for node in self.consumers(sent.schema):
            if node.join and len(node.inputs) > 1 and "*" not in node.inputs:
                if run_key in self._failed and sent.schema != "StageError":
                    continue
                parts = self._pending.setdefault((node.name, run_key), {})
                parts.setdefault(sent.schema, sent)
                if all(s in parts for s in node.inputs):
                    del self._pending[(node.name, run_key)]
                    self._queue.append((node, [parts[s] for s in node.inputs]))
            else:
                self._queue.append((node, [sent]))

    def _work(self, node: Node, parts: list[Sent], route: bool = True) -> None:
        inputs, envelopes, bad = {}, {}, None
        for part in parts:
            try:
                env, msg = decode(part.frames, **input_views(node))
            except MessageError as exc:        # what the station's worker answers to a malformed message
                bad = str(exc)
                continue
            inputs[env.schema], envelopes[env.schema] = msg, env
        first = parts[0].envelope
        trace = merge_traces([p.envelope.trace for p in parts])
        if bad is not None:
            err = StageError(stage=node.name, reason=f"received a malformed message: {bad}", kind="bad_message",
                             node=node.name)
            self._publish(err, node.name, first.capture_id, first.run_id, first.overrides, trace, route)
            return

        def publish(m, capture_id, run_id, overrides):
            self._publish(m, node.name, capture_id, run_id, overrides, trace, route)

        ctx = Context(first.capture_id, run_id=first.run_id, overrides=first.overrides, params=node.params,
                      node=node.name, replica=node.replica, envelopes=envelopes, logger=self._logger(node.name),
                      publisher=publish)
        t0 = time.time()
        outputs, _ = call_process(node, inputs, ctx)
        trace = trace + [TraceEntry(stage=node.name, replica=node.replica, started_at=t0, ms=(time.time() - t0) * 1e3)]
        for out in outputs:
            try:
                self._publish(out, node.name, first.capture_id, first.run_id, first.overrides, trace, route)
            except MessageError as exc:       # the codec refuses it: the station could not send it either
                err = StageError(stage=node.name, reason=f"returned a message that cannot be sent: {exc}",
                                 kind="exception", node=node.name)
                self._publish(err, node.name, first.capture_id, first.run_id, first.overrides, trace, route)
                return

    # ------------------------------------------------------------------ one node alone
    def producer(self, schema: str) -> str:
        """The name of the node that publishes ``schema`` (KeyError naming the schema if none)."""
        for name, node in self.nodes.items():
            if schema in node.outputs:
                return name
        raise KeyError(f"no node of {self.station.path} publishes {schema}")

    def call(self, name: str, inputs: dict[str, Message], capture_id: str, *, overrides: dict | None = None
             ) -> list[Message]:
        """Node ``name``'s ``process`` on ``inputs`` ({schema: message}) through the codec, its
        outputs decoded and returned, nothing routed on (a StageError when it fails)."""
        node = self.nodes[name]
        run = self._run = GraphRun(started_at=time.time())
        self._queue, self._pending, self._failed = collections.deque(), {}, set()
        try:
            parts = []
            for msg in inputs.values():
                env = make_envelope(msg, capture_id, producer="call", run_id=capture_id, overrides=overrides)
                parts.append(Sent(env, encode(msg, env)))
            self._work(node, parts, route=False)
        finally:
            self._run = None
        return [s.message() for s in run.sent]

    def _logger(self, node: str):
        """Log records go to the run at hand; outside a run (setup), warnings and errors to stderr."""
        to_stderr = default_logger(node)

        def log(message, level="info", **fields):
            if self._run is not None:
                self._run.logs.append({"time": round(time.time(), 3), "node": node, "level": level,
                                       "message": str(message), **fields})
            elif level in ("warning", "error"):
                to_stderr(message, level=level, **fields)
        return log
