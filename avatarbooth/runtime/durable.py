"""The bus's durability (DESIGN.md Messages rule 4): what it stores goes to its journal first.

A mixin of :class:`~avatarbooth.runtime.bus.Bus`: the messages it holds (:class:`Stored`), the
work items named by their idempotency key (:class:`Item`), journalling a stored message before
its ACK (group commit), DONE and terminal records, the replay after a crash and compaction. The
record format is in ``journal.py`` and docs/CONTRACTS.md "Bus journal".
"""
from __future__ import annotations

import collections
import hashlib
import time

from avatarbooth.messages import MessageError, decode_envelope

from . import journal as J
from . import protocol as P


class LRUSet:
    def __init__(self, cap=200_000):
        self.d = collections.OrderedDict()
        self.cap = cap

    def add(self, k) -> bool:
        """True when new."""
        if k in self.d:
            return False
        self.d[k] = None
        if len(self.d) > self.cap:
            self.d.popitem(last=False)
        return True

    def __contains__(self, k):
        return k in self.d


class Stored:
    """One message held by the bus; ``refs`` counts the queue entries that hold it."""

    __slots__ = ("env", "frames", "nbytes", "refs", "run_key", "t", "rid")

    def __init__(self, env, frames, nbytes, rid=0):
        self.env = env
        self.frames = frames
        self.nbytes = nbytes
        self.refs = 0
        self.run_key = env.run_id or env.capture_id
        self.t = time.time()
        self.rid = rid          # its journal record id (0 without a journal)


class Item:
    __slots__ = ("id", "group", "parts", "attempts", "worker", "sent_at", "run_key", "capture_id", "ready_at", "freed")

    def __init__(self, group, parts, key):
        # named by its idempotency key, so the item rebuilt from the journal after a crash has the
        # id its outputs were deduplicated under, and a DONE sent to the old bus still finds it
        self.id = hashlib.blake2b(repr(key).encode(), digest_size=8).hexdigest().encode()
        self.group = group
        self.parts = parts
        self.attempts = 0
        self.worker = None
        self.sent_at = 0.0
        self.run_key = parts[0].run_key
        self.capture_id = parts[0].env.capture_id
        self.ready_at = time.time()   # all its inputs held: queued from now (the trace's queue wait)
        self.freed = False            # its replica said FREE: processed, waiting for its outputs' ACKs


class Durable:
    """Journal, replay and compaction of a :class:`~avatarbooth.runtime.bus.Bus`."""

    def init_journal(self, journal: dict | None) -> None:
        """``journal`` = {dir, segment_bytes, max_sealed, fsync} (None: a bus that forgets on a crash)."""
        #: run key -> capture id of every capture run with messages held and not terminal yet
        self.runs: collections.OrderedDict[str, str] = collections.OrderedDict()
        self.ended = LRUSet(20_000)       # runs whose terminal CaptureStatus was stored
        self.held: set[int] = set()       # journal record ids of messages a queue still holds
        self.acks: list = []              # ACKs waiting for the next fsync (group commit)
        self.syncing: list | None = None  # ACKs waiting for the fsync in flight
        self.replaying = False
        self.next_rid = 0
        self.compact_due = False
        self.journal_error = ""
        self.journal_error_at = 0.0
        self.journal = None
        if journal:
            self.journal = J.Journal(journal["dir"], segment_bytes=int(journal.get("segment_bytes", 64 << 20)),
                                     max_sealed=int(journal.get("max_sealed", 4)), fsync=bool(journal.get("fsync", True)),
                                     log=lambda level, message: self.log(level, message))
            self.restore()
            self.compact()


    # ------------------------------------------------------------------ the journal
    def store(self, stored: Stored, out_key: str = "") -> None:
        """Journal one message (not yet fsync'd: :meth:`commit` does that before any ACK), then route it.
        Raises :class:`~avatarbooth.runtime.journal.JournalError` when the journal cannot take it."""
        if self.journal is not None:
            self.next_rid += 1
            stored.rid = self.next_rid
            meta = {"i": stored.rid, "r": stored.run_key, "k": out_key}
            self.journal.append(J.MESSAGE, meta, [f.buffer if hasattr(f, "buffer") else f for f in stored.frames])
            self.note_run(stored)
        if out_key:
            self.seen_outputs.add(out_key)
        self.route(stored)

    def note_run(self, stored: Stored) -> None:
        if stored.run_key and stored.run_key not in self.ended:
            self.runs[stored.run_key] = stored.env.capture_id
            self.runs.move_to_end(stored.run_key)
            while len(self.runs) > 100_000:
                self.runs.popitem(last=False)

    def end_run(self, run_key: str, capture_id: str = "") -> None:
        """A capture run reached a terminal state (its catalogue row says so): its journal records
        die once no queue holds them (compaction removes them); its half-complete joins go now."""
        if run_key in self.ended:
            return
        self.ended.add(run_key)
        self.runs.pop(run_key, None)
        if not self.replaying:
            self.journal_write(J.TERMINAL, {"r": run_key, "c": capture_id})
        self.compact_due = True
        for g in self.groups.values():
            p = g.pending.pop(run_key, None)
            if p:
                for s in p["parts"].values():
                    self.unhold(s)

    def journal_write(self, kind: int, meta: dict) -> None:
        """A DONE or TERMINAL record; losing one costs repeated work after a crash, never a result."""
        if self.journal is None or self.replaying:
            return
        try:
            self.journal.append(kind, meta)
        except J.JournalError as exc:
            self.journal_failed(exc)

    def journal_failed(self, exc: Exception) -> None:
        msg = str(exc)
        if msg != self.journal_error:
            self.log("error", msg)
        self.journal_error = msg
        self.journal_error_at = time.time()

    def commit(self) -> None:
        """Group commit: fsync (in a thread, the bus keeps routing and dispatching meanwhile) what
        was journaled, then send the ACKs that waited for it; PUTs arriving during an fsync wait
        for the next one.

        DONE and TERMINAL records alone wait for the next PUT's fsync (or half a second): losing
        one in a crash repeats a work item whose outputs are deduplicated, never loses a result."""
        j = self.journal
        if j is None:
            return
        if self.syncing is not None:
            if j.syncing():
                return
            batch, self.syncing = self.syncing, None
            err = j.take_sync_error()
            if err is not None:
                self.journal_failed(err)
            for key, seq in batch:      # not durable on an error: the producers send again later
                self._send(key, [P.BUSY if err is not None else P.ACK, seq])
        if j.dirty and (self.acks or time.time() - j.synced_at > 0.5):
            self.syncing, self.acks = self.acks, []
            j.start_sync()
        elif not j.dirty:
            for key, seq in self.acks:  # duplicates of records already on disk
                self._send(key, [P.ACK, seq])
            self.acks = []

    def restore(self) -> None:
        """Replay the journal: rebuild the queues, joins and dedupe keys the crashed bus held."""
        done = set()
        self.replaying = True
        try:
            for rec in self.journal.replay():
                m = rec.meta
                if rec.kind == J.MESSAGE:
                    try:
                        env = decode_envelope(rec.frames[0])
                    except MessageError as exc:
                        self.log("error", f"journal record {m.get('i')}: {exc}; skipped")
                        continue
                    stored = Stored(env, rec.frames, sum(f.nbytes for f in rec.frames), int(m.get("i", 0)))
                    self.next_rid = max(self.next_rid, stored.rid)
                    if m.get("k"):
                        self.seen_outputs.add(m["k"])
                    self.note_run(stored)
                    self.route(stored)
                elif rec.kind == J.DONE:
                    done.add(str(m.get("w", "")).encode())
                elif rec.kind == J.TERMINAL:
                    self.end_run(str(m.get("r", "")), str(m.get("c", "")))
        finally:
            self.replaying = False
        for w in done:
            self.done_items.add(w)
        queued = 0
        for g in self.groups.values():
            keep = collections.deque()
            for i in g.queue:
                if i.id in done:
                    self.release(i)
                else:
                    keep.append(i)
            g.queue = keep
            queued += len(keep)
            for run_key in [r for r in g.pending if r in self.ended]:
                for s in g.pending.pop(run_key)["parts"].values():
                    self.unhold(s)
        st = self.journal.stats
        self.log("info", f"journal {self.journal.folder}: replayed {st['replayed']} record(s) in {st['replay_s'] * 1e3:.0f} ms: "
                         f"{queued} item(s) queued again, {len(self.runs)} capture run(s) in flight",
                 replay_s=st["replay_s"], runs=len(self.runs))

    def compact(self) -> None:
        if self.journal is None:
            return
        self.compact_due = False

        def record_live(kind, meta):
            run = meta.get("r", "")
            if kind == J.TERMINAL:
                return run in self.ended
            if run and run in self.runs:
                return True
            if kind == J.MESSAGE:          # a message of an ended run a consumer (the recorder) still has to take
                return int(meta.get("i", 0)) in self.held
            return any(int(r) in self.held for r in meta.get("p", []))

        try:
            self.journal.compact(lambda r: r in self.runs, lambda i: i in self.held, record_live)
        except J.JournalError as exc:
            self.journal_failed(exc)

    def ack(self, key, seq_b):
        if self.journal is None:
            self._send(key, [P.ACK, seq_b])
        else:
            self.acks.append((key, seq_b))      # sent by commit() once the record is fsync'd

    def finished(self, item: Item) -> None:
        """An item done (or given up as poison): journal it, so a replay does not deliver it again."""
        meta = {"r": item.run_key, "w": item.id.decode(), "p": [s.rid for s in item.parts]}
        self.journal_write(J.DONE, meta)
        self.release(item)

    def journal_info(self) -> dict | None:
        if self.journal is None:
            return None
        st = self.journal.stats
        return {"dir": str(self.journal.folder), "segments": len(self.journal.contents), "disk_bytes": self.journal.disk_bytes(),
                "records": st["records"], "fsyncs": st["fsyncs"],
                "fsync_ms_mean": round(1e3 * st["fsync_s"] / st["fsyncs"], 3) if st["fsyncs"] else None,
                "replayed": st["replayed"], "replay_s": round(st["replay_s"], 4), "truncated_bytes": st["truncated_bytes"],
                "runs_in_flight": len(self.runs), "error": self.journal_error}

