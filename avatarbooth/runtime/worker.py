"""One node process: connects a :class:`Node` to the bus (protocol in ``protocol.py``).

``python -m avatarbooth.runtime.worker SPEC_JSON`` (the launcher does this) with SPEC =
{node: "module:Class", name, group, replica, params, endpoints: {work, hb}, heartbeat_s, window,
ready_fd, parent_pid}.

The main loop is a plain loop over incoming work items (dora's style): decode strictly, call
``process``, PUT each output and wait for its ACK (resending on BUSY: backpressure), then DONE.
A heartbeat thread with its own socket keeps the bus informed while ``process`` runs.
"""
from __future__ import annotations

import collections
import importlib
import itertools
import json
import os
import sys
import threading
import time
import traceback
import uuid

from avatarbooth.messages import (Log, Message, MessageError, StageError, TraceEntry, decode, decode_envelope,
                                  encode, make_envelope)

from . import protocol as P
from .lifecycle import Lifecycle, fail
from .node import Context, Node, call_process, input_views


def resolve_node_class(target: str) -> type[Node]:
    """"package.module:Class" (or "package.module" holding exactly one Node subclass) -> the class."""
    mod_name, _, cls_name = target.partition(":")
    try:
        module = importlib.import_module(mod_name)
    except ImportError as exc:
        raise ImportError(f"node {target!r}: cannot import {mod_name} ({exc})") from exc
    if cls_name:
        cls = getattr(module, cls_name, None)
        if cls is None:
            raise ImportError(f"node {target!r}: {mod_name} has no {cls_name}")
        return cls
    explicit = getattr(module, "NODE", None)
    if isinstance(explicit, type) and issubclass(explicit, Node):
        return explicit
    found = [c for c in vars(module).values() if isinstance(c, type) and issubclass(c, Node) and c is not Node
             and c.__module__ == module.__name__]
    if len(found) != 1:
        raise ImportError(f"node {target!r}: {mod_name} defines {len(found)} Node classes; name one as {mod_name}:Class")
    return found[0]


class BusBusy(RuntimeError):
    """The bus's byte budget is full (``publish(..., wait_busy=False)``): try again later."""


class Runtime:
    """The socket side of one node process."""

    def __init__(self, node: Node, spec: dict, life: Lifecycle):
        import zmq

        self.zmq = zmq
        self.zmq_context = zmq.Context.instance()
        self.node = node
        self.spec = spec
        self.life = life
        self.group = spec.get("group") or node.name
        self.replica = int(spec.get("replica", 0))
        self.heartbeat_s = float(spec.get("heartbeat_s", 1.0))
        self.ack_timeout_s = float(spec.get("ack_timeout_s", 10.0))
        self.key = f"{self.group}.{self.replica}.{os.getpid()}.{uuid.uuid4().hex[:6]}".encode()
        self.work = self.zmq_context.socket(zmq.DEALER)
        self.work.setsockopt(zmq.IDENTITY, self.key)
        self.work.setsockopt(zmq.SNDHWM, 0)
        self.work.setsockopt(zmq.RCVHWM, 0)
        P.set_common(self.work, 200)
        P.curve_client(self.work, spec.get("curve"))
        self.work.connect(spec["endpoints"]["work"])
        self.seq = itertools.count(1)
        self.backlog: collections.deque = collections.deque()
        #: PUTs sent with ``wait_ack=False``, by seq: [frames, work_id, sent at, resend at (after a BUSY), schema]
        self.unacked: dict[bytes, list] = {}
        #: work id -> seqs of its outputs not yet ACKed (its DONE waits for them)
        self.undone: dict[bytes, set] = {}
        self.rehello = threading.Event()
        self.stats = {"state": "starting", "processed": 0, "failed": 0, "busy_s": 0.0, "node": node.name,
                      "replica": self.replica, "pid": os.getpid()}
        self.hb_thread = threading.Thread(target=self._heartbeat, name="heartbeat", daemon=True)
        self.busy_since = 0.0
        node.log = self.logger   # node.log(...) goes to the log file and the telemetry bus

    # ------------------------------------------------------------------ registration
    def hello(self, timeout_s: float = 30.0) -> None:
        info = {"node": self.node.name, "group": self.group, "replica": self.replica, "pid": os.getpid(),
                "inputs": list(self.node.inputs), "outputs": list(self.node.outputs),
                "join": getattr(self.node, "join", True), "window": int(self.spec.get("window", 1)),
                "join_deadline_s": self.node.join_deadline_s}
        deadline = time.time() + timeout_s
        while not self.life.stop.is_set():
            self.work.send_multipart([P.HELLO, json.dumps(info).encode()])
            t_end = min(deadline, time.time() + 2.0)
            while time.time() < t_end and not self.life.stop.is_set():
                if self.work.poll(100):
                    frames = self.work.recv_multipart(copy=False)
                    if frames[0].bytes == P.WELCOME:
                        self.rehello.clear()
                        return
                    self.backlog.append(frames)
            if time.time() >= deadline:
                hint = (" and is this host's client.key in the bus host's allowed/ folder (CURVE gives an unknown key "
                        "no answer)" if self.spec.get("curve") else "")
                raise TimeoutError(f"{self.node.name}: no answer from the bus at {self.spec['endpoints']['work']} "
                                   f"within {timeout_s:.0f} s; is the station running{hint}?")

    def _heartbeat(self):
        zmq = self.zmq
        sock = self.zmq_context.socket(zmq.DEALER)
        P.set_common(sock, 0)
        P.curve_client(sock, self.spec.get("curve"))
        sock.connect(self.spec["endpoints"]["hb"])
        timeout_s = self.spec.get("timeout_s")
        try:
            while not self.life.stop.is_set():
                busy_for = time.time() - self.busy_since if self.stats["state"] == "busy" else 0.0
                if timeout_s and busy_for > float(timeout_s):
                    # health kill (dora-style): process() hung; exit so the bus redelivers the item
                    # and the launcher restarts this replica by its policy
                    self.logger(f"process() has run {busy_for:.1f} s, over timeout_s={timeout_s}; exiting so the "
                                f"capture is redelivered", level="error")
                    os._exit(70)
                sock.send_multipart([P.HB, self.key, json.dumps(self.stats).encode()])
                if sock.poll(int(self.heartbeat_s * 1000)):
                    rep = sock.recv_multipart()
                    if len(rep) > 1 and rep[1] == b"unknown":
                        self.rehello.set()
                    self.life.stop.wait(self.heartbeat_s * 0.5)
        finally:
            sock.close(0)

    # ------------------------------------------------------------------ sending
    def publish(self, msg: Message, capture_id: str, *, run_id: str = "", overrides=None, trace=None,
                work_id: bytes = b"", k: int | None = None, wait_busy: bool = True, wait_ack: bool = True) -> bytes | None:
        """PUT one message and wait for its ACK; BUSY -> wait and resend (backpressure), or raise
        :class:`BusBusy` when ``wait_busy`` is False. ``wait_ack=False`` (a node's status reports,
        which nothing waits for): send and return; the ACK is taken when it comes, and the PUT is
        sent again after a BUSY or when no ACK came within ``ack_timeout_s`` (see :meth:`resend_unacked`);
        returns its seq."""
        env = make_envelope(msg, capture_id, producer=self.node.name, run_id=run_id, trace=trace, overrides=overrides)
        frames = encode(msg, env)
        n = next(self.seq)
        seq = f"{k if k is not None else 'x'}:{n}".encode()
        if not wait_ack:
            self.work.send_multipart([P.PUT, seq, work_id, *frames], copy=False)
            self.unacked[seq] = [frames, work_id, time.time(), 0.0, msg.schema]
            return seq
        delay = 0.02
        t_busy = None
        while True:
            self.work.send_multipart([P.PUT, seq, work_id, *frames], copy=False)
            t_sent = time.time()
            bus_was_known = not self.rehello.is_set()
            reply = None
            while reply is None:
                if self.work.poll(100):
                    fr = self.work.recv_multipart(copy=False)
                    cmd = fr[0].bytes
                    if cmd in (P.ACK, P.BUSY, P.NACK) and len(fr) > 1 and fr[1].bytes == seq:
                        reply = cmd, fr
                    elif cmd in (P.ACK, P.BUSY, P.NACK):
                        self.settle(cmd, fr)
                    elif cmd == P.WORK:
                        self.backlog.append(fr)
                elif bus_was_known and self.rehello.is_set():
                    break   # a restarted bus does not know us: the PUT may have died with the old one, resend now
                elif time.time() - t_sent > self.ack_timeout_s:
                    if self.life.stop.is_set():   # stopping and the bus is gone: do not wait for ever
                        raise InterruptedError(f"stopping: the bus did not acknowledge {msg.schema} within "
                                               f"{self.ack_timeout_s:.0f} s; the item will be redelivered")
                    break   # resend the same message (the bus deduplicates it)
                if self.life.stop.is_set() and t_busy is not None:
                    raise InterruptedError("stopping while the bus was full; the item will be redelivered")
            if reply is None:
                continue
            cmd, fr = reply
            if cmd == P.ACK:
                if t_busy is not None:
                    self.stats["busy_s"] += time.time() - t_busy
                return
            if cmd == P.NACK:
                raise MessageError(f"the bus refused {msg.schema}: {fr[2].bytes.decode(errors='replace')}")
            if not wait_busy:
                raise BusBusy(f"the bus is full; {msg.schema} not sent")
            t_busy = t_busy or time.time()
            if self.life.stop.wait(delay):
                raise InterruptedError("stopping while the bus was full; the item will be redelivered")
            delay = min(delay * 2, 0.5)

    def settle(self, cmd: bytes, fr) -> None:
        """The bus's reply to a PUT sent without waiting: ACK -> done, BUSY -> send again in
        0.1 s, NACK -> logged (the message was malformed; nothing to resend). A work item whose
        last output this settles is DONE."""
        seq = fr[1].bytes if len(fr) > 1 else b""
        entry = self.unacked.get(seq)
        if entry is None:
            if cmd == P.NACK:
                self.logger(f"bus: {fr[-1].bytes.decode(errors='replace')}", level="warning")
            return
        if cmd == P.BUSY:
            entry[3] = time.time() + 0.1
            return
        del self.unacked[seq]
        if cmd == P.NACK:   # the bus failed the capture with the reason (a StageError) if it could name it
            self.logger(f"the bus refused {entry[4]}: {fr[-1].bytes.decode(errors='replace')}", level="error")
        work_id = entry[1]
        waiting = self.undone.get(work_id)
        if waiting is not None:
            waiting.discard(seq)
            if not waiting:       # every output of the item is stored: it is done
                del self.undone[work_id]
                self.work.send_multipart([P.DONE, work_id])

    def resend_unacked(self, everything: bool = False) -> None:
        """PUTs sent without waiting whose BUSY wait is over, or with no answer within
        ``ack_timeout_s`` (``everything``: all of them, to a bus restarted since); the bus
        deduplicates a PUT it already stored."""
        now = time.time()
        for seq, entry in list(self.unacked.items()):
            frames, work_id, sent, retry_at, _schema = entry
            if everything or (retry_at and now >= retry_at) or (not retry_at and now - sent > self.ack_timeout_s):
                self.work.send_multipart([P.PUT, seq, work_id, *frames], copy=False)
                entry[2], entry[3] = now, 0.0

    def telemetry(self, msg: Message, capture_id: str = "") -> None:
        env = make_envelope(msg, capture_id, producer=self.node.name)
        try:
            self.work.send_multipart([P.TEL, b"", *encode(msg, env)], flags=self.zmq.NOBLOCK)
        except self.zmq.ZMQError:
            pass

    def logger(self, message, level="info", **fields):
        rec = {"time": round(time.time(), 3), "node": self.node.name, "replica": self.replica, "level": level,
               "message": message, **fields}
        try:
            sys.stderr.write(json.dumps(rec, default=str) + "\n")
            sys.stderr.flush()
        except (OSError, ValueError):
            pass
        if threading.current_thread() is threading.main_thread():
            try:
                self.telemetry(Log(node=self.node.name, level=level if level in ("debug", "info", "warning", "error") else "info",
                                   message=str(message), fields={k: v for k, v in fields.items() if isinstance(v, (str, int, float, bool))}),
                               capture_id=str(fields.get("capture_id", "")))
            except Exception:
                pass

    # ------------------------------------------------------------------ work
    def handle_work(self, frames) -> None:
        work_id = frames[1].bytes
        try:
            counts, ready_at, sent_at = P.parse_work_header(frames[2].bytes, len(frames) - 3)
        except P.ProtocolError as exc:
            self.logger(f"malformed WORK frame from the bus ({exc}); ignored", level="error")
            return
        rest = frames[3:]
        inputs, envelopes, bad = {}, {}, None
        first_env = None
        pos = 0
        for c in counts:
            part = rest[pos:pos + c]
            pos += c
            try:
                env, msg = decode(part, **input_views(self.node))
                first_env = first_env or env
                inputs[env.schema] = msg
                envelopes[env.schema] = env
            except MessageError as exc:
                bad = str(exc)
                if first_env is None:
                    try:
                        first_env = decode_envelope(part[0])
                    except (MessageError, IndexError):
                        pass
        if first_env is None:   # not even an envelope: answer with an error no capture owns
            self.logger(f"undecodable work item: {bad}", level="error")
        capture_id, run_id, overrides = ((first_env.capture_id, first_env.run_id, first_env.overrides)
                                         if first_env is not None else ("", "", {}))
        trace = merge_traces([e.trace for e in envelopes.values()])
        t0 = time.time()
        self.busy_since = t0
        self.stats["state"] = "busy"
        outputs: list[Message]
        k_counter = itertools.count()
        if bad is not None:
            outputs = [StageError(stage=self.node.name, reason=f"received a malformed message: {bad}",
                                  kind="bad_message", node=self.node.name)]
            self.stats["failed"] += 1
        else:
            ctx = Context(capture_id, run_id=run_id, overrides=overrides, params=self.node.params, node=self.node.name,
                          replica=self.replica, envelopes=envelopes, logger=self.logger,
                          publisher=lambda m, capture_id, run_id, overrides: self.publish(
                              m, capture_id, run_id=run_id, overrides=overrides, trace=trace, work_id=work_id, k=next(k_counter)))
            outputs, ok = call_process(self.node, inputs, ctx)
            self.stats["processed" if ok else "failed"] += 1
        ms = (time.time() - t0) * 1e3
        input_at = max((e.created_at for e in envelopes.values()), default=0.0)
        trace = trace + [TraceEntry(stage=self.node.name, replica=self.replica, started_at=t0, ms=ms,
                                    input_at=input_at, ready_at=ready_at, sent_at=sent_at)]
        # the outputs go without waiting for their ACKs (the bus fsyncs their records first): FREE
        # gets this replica its next item meanwhile, DONE follows once every output is ACKed
        # (settle), so a crash before then still has the bus redeliver the item
        seqs = {self.publish(out, capture_id, run_id=run_id, overrides=overrides, trace=trace, work_id=work_id,
                             k=next(k_counter), wait_ack=False) for out in outputs}
        if seqs:
            self.undone[work_id] = seqs
            self.settle_earlier(work_id)
            self.work.send_multipart([P.FREE, work_id])
        else:
            self.work.send_multipart([P.DONE, work_id])
        self.stats["state"] = "ready"

    def settle_earlier(self, work_id: bytes) -> None:
        """Wait until no item but ``work_id`` has outputs without an ACK: one item's outputs at
        most wait while the next is processed, so a full bus (BUSY) still stops this replica
        (backpressure) and holds at most two items' outputs in it."""
        t_busy = None
        while any(w != work_id for w in self.undone):
            if self.work.poll(100):
                fr = self.work.recv_multipart(copy=False)
                cmd = fr[0].bytes
                if cmd in (P.ACK, P.BUSY, P.NACK):
                    self.settle(cmd, fr)
                elif cmd == P.WORK:
                    self.backlog.append(fr)
            t_busy = t_busy or (time.time() if any(e[3] for e in self.unacked.values()) else None)
            if self.rehello.is_set():
                return    # a restarted bus: the serve loop registers again and resends them all
            self.resend_unacked()
            if self.life.stop.is_set():
                raise InterruptedError("stopping while outputs waited for the bus; their items will be redelivered")
        if t_busy is not None:
            self.stats["busy_s"] += time.time() - t_busy

    def serve(self) -> None:
        zmq = self.zmq
        self.hello()
        self.hb_thread.start()
        self.stats["state"] = "ready"
        self.node.start(self)
        extra = list(self.node.sockets())
        poller = zmq.Poller()
        poller.register(self.work, zmq.POLLIN)
        for sock, _ in extra:
            poller.register(sock, zmq.POLLIN)
        handlers = {sock: h for sock, h in extra}
        Lifecycle.signal_ready(self.spec.get("ready_fd"))
        last_tick = 0.0
        while not self.life.stop.is_set():
            if self.rehello.is_set():
                self.hello()
                self.resend_unacked(everything=True)
            if self.backlog:
                frames = self.backlog.popleft()
                events = {}
            else:
                events = dict(poller.poll(100))
                frames = None
                if self.work in events:
                    frames = self.work.recv_multipart(copy=False)
            try:
                if frames is not None:
                    cmd = frames[0].bytes
                    if cmd == P.WORK and len(frames) >= 3:
                        self.handle_work(frames)
                    elif cmd in (P.ACK, P.BUSY, P.NACK):
                        self.settle(cmd, frames)
                for sock, handler in handlers.items():
                    if sock in events:
                        handler(sock)
                now = time.time()
                if now - last_tick >= 0.1:
                    last_tick = now
                    self.node.tick()
                    if self.unacked:
                        self.resend_unacked()
            except InterruptedError as exc:
                self.logger(str(exc), level="warning")
                break
        try:
            self.work.send_multipart([P.BYE], flags=zmq.NOBLOCK)
        except zmq.ZMQError:
            pass

    def close(self):
        self.life.stop.set()
        if self.hb_thread.is_alive():
            self.hb_thread.join(timeout=2 * self.heartbeat_s + 1)
        self.work.close(200)
        P.stop_authenticators()


def merge_traces(traces) -> list:
    """Union of the inputs' traces (a join has several), in time order, without duplicates."""
    seen, out = set(), []
    for tr in traces:
        for e in tr:
            key = (e.stage, e.replica, round(e.started_at, 6))
            if key not in seen:
                seen.add(key)
                out.append(e)
    out.sort(key=lambda e: e.started_at)
    return out


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    spec = json.loads(argv[0])
    life = Lifecycle(spec.get("parent_pid")).install()
    try:
        cls = resolve_node_class(spec["node"])
        node = cls(spec.get("params") or {}, name=spec.get("name"), replica=int(spec.get("replica", 0)))
        node.setup()
        # ``nice: N`` (launch params) lowers this node's CPU priority, e.g. for the stages after
        # the landmarks to yield the cores to the landmark detector, whose preview the operator waits for
        if int(node.params.get("nice", 0) or 0) > 0:
            os.nice(int(node.params["nice"]))
    except Exception as exc:  # noqa: BLE001
        traceback.print_exc()
        fail(f"{spec.get('name') or spec['node']}: setup failed: {type(exc).__name__}: {exc}", 3)
        return 3
    rt = Runtime(node, spec, life)
    from .profiling import from_environment

    profile = from_environment(f"{node.name}-{rt.replica}")
    if profile is not None:   # profile mode: each work item, from its decode to its outputs' ACKs
        rt.handle_work = profile.wrap(rt.handle_work)
    life.serving()
    try:
        rt.serve()
    except TimeoutError as exc:
        fail(str(exc), 4)
    finally:
        if profile is not None:   # first: the launcher's stop grace is short
            profile.write()
        try:
            node.teardown()
        finally:
            rt.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
