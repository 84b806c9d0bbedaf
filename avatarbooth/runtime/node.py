"""The Node API every stage is written against (docs/CONTRACTS.md "Nodes and messages").

A node is a thin class: it declares the schemas it consumes and produces and maps one capture's
inputs to its outputs in ``process``. The runtime (``avatarbooth.runtime.worker``) does sockets,
envelopes, acknowledgements, joins, retries and deadlines::

    class FaceFitter(Node):
        name = "face_fitter"
        inputs = ["FaceLandmarks"]        # several names = joined by capture_id by the runtime
        outputs = ["FaceShape"]
        def setup(self):                  # once per process; self.params = launch-file params
            self.rig = load_rig()
        def process(self, inputs, ctx):   # inputs: {schema name: message}
            ...
            return [FaceShape(...)]

``raise StageFailure(reason)`` fails the capture at this stage with a reason an operator can
act on; any other exception fails it too (its text is the reason, the traceback goes to the log)
and the node keeps serving.
"""
from __future__ import annotations

import json
import sys
import time
import traceback
from typing import Any, Callable

from avatarbooth.messages import Message, MessageError, StageError


class StageFailure(Exception):
    """Fail the current capture at this stage with ``reason`` (an operator-actionable sentence)."""

    def __init__(self, reason: str, *, stage: str | None = None):
        super().__init__(reason)
        self.reason = str(reason)
        self.stage = stage


class Context:
    """What ``process`` knows about the capture at hand.

    Attributes:
        capture_id: the capture these inputs belong to.
        run_id: this processing run of the capture (a reprocess gets a new one).
        overrides: manual overrides {gender?, body_preset?, generic_face?} from the CaptureRequest.
        params: the node's launch-file parameters (same dict as ``node.params``).
        node: the node's name; replica: its replica index.
        envelopes: {schema: Envelope} of the inputs (producer, created_at, trace).
        deadline: epoch seconds by which the capture must be terminal (0 = none).
    """

    def __init__(self, capture_id: str, *, run_id: str = "", overrides: dict | None = None,
                 params: dict | None = None, node: str = "", replica: int = 0,
                 envelopes: dict | None = None, deadline: float = 0.0,
                 logger: Callable[..., None] | None = None, publisher: Callable[..., None] | None = None):
        self.capture_id = capture_id
        self.run_id = run_id or capture_id
        self.overrides = dict(overrides or {})
        self.params = params if params is not None else {}
        self.node = node
        self.replica = replica
        self.envelopes = dict(envelopes or {})
        self.deadline = deadline
        self._logger = logger or default_logger(node)
        self._publisher = publisher

    def log(self, message: str, level: str = "info", **fields: Any) -> None:
        """A structured log record for this capture (goes to the node's log and the telemetry bus)."""
        self._logger(message, level=level, capture_id=self.capture_id, **fields)

    def publish(self, msg: Message, capture_id: str | None = None, **kw) -> None:
        """Send an extra output now (before ``process`` returns); rarely needed."""
        if self._publisher is None:
            raise RuntimeError("publish() is only available when the node runs under the runtime or run_inline")
        self._publisher(msg, capture_id=capture_id or self.capture_id, run_id=kw.get("run_id", self.run_id),
                        overrides=kw.get("overrides", self.overrides))


def default_logger(node: str) -> Callable[..., None]:
    """A logger writing one JSON object per line to stderr."""

    def log(message: str, level: str = "info", **fields: Any) -> None:
        rec = {"time": round(time.time(), 3), "node": node, "level": level, "message": message}
        rec.update(fields)
        try:
            sys.stderr.write(json.dumps(rec, default=str) + "\n")
            sys.stderr.flush()
        except (OSError, ValueError):
            pass

    return log


class Node:
    """Base class of every node. Subclasses set ``name``, ``inputs``, ``outputs`` and ``process``.

    Optional hooks for nodes that are more than a function of their inputs (the coordinator, a
    device): ``setup()`` once per process after ``self.params`` is set; ``teardown()`` at
    shutdown; ``start(runtime)`` after the node is connected (``runtime.publish(msg,
    capture_id=..., overrides=..., run_id=...)`` sends a message that is not a reply to an input,
    ``runtime.zmq_context`` makes extra sockets); ``sockets()`` -> [(socket, handler)] polled by
    the main loop; ``tick()`` called about every 0.1 s.
    """

    name: str = ""
    inputs: list[str] = []
    outputs: list[str] = []
    #: several inputs are joined by capture (one call with all of them); False = one call per message
    join: bool = True
    #: seconds a join waits for all of ``inputs`` of one capture before failing it (None = bus default)
    join_deadline_s: float | None = None
    #: the node only reads its inputs' blobs / large arrays: they arrive as read-only views of the
    #: received frames instead of copies (:func:`messages.codec.decode`; see :func:`input_views`)
    blob_views: bool = False
    array_views: bool = False

    def __init__(self, params: dict | None = None, *, name: str | None = None, replica: int = 0):
        self.params = dict(params or {})
        if name:
            self.name = name
        if not self.name:
            self.name = type(self).__name__.lower()
        self.replica = replica
        self.log = default_logger(self.name)

    # -- the hooks a stage implements
    def setup(self) -> None:
        """Load models and assets once per process. ``self.params`` holds the launch parameters."""

    def process(self, inputs: dict[str, Message], ctx: Context):
        """Map one capture's inputs ({schema: message}) to a list of output messages (or one, or None)."""
        raise NotImplementedError(f"{type(self).__name__}.process is not implemented")

    def teardown(self) -> None:
        """Release devices and files at shutdown."""

    # -- optional hooks for coordinator-like nodes
    def start(self, runtime) -> None:
        """Called once the node is connected; ``runtime.publish`` sends unsolicited messages."""

    def sockets(self) -> list:
        """Extra (zmq socket, handler(socket)) pairs the main loop polls."""
        return []

    def tick(self) -> None:
        """Called about every 0.1 s by the main loop (deadlines, device polling)."""


def check_outputs(node: Node, result) -> list[Message]:
    """Normalise ``process``'s return value to a list of messages and check each is declared."""
    if result is None:
        return []
    if isinstance(result, Message):
        result = [result]
    if not isinstance(result, (list, tuple)):
        raise MessageError(f"{node.name}.process must return a message or a list of messages, got {type(result).__name__}")
    out = []
    for msg in result:
        if not isinstance(msg, Message):
            raise MessageError(f"{node.name}.process returned a {type(msg).__name__}; return avatarbooth.messages schemas")
        if msg.schema not in node.outputs and not isinstance(msg, StageError):
            raise MessageError(f"{node.name}.process returned {msg.schema}, which is not in its outputs {node.outputs}")
        out.append(msg)
    return out


def call_process(node: Node, inputs: dict[str, Message], ctx: Context) -> tuple[list[Message], bool]:
    """One work item through ``node.process`` the way every transport runs it.

    Returns (outputs, ok): the checked output messages, or — when ``process`` raised — one
    :class:`StageError` that fails the capture at this stage (``kind`` "failure" for a
    :class:`StageFailure`, "exception" for anything else, its traceback kept); the node lives on.
    The failure is logged through ``ctx.log``.
    """
    try:
        return check_outputs(node, node.process(inputs, ctx)), True
    except StageFailure as exc:
        ctx.log(f"capture failed: {exc.reason}", level="warning")
        return [StageError(stage=exc.stage or node.name, reason=exc.reason, kind="failure", node=node.name)], False
    except Exception as exc:  # noqa: BLE001 - any bug fails the capture, the node lives on
        tb = traceback.format_exc()
        ctx.log(f"process raised {type(exc).__name__}: {exc}", level="error", traceback=tb)
        return [StageError(stage=node.name, reason=f"{type(exc).__name__}: {exc}", kind="exception", node=node.name,
                           traceback=tb[-4000:])], False


def input_views(node) -> dict:
    """The decode options of ``node``'s inputs ({blob_views, array_views}), the same in a node
    process and on the in-process transport, so a node writing into a read-only input fails in
    the tests as it would in the station."""
    return {"blob_views": bool(getattr(node, "blob_views", False)), "array_views": bool(getattr(node, "array_views", False))}
