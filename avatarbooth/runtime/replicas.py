"""The bus's replica groups (DESIGN.md Messages rule 4): each group is the replicas of one node;
a work item goes to one ready replica with credit (``window`` items in flight and not yet FREE:
processed, their outputs only waiting for ACKs), round robin; a
replica whose heartbeats stop or that says BYE is dropped and its in-flight items are redelivered
first in line, and an item that stopped ``max_attempts`` replicas fails its capture instead.

:class:`Replicas` is a part of :class:`~avatarbooth.runtime.bus.Bus` (a mixin on its state:
``groups``, ``workers``, ``max_attempts``, ``heartbeat_s``, ``liveness`` and its sockets).
"""
from __future__ import annotations

import collections
import json
import time

from . import protocol as P
from .durable import Item
from .lifecycle import pid_alive


class Group:
    def __init__(self, name, inputs, join=True, window=1, join_deadline_s=None):
        self.name = name
        self.inputs = list(inputs)
        self.join = bool(join) and "*" not in self.inputs
        self.window = max(1, int(window))
        self.join_deadline_s = join_deadline_s
        self.queue: collections.deque[Item] = collections.deque()
        self.workers: list[bytes] = []
        self.pending: dict[str, dict] = {}
        self.rr = 0
        self.done = 0
        self.redelivered = 0
        self.failed = 0


class Worker:
    def __init__(self, key, info):
        self.key = key
        self.group = info.get("group") or info.get("node")
        self.node = info.get("node", self.group)
        self.replica = int(info.get("replica", 0))
        self.pid = int(info.get("pid", 0))
        self.window = max(1, int(info.get("window", 1)))
        self.address = str(info.get("address", ""))
        self.inflight: dict[bytes, Item] = {}
        self.last_seen = time.time()
        self.stats: dict = {}

    def busy(self) -> int:
        """Items in flight that count against the credit: sent and not yet FREE (an item whose
        outputs only wait for their ACKs does not keep the replica from its next one)."""
        return sum(1 for it in self.inflight.values() if not it.freed)


class Replicas:
    """Groups, their workers, credit-based dispatch and redelivery (see the module docstring)."""

    def declare(self, name, inputs, join=True, window=1, join_deadline_s=None) -> Group:
        g = self.groups.get(name)
        if g is None:
            g = self.groups[name] = Group(name, inputs, join, window, join_deadline_s)
        elif inputs and list(inputs) != g.inputs:
            g.inputs = list(inputs)
            g.join = bool(join) and "*" not in g.inputs
        return g

    def consumers(self, schema: str) -> list[Group]:
        return [g for g in self.groups.values() if schema in g.inputs or ("*" in g.inputs)]

    def on_hello(self, key, info):
        g = self.declare(info.get("group") or info["node"], info.get("inputs", []), info.get("join", True),
                         info.get("window", 1), info.get("join_deadline_s"))
        old = self.workers.get(key)
        w = Worker(key, info)
        if old is not None:
            w.inflight = old.inflight
        self.workers[key] = w
        if key not in g.workers:
            g.workers.append(key)
        self._send(key, [P.WELCOME, json.dumps({"heartbeat_s": self.heartbeat_s}).encode()])

    def drop_worker(self, key, why=""):
        w = self.workers.pop(key, None)
        if w is None:
            return
        g = self.groups.get(w.group)
        if g and key in g.workers:
            g.workers.remove(key)
        # a replica presumed dead whose process still runs (a starved heartbeat on a loaded host) is
        # not counted against the item's attempts; a vanished process is
        counts = not (self.local and w.pid and pid_alive(w.pid))
        for item in sorted(w.inflight.values(), key=lambda i: i.sent_at, reverse=True):
            item.worker = None
            item.attempts += 1 if counts else 0
            if g is None:
                self.release(item)
            elif item.attempts >= self.max_attempts:
                g.failed += 1
                self.emit_error(item.parts[0], g.name, "exception",
                                f"{g.name} stopped {item.attempts} times while processing this capture "
                                f"(crash, kill or out of memory); see the {g.name} log, fix, then reprocess it")
                self.done_items.add(item.id)
                self.finished(item)
            else:
                g.redelivered += 1
                g.queue.appendleft(item)
        self.log("info", f"replica {w.node}[{w.replica}] pid {w.pid} gone ({why}); "
                         f"{len(w.inflight)} item(s) redelivered")
        w.inflight = {}

    def dispatch(self):
        for g in self.groups.values():
            if not g.queue or not g.workers:
                continue
            n = len(g.workers)
            for _ in range(n * 4):
                if not g.queue:
                    break
                sent = False
                for i in range(n):
                    key = g.workers[(g.rr + i) % n]
                    w = self.workers.get(key)
                    if w is None or w.busy() >= w.window:
                        continue
                    item = g.queue.popleft()
                    if item.id in self.done_items:
                        self.release(item)
                        sent = True
                        break
                    header = json.dumps({"parts": [len(s.frames) for s in item.parts], "attempt": item.attempts,
                                         "ready_at": item.ready_at, "sent_at": time.time()}).encode()
                    frames = [P.WORK, item.id, header]
                    for s in item.parts:
                        frames.extend(s.frames)
                    if self._send(key, frames):
                        item.worker, item.sent_at, item.freed = key, time.time(), False
                        w.inflight[item.id] = item
                        g.rr = (g.rr + i + 1) % n
                    else:
                        g.queue.appendleft(item)
                        self.drop_worker(key, "unreachable")
                    sent = True
                    break
                if not sent or not g.workers:
                    break
                n = len(g.workers)

    def drop_silent_workers(self):
        """Replicas whose heartbeats stopped for ``liveness`` intervals are gone: their items are redelivered."""
        now = time.time()
        limit = self.liveness * self.heartbeat_s
        for key, w in list(self.workers.items()):
            if now - w.last_seen > limit:
                self.drop_worker(key, f"no heartbeat for {now - w.last_seen:.1f} s")
