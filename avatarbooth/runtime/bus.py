"""The bus: a broker that makes the station's work edges lose nothing (DESIGN.md Messages rule 4).

Majordomo / Paranoid-Pirate style over ROUTER/DEALER (protocol in ``protocol.py``; replica groups,
dispatch and redelivery in ``replicas.py``, the journal side in ``durable.py``):

- A producer PUTs each output; the bus validates it strictly (without copying its frames),
  stores it, and ACKs. A malformed message is NACKed with the reason (and, when its envelope
  names a capture, a StageError fails that capture) — the bus lives on.
- Each *group* (the replicas of one node) declares its input schemas. The bus fans every stored
  message out to every group consuming its schema. A group with several inputs is a *join*: the
  bus collects one message of each input per run (capture) and delivers the bundle, so workers
  stay stateless; a join that is not complete within its deadline fails the capture.
- Within a group, a work item goes to one ready replica with credit (``window`` items in flight
  per replica, 1 by default). The replica sends DONE only after ``process`` finished and all its
  outputs were ACKed; it says FREE as soon as ``process`` is over and its outputs are sent, so
  its next item comes while their records are fsync'd (the item stays in flight until DONE). When a replica's heartbeats stop (``liveness`` intervals) or it says BYE,
  its in-flight items are redelivered, first in line; an item that killed ``max_attempts``
  replicas fails its capture instead of killing more.
- Idempotency: one work item per (group, run) for join groups, outputs deduplicated per
  (work item, output index), so a redelivered item never produces a result twice.
- Backpressure: everything the bus holds is counted in bytes. A source PUT beyond
  ``queue_bytes`` (or a derived PUT beyond twice that) gets BUSY and is resent by the producer
  later, so memory stays bounded however slow a consumer is.
- Durability: with a journal (``journal.py``; the launcher keeps one in ``OUT/.bus-journal``)
  every stored message, DONE and terminal capture is written to disk and a PUT is ACKed only
  after its record is fsync'd (one fsync per batch read). A bus restarted after ``kill -9`` (or a
  station restarted after a power cut) replays it and holds what it held: queued and in-flight
  items (redelivered), half-complete joins, and the output keys it deduplicates on — so every
  capture in flight finishes once. A full or read-only journal folder makes PUTs BUSY (nothing
  is acknowledged that is not on disk) and is named in ``stats`` and the log. Records of a run
  are dead once its terminal CaptureStatus is stored; compaction drops them.
- Every stored message is also published on the PUB telemetry socket for taps (echo, topics,
  record), and so are the nodes' Log records and a Heartbeat per replica heartbeat; the work
  path never depends on PUB. Its send HWM is 16 messages per subscriber (ZeroMQ
  counts messages, not bytes), so a stalled tap holds at most 16 large messages in the bus and
  then misses messages — taps are lossy by design; the ``recorder`` node is the lossless way.
"""
from __future__ import annotations

import collections
import json
import sys
import time

from avatarbooth.messages import (TERMINAL_STATES, MessageError, StageError, decode, decode_envelope, encode,
                                  make_envelope)

from . import journal as J
from . import protocol as P
from .durable import Durable, Item, LRUSet, Stored
from .introspection import Introspection
from .lifecycle import Lifecycle
from .replicas import Group, Replicas


class Bus(Replicas, Durable, Introspection):
    def __init__(self, endpoints: dict, *, queue_bytes: int = 256 << 20, heartbeat_s: float = 1.0,
                 liveness: int = 3, join_deadline_s: float = 30.0, max_attempts: int = 3,
                 groups: list | None = None, hwm: int = 16, curve: dict | None = None, journal: dict | None = None):
        import zmq

        self.zmq = zmq
        self.ctx = zmq.Context.instance()
        self.endpoints = endpoints
        self.queue_bytes = int(queue_bytes)
        self.heartbeat_s = float(heartbeat_s)
        self.liveness = int(liveness)
        self.join_deadline_s = float(join_deadline_s)
        self.max_attempts = int(max_attempts)
        self.groups: dict[str, Group] = {}
        self.workers: dict[bytes, Worker] = {}
        self.bytes = 0
        self.peak_bytes = 0
        self.busy_replies = 0
        self.nacks = 0
        self.seen_outputs = LRUSet()
        self.seen_items = LRUSet()
        self.done_items = LRUSet()
        self.failed_runs = LRUSet(20_000)
        self.topic_count = collections.Counter()
        self.topic_bytes = collections.Counter()
        self.topic_times: dict[str, collections.deque] = collections.defaultdict(lambda: collections.deque(maxlen=2000))
        self.started = time.time()
        #: the workers run on this host (ipc:// or loopback tcp), so their pids can be checked
        self.local = endpoints["work"].startswith("ipc://") or "127.0.0.1" in endpoints["work"] or "localhost" in endpoints["work"]
        for g in groups or []:
            self.declare(g["name"], g.get("inputs", []), g.get("join", True), g.get("window", 1), g.get("join_deadline_s"))
        self.init_journal(journal)

        self.work = self.ctx.socket(zmq.ROUTER)
        self.work.setsockopt(zmq.ROUTER_MANDATORY, 1)
        self.work.setsockopt(zmq.SNDHWM, 0)
        self.work.setsockopt(zmq.RCVHWM, 0)
        self.hb = self.ctx.socket(zmq.ROUTER)
        self.ctl = self.ctx.socket(zmq.ROUTER)
        self.pub = self.ctx.socket(zmq.PUB)
        self.pub.setsockopt(zmq.SNDHWM, hwm)
        for s in (self.work, self.hb, self.ctl, self.pub):
            P.set_common(s, 0)
            P.curve_server(s, curve)
        self.work.bind(endpoints["work"])
        self.hb.bind(endpoints["hb"])
        self.ctl.bind(endpoints["ctl"])
        self.pub.bind(endpoints["pub"])

    # ------------------------------------------------------------------ storing and routing
    def hold(self, stored: Stored):
        if stored.refs == 0:
            self.bytes += stored.nbytes
            self.peak_bytes = max(self.peak_bytes, self.bytes)
            if stored.rid:
                self.held.add(stored.rid)
        stored.refs += 1

    def unhold(self, stored: Stored):
        stored.refs -= 1
        if stored.refs == 0:
            self.bytes -= stored.nbytes
            stored.frames = None
            if stored.rid:
                self.held.discard(stored.rid)
                self.compact_due = True

    def release(self, item: Item):
        for s in item.parts:
            self.unhold(s)
        item.parts = []

    def route(self, stored: Stored):
        env = stored.env
        if not self.replaying:
            self.telemetry(env.schema, stored.frames)
            self.topic_count[env.schema] += 1
            self.topic_bytes[env.schema] += stored.nbytes
            self.topic_times[env.schema].append(time.time())
        if env.schema == "StageError":
            self.failed_runs.add(stored.run_key)
            for g in self.groups.values():
                p = g.pending.pop(stored.run_key, None)
                if p:
                    for s in p["parts"].values():
                        self.unhold(s)
        elif env.schema == "CaptureStatus" and stored.run_key and self.journal is not None:
            try:
                state = decode(stored.frames)[1].state
            except MessageError:
                state = ""
            if state in TERMINAL_STATES:
                self.end_run(stored.run_key, env.capture_id)
        for g in self.consumers(env.schema):
            if g.join and len(g.inputs) > 1:
                if stored.run_key in self.failed_runs and env.schema != "StageError":
                    continue
                p = g.pending.get(stored.run_key)
                if p is None:
                    if (g.name, stored.run_key) in self.seen_items:
                        continue  # this capture's join already ran (duplicate input)
                    p = g.pending[stored.run_key] = {"t0": time.time(), "parts": {}}
                if env.schema in p["parts"]:
                    continue
                self.hold(stored)
                p["parts"][env.schema] = stored
                if all(s in p["parts"] for s in g.inputs):
                    del g.pending[stored.run_key]
                    parts = [p["parts"][s] for s in g.inputs]
                    key = (g.name, stored.run_key)
                    if self.seen_items.add(key):
                        g.queue.append(Item(g.name, parts, key))
                    else:
                        for s in parts:
                            self.unhold(s)
            else:
                key = (g.name, stored.run_key, env.schema) if g.join else (g.name, env.msg_id or f"record {stored.rid or id(stored)}")
                if not self.seen_items.add(key):
                    continue
                self.hold(stored)
                g.queue.append(Item(g.name, [stored], key))

    def emit_error(self, like: Stored | None, stage: str, kind: str, reason: str, capture_id="", run_id=""):
        """Fail a capture from inside the bus (deadline, poison item, malformed message)."""
        msg = StageError(stage=stage, reason=reason, kind=kind, node="bus")
        if like is not None:
            capture_id, run_id, overrides = like.env.capture_id, like.env.run_id, like.env.overrides
        else:
            overrides = {}
        env = make_envelope(msg, capture_id, producer="bus", run_id=run_id, overrides=overrides)
        frames = encode(msg, env)
        stored = Stored(env, frames, sum(len(f) for f in frames))
        try:
            self.store(stored)
        except J.JournalError as exc:       # held in memory only: the capture still fails now
            self.journal_failed(exc)
            self.route(stored)


    # ------------------------------------------------------------------ commands
    def on_put(self, key, frames):
        if len(frames) < 3:
            self._send(key, [P.NACK, frames[0] if frames else b"", b"PUT needs seq, work_id and a message"])
            return
        seq, work_id, body = frames[0], frames[1], frames[2:]
        seq_b = seq.bytes if hasattr(seq, "bytes") else bytes(seq)
        wid = work_id.bytes if hasattr(work_id, "bytes") else bytes(work_id)
        try:
            env, _ = decode(body, materialize=False)
        except MessageError as exc:
            self.nacks += 1
            self._send(key, [P.NACK, seq_b, str(exc).encode()])
            w = self.workers.get(key)
            try:
                bad_env = decode_envelope(body[0])
            except MessageError:
                bad_env = None
            if bad_env is not None and bad_env.capture_id:
                self.emit_error(None, w.group if w else (bad_env.producer or "bus"), "bad_message",
                                f"a malformed {bad_env.schema} message was refused: {exc}",
                                capture_id=bad_env.capture_id, run_id=bad_env.run_id)
            return
        nbytes = sum(len(f.buffer) if hasattr(f, "buffer") else len(f) for f in body)
        if wid:
            out_key = f"{wid.hex()}:{seq_b.split(b':')[0].decode(errors='replace')}"
        else:
            out_key = f"m:{env.msg_id}" if env.msg_id else f"s:{seq_b.hex()}"
        if out_key in self.seen_outputs:
            self.ack(key, seq_b)        # a resend or a redelivered item's duplicate
            return
        # sources get the budget, outputs of work in progress (and small control messages) twice
        # that, so a pipeline full of work can always finish it (no backpressure deadlock)
        limit = self.queue_bytes * (2 if wid or nbytes < 65536 else 1)
        if self.bytes > 0 and self.bytes + nbytes > limit:
            self.busy_replies += 1
            self._send(key, [P.BUSY, seq_b])
            return
        try:
            self.store(Stored(env, body, nbytes), out_key)
        except J.JournalError as exc:      # not durable, so not acknowledged: the producer sends it again
            self.journal_failed(exc)
            self.busy_replies += 1
            self._send(key, [P.BUSY, seq_b])
            return
        if self.journal_error and time.time() - self.journal_error_at > 1.0:
            self.log("info", f"the bus journal folder {self.journal.folder} takes records again")
            self.journal_error = ""
        self.ack(key, seq_b)

    def on_done(self, key, work_id):
        w = self.workers.get(key)
        item = w.inflight.pop(work_id, None) if w else None
        if item is None:   # finished by a replica we had given up on: find it wherever it is now
            for other in self.workers.values():
                if work_id in other.inflight:
                    item = other.inflight.pop(work_id)
                    break
            else:
                for g in self.groups.values():
                    for it in g.queue:
                        if it.id == work_id:
                            item = it
                            g.queue.remove(it)
                            break
                    if item:
                        break
        if item is not None and self.done_items.add(work_id):
            self.groups[item.group].done += 1
            self.finished(item)

    def check_liveness(self):
        """Replicas whose heartbeats stopped, and joins past their deadline (which fail their capture)."""
        self.drop_silent_workers()
        self.expire_joins()

    def expire_joins(self):
        now = time.time()
        for g in self.groups.values():
            deadline = g.join_deadline_s or self.join_deadline_s
            for run_key, p in list(g.pending.items()):
                if now - p["t0"] > deadline:
                    del g.pending[run_key]
                    parts = list(p["parts"].values())
                    missing = [s for s in g.inputs if s not in p["parts"]]
                    self.seen_items.add((g.name, run_key))
                    g.failed += 1
                    self.emit_error(parts[0], g.name, "deadline",
                                    f"{g.name} waited {deadline:.0f} s for {', '.join(missing)} of this capture; "
                                    f"the stage producing it is down or too slow — check `avatarbooth bus nodes`, then reprocess")
                    for s in parts:
                        self.unhold(s)

    def _send(self, key, frames) -> bool:
        try:
            self.work.send_multipart([key, *frames], copy=False)
            return True
        except self.zmq.ZMQError as exc:
            if exc.errno == self.zmq.EHOSTUNREACH:
                return False
            raise

    # ------------------------------------------------------------------ main loop
    def serve(self, stop) -> None:
        zmq = self.zmq
        poller = zmq.Poller()
        poller.register(self.work, zmq.POLLIN)
        poller.register(self.hb, zmq.POLLIN)
        poller.register(self.ctl, zmq.POLLIN)
        last_check = 0.0
        while not stop.is_set():
            events = dict(poller.poll(1 if self.syncing is not None else 100))   # an fsync in flight: ACK soon
            if self.hb in events:
                for _ in range(1000):
                    try:
                        f = self.hb.recv_multipart(zmq.NOBLOCK)
                    except zmq.Again:
                        break
                    self.on_hb(f)
            if self.work in events:
                for _ in range(200):
                    try:
                        f = self.work.recv_multipart(zmq.NOBLOCK, copy=False)
                    except zmq.Again:
                        break
                    try:
                        self.on_work(f)
                    except Exception as exc:  # noqa: BLE001 — a bug here must not take the station down
                        import traceback

                        self.log("error", f"bus error handling a {f[1].bytes[:8]!r} message: {exc!r}",
                                 traceback=traceback.format_exc())
                self.commit()     # one fsync for the whole batch, then its ACKs
            if self.ctl in events:
                while True:
                    try:
                        f = self.ctl.recv_multipart(zmq.NOBLOCK)
                    except zmq.Again:
                        break
                    self.on_ctl(f)
            now = time.time()
            try:
                if now - last_check > 0.1:
                    last_check = now
                    self.check_liveness()
                    if self.compact_due:
                        self.compact()
                self.commit()
                self.dispatch()
            except Exception as exc:  # noqa: BLE001
                import traceback

                self.log("error", f"bus error in liveness/dispatch: {exc!r}", traceback=traceback.format_exc())

    def on_hb(self, f):
        if len(f) < 3:
            return
        ident, key = f[0], f[2]
        w = self.workers.get(key)
        if w is not None:
            w.last_seen = time.time()
            try:
                w.stats = P.parse_stats(f[3]) if len(f) > 3 else {}
            except P.ProtocolError:
                pass
            self.publish_heartbeat(w)
        self.hb.send_multipart([ident, P.HB, b"ok" if w is not None else b"unknown"])

    def on_work(self, f):
        key = f[0].bytes
        if len(f) < 2:
            return
        cmd = f[1].bytes
        w = self.workers.get(key)
        if w is not None:
            w.last_seen = time.time()
        if cmd == P.PUT:
            self.on_put(key, f[2:])
        elif cmd == P.DONE and len(f) > 2:
            self.on_done(key, f[2].bytes)
        elif cmd == P.FREE and len(f) > 2:
            item = w.inflight.get(f[2].bytes) if w is not None else None
            if item is not None:
                item.freed = True
        elif cmd == P.HELLO and len(f) > 2:
            try:
                info = P.parse_hello(f[2].bytes)
            except P.ProtocolError as exc:
                self._send(key, [P.NACK, b"", f"bad HELLO: {exc}".encode()])
                return
            info["address"] = ""
            if self.endpoints["work"].startswith("tcp://"):
                try:   # where the replica connects from (its host's address), for `avatarbooth nodes`
                    info["address"] = f[2].get("Peer-Address") or ""
                except (self.zmq.ZMQError, AttributeError):
                    pass
            self.on_hello(key, info)
        elif cmd == P.BYE:
            self.drop_worker(key, "said goodbye")
        elif cmd == P.TEL and len(f) > 4:
            try:
                env = decode_envelope(f[3])
                self.telemetry(env.schema, f[3:])
            except MessageError:
                pass
        else:
            self._send(key, [P.NACK, b"", f"unknown command {cmd[:20]!r}; see avatarbooth.runtime.protocol".encode()])

    def close(self):
        try:
            self.commit()
        except Exception:  # noqa: BLE001 — closing: the peers resend what was not acknowledged
            pass
        for s in (self.work, self.hb, self.ctl, self.pub):
            s.close(0)
        if self.journal is not None:
            self.journal.close()
        P.stop_authenticators()


def main(argv=None) -> int:
    """``python -m avatarbooth.runtime.bus SPEC_JSON``: run the bus until SIGINT/SIGTERM."""
    argv = sys.argv[1:] if argv is None else argv
    spec = json.loads(argv[0])
    life = Lifecycle(spec.get("parent_pid")).install()
    bus = Bus(spec["endpoints"], queue_bytes=spec.get("queue_bytes", 256 << 20), heartbeat_s=spec.get("heartbeat_s", 1.0),
              liveness=spec.get("liveness", 3), join_deadline_s=spec.get("join_deadline_s", 30.0),
              max_attempts=spec.get("max_attempts", 3), groups=spec.get("groups"), curve=spec.get("curve"),
              journal=spec.get("journal"))
    from .profiling import from_environment

    profile = from_environment("bus", idle=("poll",), interval=0.005)
    if profile is not None:   # profile mode: the whole loop (its top costs leave out the idle poll)
        bus.serve = profile.wrap(bus.serve)
    life.serving()
    Lifecycle.signal_ready(spec.get("ready_fd"))
    try:
        bus.serve(life.stop)
    finally:
        if profile is not None:   # first: the launcher's stop grace is short
            profile.write()
        bus.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
