"""The bus's journal: an append-only, checksummed log of what it stored (DESIGN.md Messages rule 4).

Every message the bus stores, every finished work item (DONE) and every capture that reached a
terminal state goes to a record in ``DIR/<n>.jnl`` (``DIR`` = ``OUT/.bus-journal`` by default);
a producer's ACK is sent only after its message's record is written and ``fsync``'d (group
commit: one ``fsync`` per batch of PUTs the bus read in one go). After a crash the bus replays
the records and holds exactly what it held before: every queued or in-flight item, every
half-complete join, every output key it deduplicates on.

Record (little-endian; the format is in docs/CONTRACTS.md "Bus journal")::

    magic "AJ" | version u8 | kind u8 | nparts u16 | body bytes u64 | nparts x u32 part length
    | part 0 (JSON meta) | part 1.. (the message frames, verbatim) | crc32 u32 of all before it

A record that is cut short, has a bad magic, version or length, or fails its CRC ends the
segment: on the newest segment (a torn tail after a crash) the file is truncated there; on an
older one the rest of that segment is skipped and reported. A record is never mis-read.

Frames are written with ``os.writev`` straight from the buffers ZeroMQ received (no copy), and
read back through ``mmap`` (replayed frames are views of the mapping).

Segments rotate at ``segment_bytes``; a sealed segment whose records are all dead (their capture
is terminal, or their work is done) is deleted, and when more than ``max_sealed`` segments are
sealed the live records of the oldest one that is mostly dead are copied forward into the
active segment before it is deleted — so the journal stays bounded by what is in flight.
"""
from __future__ import annotations

import errno
import json
import mmap
import os
import struct
import threading
import time
from dataclasses import dataclass
from pathlib import Path

try:   # ISA-L's CRC-32: zlib's polynomial and values (the records are the same), several times faster
    from isal.isal_zlib import crc32
except ImportError:     # the same checksums from zlib, slower on the big frames (photos, textures)
    from zlib import crc32

MAGIC = b"AJ"
VERSION = 1
MESSAGE, DONE, TERMINAL = ord("M"), ord("D"), ord("T")
KINDS = (MESSAGE, DONE, TERMINAL)
HEADER = struct.Struct("<2sBBHQ")     # magic, version, kind, nparts, body bytes (parts only)
CRC = struct.Struct("<I")
MAX_PARTS = 4096
MAX_BODY = 1 << 34                   # 16 GiB: anything larger is a corrupt length, not a message
#: errors meaning "the folder cannot take this record now" (full, read-only, over quota, failing)
DISK_ERRNOS = (errno.ENOSPC, errno.EROFS, errno.EDQUOT, errno.EIO, errno.EACCES, errno.EPERM)


class JournalError(OSError):
    """The journal folder cannot take a record (full, read-only); the text names the folder."""


@dataclass
class Record:
    """One replayed record: ``meta`` (dict) and ``frames`` (memoryviews into the segment's mapping)."""

    kind: int
    meta: dict
    frames: list
    segment: int
    offset: int
    nbytes: int


def encode_header(kind: int, parts) -> bytes:
    """Header + length table of a record whose parts are ``parts`` (buffers)."""
    lengths = [memoryview(p).nbytes for p in parts]
    return HEADER.pack(MAGIC, VERSION, kind, len(lengths), sum(lengths)) + struct.pack(f"<{len(lengths)}I", *lengths)


def record_crc(header: bytes, parts) -> int:
    crc = crc32(header)
    for p in parts:
        crc = crc32(p, crc)
    return crc


def parse_records(buf, start: int = 0):
    """Yield (offset, kind, meta, frames, nbytes) of every valid record of ``buf`` from ``start``;
    the generator's return value (``StopIteration.value``) is the offset where valid records end."""
    view = memoryview(buf)
    end = len(view)
    pos = start
    while pos < end:
        if end - pos < HEADER.size:
            break
        magic, version, kind, nparts, body = HEADER.unpack_from(view, pos)
        if magic != MAGIC or version != VERSION or kind not in KINDS or nparts < 1 or nparts > MAX_PARTS or body > MAX_BODY:
            break
        table = pos + HEADER.size
        data = table + 4 * nparts
        stop = data + body + CRC.size
        if stop > end:
            break
        lengths = struct.unpack_from(f"<{nparts}I", view, table)
        if sum(lengths) != body:
            break
        (crc,) = CRC.unpack_from(view, data + body)
        if crc32(view[pos:data + body]) != crc:
            break
        frames, p = [], data
        for n in lengths:
            frames.append(view[p:p + n])
            p += n
        try:
            meta = json.loads(bytes(frames[0]))
        except ValueError:
            break
        yield pos, kind, meta, frames[1:], stop - pos
        pos = stop
    return pos


class Journal:
    """Append-only segments under ``folder``; see the module docstring."""

    def __init__(self, folder: str | os.PathLike, *, segment_bytes: int = 64 << 20, max_sealed: int = 4,
                 fsync: bool = True, log=None):
        self.folder = Path(folder)
        self.segment_bytes = int(segment_bytes)
        self.max_sealed = max(1, int(max_sealed))
        self.do_fsync = bool(fsync)
        self.log = log or (lambda level, message: None)
        self.fd: int | None = None
        self.active = 0
        self.active_bytes = 0
        self.appended = 0                # records appended ...
        self.synced = 0                  # ... and how many of them are known to be on disk
        self.synced_at = 0.0
        #: one long-lived fsync thread (starting a thread per fsync made the bus's loop wait for
        #: each new thread to be scheduled); ``sync_want``: the record count it is syncing up to
        self.sync_thread: threading.Thread | None = None
        self.sync_cv = threading.Condition()
        self.sync_want: int | None = None
        self.sync_closing = False
        self.sync_error: JournalError | None = None
        #: segment number -> ({run key: bytes of its records}, {message record id: bytes of its records})
        self.contents: dict[int, tuple[dict, dict]] = {}
        self.stats = {"records": 0, "bytes": 0, "fsyncs": 0, "fsync_s": 0.0, "write_s": 0.0,
                      "replayed": 0, "replay_s": 0.0, "truncated_bytes": 0, "compacted_segments": 0}

    # ------------------------------------------------------------------ files
    def path(self, n: int) -> Path:
        return self.folder / f"{n:08d}.jnl"

    def segments(self) -> list[int]:
        if not self.folder.is_dir():
            return []
        out = []
        for p in self.folder.glob("*.jnl"):
            try:
                out.append(int(p.stem))
            except ValueError:
                continue
        return sorted(out)

    def disk_bytes(self) -> int:
        return sum(self.path(n).stat().st_size for n in self.segments() if self.path(n).exists())

    def _error(self, exc: OSError, what: str) -> JournalError:
        return JournalError(exc.errno, f"the bus journal folder {self.folder} cannot take {what}: "
                                       f"{os.strerror(exc.errno or 0)}; free space there (or make it writable)")

    # ------------------------------------------------------------------ replay
    def replay(self):
        """Yield every valid record, oldest first; truncates a torn tail of the newest segment.
        Then opens a fresh segment for appending."""
        t0 = time.perf_counter()
        self.folder.mkdir(parents=True, exist_ok=True)
        segs = self.segments()
        for i, n in enumerate(segs):
            path = self.path(n)
            size = path.stat().st_size
            self.contents.setdefault(n, ({}, {}))
            if size == 0:
                continue
            with open(path, "rb") as fh:
                # unmapped once the last frame viewing it is released (a deleted segment frees its space)
                mm = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
            gen = parse_records(mm)
            good = 0
            while True:
                try:
                    offset, kind, meta, frames, nbytes = next(gen)
                except StopIteration as stop:
                    good = stop.value
                    break
                self._note(n, kind, meta, nbytes)
                self.stats["replayed"] += 1
                yield Record(kind, meta, frames, n, offset, nbytes)
            if good < size:
                if i == len(segs) - 1:
                    self.log("warning", f"journal {path}: torn record at byte {good} of {size} (a crash mid-write); "
                                        f"truncated there, the {size - good} byte(s) after it were never acknowledged")
                    with open(path, "r+b") as fh:
                        fh.truncate(good)
                        os.fsync(fh.fileno())
                    self.stats["truncated_bytes"] += size - good
                else:
                    self.log("error", f"journal {path}: corrupt record at byte {good} of {size}; the rest of this "
                                      f"segment is skipped")
        self.stats["replay_s"] = time.perf_counter() - t0
        self.open_segment((segs[-1] + 1) if segs else 1)

    def _note(self, seg: int, kind: int, meta: dict, nbytes: int) -> None:
        runs, rids = self.contents.setdefault(seg, ({}, {}))
        run = meta.get("r", "")
        if run:
            runs[run] = runs.get(run, 0) + nbytes
        if kind == MESSAGE:
            rid = int(meta.get("i", 0))
            rids[rid] = rids.get(rid, 0) + nbytes
        elif kind == DONE:
            for r in meta.get("p", []):
                rids[int(r)] = rids.get(int(r), 0) + nbytes

    # ------------------------------------------------------------------ append
    def open_segment(self, n: int) -> None:
        if self.fd is not None:
            self.sync()
            os.close(self.fd)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.fd = os.open(self.path(n), os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        self.active = n
        self.active_bytes = os.fstat(self.fd).st_size
        self.contents.setdefault(n, ({}, {}))
        try:
            dfd = os.open(self.folder, os.O_RDONLY)
            try:
                os.fsync(dfd)          # the new file's name is durable too
            finally:
                os.close(dfd)
        except OSError:
            pass

    def append(self, kind: int, meta: dict, frames=()) -> int:
        """Write one record (not yet fsync'd: call :meth:`sync` before acknowledging it).

        ``frames`` are buffers (``zmq.Frame.buffer``, bytes, memoryview); they are handed to
        ``os.writev`` as they are. On a disk error nothing of the record stays in the file and
        :class:`JournalError` names the folder."""
        if self.fd is None:
            self.open_segment(1)
        if self.active_bytes >= self.segment_bytes:
            self.open_segment(self.active + 1)
        t0 = time.perf_counter()
        parts = [json.dumps(meta, separators=(",", ":")).encode(), *frames]
        header = encode_header(kind, parts)
        crc = CRC.pack(record_crc(header, parts))
        bufs = [header, *parts, crc]
        total = sum(memoryview(b).nbytes for b in bufs)
        start = self.active_bytes
        try:
            written = 0
            iov_max = os.sysconf("SC_IOV_MAX") if hasattr(os, "sysconf") else 1024
            views = [memoryview(b).cast("B") for b in bufs]
            while views:
                n = os.writev(self.fd, views[:iov_max])
                written += n
                while views and n >= views[0].nbytes:   # drop what was written (a partial writev is rare)
                    n -= views[0].nbytes
                    views.pop(0)
                if views and n:
                    views[0] = views[0][n:]
        except OSError as exc:
            try:
                os.ftruncate(self.fd, start)      # leave no half record behind
            except OSError:
                pass
            raise self._error(exc, f"a {total}-byte record") from None
        self.active_bytes = start + total
        self.appended += 1
        self._note(self.active, kind, meta, total)
        self.stats["records"] += 1
        self.stats["bytes"] += total
        self.stats["write_s"] += time.perf_counter() - t0
        return total

    @property
    def dirty(self) -> bool:
        """Records were appended since the last completed fsync."""
        return self.appended > self.synced

    def _fsync(self, upto: int) -> None:
        if self.do_fsync and self.fd is not None:
            t0 = time.perf_counter()
            try:
                os.fsync(self.fd)
            except OSError as exc:
                self.sync_error = self._error(exc, "an fsync")
                return
            self.stats["fsync_s"] += time.perf_counter() - t0
            self.stats["fsyncs"] += 1
        self.synced = max(self.synced, upto)
        self.synced_at = time.time()

    def start_sync(self) -> None:
        """``fsync`` in the journal's fsync thread what was appended so far (the caller keeps
        serving meanwhile); :meth:`syncing` says when it is done, :meth:`take_sync_error`
        whether it failed."""
        self.wait_sync()
        if not self.dirty:
            return
        if self.sync_thread is None:
            self.sync_closing = False
            self.sync_thread = threading.Thread(target=self._sync_loop, name="journal-fsync", daemon=True)
            self.sync_thread.start()
        with self.sync_cv:
            self.sync_want = self.appended
            self.sync_cv.notify_all()

    def _sync_loop(self) -> None:
        while True:
            with self.sync_cv:
                while self.sync_want is None and not self.sync_closing:
                    self.sync_cv.wait()
                if self.sync_want is None:
                    return
                upto = self.sync_want
            self._fsync(upto)
            with self.sync_cv:
                self.sync_want = None
                self.sync_cv.notify_all()

    def syncing(self) -> bool:
        return self.sync_want is not None

    def wait_sync(self) -> None:
        with self.sync_cv:
            while self.sync_want is not None:
                self.sync_cv.wait()

    def stop_sync_thread(self) -> None:
        self.wait_sync()
        if self.sync_thread is not None:
            with self.sync_cv:
                self.sync_closing = True
                self.sync_cv.notify_all()
            self.sync_thread.join()
            self.sync_thread = None

    def take_sync_error(self) -> JournalError | None:
        err, self.sync_error = self.sync_error, None
        return err

    def sync(self) -> None:
        """``fsync`` the active segment now if anything was appended since the last one."""
        self.wait_sync()
        if self.dirty and self.fd is not None:
            self._fsync(self.appended)
            err = self.take_sync_error()
            if err is not None:
                raise err

    # ------------------------------------------------------------------ compaction
    def compact(self, run_live, held, record_live) -> int:
        """Delete sealed segments holding nothing live; while more than ``max_sealed`` are sealed,
        copy the live records of the oldest mostly dead one (under half its bytes live) forward
        and delete it. Returns the segments removed. On disk the journal thus stays under
        ``max_sealed`` segments plus twice what is live.

        ``run_live(run_key)``: the capture run is not terminal; ``held(record_id)``: a message
        is still held by a queue (a consumer has yet to take it); ``record_live(kind, meta)``:
        one record is needed."""
        removed = 0
        sealed = [n for n in sorted(self.contents) if n != self.active]
        for n in sealed:
            runs, rids = self.contents[n]
            if not any(run_live(r) for r in runs) and not any(held(i) for i in rids):
                self._unlink(n)
                removed += 1
        sealed = [n for n in sorted(self.contents) if n != self.active]

        def live_fraction(n):
            runs, rids = self.contents[n]
            live = sum(b for r, b in runs.items() if run_live(r)) + sum(b for i, b in rids.items() if held(i))
            return live / max(1, sum(runs.values()) + sum(rids.values()))

        sparse = [n for n in sealed if live_fraction(n) < 0.5]
        while len(sealed) > self.max_sealed and sparse:
            n = sparse.pop(0)
            sealed.remove(n)
            path = self.path(n)
            try:
                data = path.read_bytes()
            except FileNotFoundError:
                data = b""
            gen = parse_records(data)
            for offset, kind, meta, frames, nbytes in gen:
                if record_live(kind, meta):
                    self.append(kind, meta, frames)
            self.sync()
            self._unlink(n)
            removed += 1
        self.stats["compacted_segments"] += removed
        return removed

    def _unlink(self, n: int) -> None:
        try:
            self.path(n).unlink()
        except FileNotFoundError:
            pass
        self.contents.pop(n, None)

    def close(self) -> None:
        self.stop_sync_thread()
        if self.fd is not None:
            try:
                self.sync()
            except JournalError:
                pass
            os.close(self.fd)
            self.fd = None
