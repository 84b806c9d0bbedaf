"""What the bus tells about itself (the ``bus`` commands read it): telemetry on the lossy PUB tap
(heartbeats, logs, stage errors), the ``stats`` and ``workers`` answers and the control socket's
requests. A mixin of :class:`avatarbooth.runtime.bus.Bus`, like its journal
(:class:`~avatarbooth.runtime.durable.Durable`).
"""
from __future__ import annotations

import json
import os
import sys
import time
from typing import TYPE_CHECKING

from avatarbooth.messages import Heartbeat, encode, make_envelope

if TYPE_CHECKING:   # the bus's replica record (bus.py imports this module)
    from .replicas import Worker


class Introspection:
    """The bus's telemetry and control answers; uses the Bus's sockets, groups and workers."""

    def telemetry(self, topic: str, frames):
        try:
            self.pub.send_multipart([topic.encode(), *frames], copy=False, flags=self.zmq.NOBLOCK)
        except self.zmq.ZMQError:
            pass

    def log(self, level, message, **fields):
        rec = {"time": round(time.time(), 3), "node": "bus", "level": level, "message": message, **fields}
        sys.stderr.write(json.dumps(rec, default=str) + "\n")
        sys.stderr.flush()

    def stats(self) -> dict:
        now = time.time()
        topics = {}
        for t, c in self.topic_count.items():
            times = self.topic_times[t]
            recent = [x for x in times if now - x <= 10.0]
            topics[t] = {"count": c, "bytes": self.topic_bytes[t], "rate_hz": round(len(recent) / 10.0, 3),
                         "consumers": [g.name for g in self.consumers(t)]}
        groups = {}
        for g in self.groups.values():
            groups[g.name] = {"inputs": g.inputs, "join": g.join, "queued": len(g.queue),
                              "in_flight": sum(len(self.workers[k].inflight) for k in g.workers if k in self.workers),
                              "pending_joins": len(g.pending), "replicas": len(g.workers), "done": g.done,
                              "redelivered": g.redelivered, "failed": g.failed}
        return {"bytes": self.bytes, "peak_bytes": self.peak_bytes, "queue_bytes": self.queue_bytes,
                "busy_replies": self.busy_replies, "nacks": self.nacks, "uptime_s": round(now - self.started, 1),
                "topics": topics, "groups": groups, "pid": os.getpid(), "journal": self.journal_info()}

    def workers_info(self) -> list:
        now = time.time()
        return [{"node": w.node, "group": w.group, "replica": w.replica, "pid": w.pid, "address": w.address, "in_flight": len(w.inflight),
                 "last_seen_s": round(now - w.last_seen, 2), **w.stats} for w in self.workers.values()]

    def on_ctl(self, frames):
        ident, rest = frames[0], frames[1:]
        delim = []
        if rest and len(rest[0]) == 0:
            delim, rest = [b""], rest[1:]
        try:
            req = json.loads(bytes(rest[0])) if rest else {}
            cmd = req.get("cmd")
            if cmd == "stats":
                rep = self.stats()
            elif cmd == "workers":
                rep = {"workers": self.workers_info()}
            elif cmd == "ping":
                rep = {"ok": True}
            elif cmd == "runs":
                rep = {"durable": self.journal is not None, "runs": dict(self.runs), "journal_error": self.journal_error}
            else:
                rep = {"error": f"unknown bus command {cmd!r}; use stats, workers, runs or ping"}
        except (ValueError, AttributeError, IndexError, RecursionError) as exc:
            rep = {"error": f"bad control request: {str(exc)[:200]}"}
        self.ctl.send_multipart([ident, *delim, json.dumps(rep, default=str).encode()])

    def publish_heartbeat(self, w: Worker) -> None:
        """A typed Heartbeat of one replica on the telemetry PUB (``avatarbooth bus echo Heartbeat``)."""
        s = w.stats if isinstance(w.stats, dict) else {}
        try:
            msg = Heartbeat(node=w.node, replica=w.replica, pid=w.pid, state=str(s.get("state", "")),
                            processed=int(s.get("processed", 0)), failed=int(s.get("failed", 0)),
                            busy_s=float(s.get("busy_s", 0.0)))
        except (TypeError, ValueError, OverflowError):
            return   # a replica's stats this bus cannot read: its liveness still counts
        self.telemetry(msg.schema, encode(msg, make_envelope(msg, "", producer=w.node)))
