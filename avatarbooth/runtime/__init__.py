"""The station runtime: nodes as processes exchanging typed messages over ZeroMQ.

Stage code needs only::

    from avatarbooth.runtime import Node, StageFailure, Context
    from avatarbooth.runtime.testing import run_inline          # unit tests without sockets

The transport (``bus``: a broker with acknowledged, redelivered, byte-bounded work queues and
capture_id joins), the node process (``worker``), the launcher (``avatarbooth.launch``) and the
command line (``commands``) are built on that API; see DESIGN.md "Messages and transport".
"""
from .node import Context, Node, StageFailure, check_outputs  # noqa: F401

__all__ = ["Node", "StageFailure", "Context"]
