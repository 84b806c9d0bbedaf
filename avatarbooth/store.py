"""The capture store and its SQLite catalogue (DESIGN.md Messages rule 5; paper §7 operations).

Layout under the store root::

    STORE/<capture_id>/        one capture folder in the recording format (raw device data),
                               written by the device nodes/players before they publish
    STORE/catalogue.sqlite     subjects, captures (state, stage, reason, QA advice, warnings,
                               trace), avatars (files, IPD, height)

The coordinator is the only writer while a station runs; the command line reads it (WAL mode),
and writes only for ``forget`` when no station is up.

Durability of each write (WAL mode): a write is in the file once its commit returns, so a crash
of any process loses nothing. Against a power loss or an OS crash, the writes a restart cannot
redo are ``fsync``'d before the commit returns (``synchronous=FULL``): a new capture (its id is
given back to the requester), a terminal state, a forget. A capture's progress on its way
(``update(..., durable=False)``: captured, processing, the QA advice so far; an avatar row, which
the terminal update that follows makes durable) is committed without an ``fsync``
(``synchronous=NORMAL``); the next durable write's ``fsync`` of the write-ahead log makes it
durable too. Lost to a power cut, such a capture is still not terminal in the catalogue and its
run still in the bus's journal, so the restarted coordinator follows it again. ``forget(subject)`` deletes a visitor's
capture folders, avatar folders and every catalogue row: a person's likeness is theirs.
"""
from __future__ import annotations

import contextlib
import json
import os
import shutil
import sqlite3
import threading
import time
from pathlib import Path

SCHEMA = """
CREATE TABLE IF NOT EXISTS subjects (
    name TEXT PRIMARY KEY,
    created_at REAL NOT NULL
);
CREATE TABLE IF NOT EXISTS captures (
    capture_id TEXT PRIMARY KEY,
    subject TEXT NOT NULL REFERENCES subjects(name),
    state TEXT NOT NULL,
    stage TEXT NOT NULL DEFAULT '',
    reason TEXT NOT NULL DEFAULT '',
    run_id TEXT NOT NULL DEFAULT '',
    runs INTEGER NOT NULL DEFAULT 1,
    recording TEXT NOT NULL DEFAULT '',
    store_dir TEXT NOT NULL DEFAULT '',
    overrides TEXT NOT NULL DEFAULT '{}',
    notes TEXT NOT NULL DEFAULT '',
    qa TEXT NOT NULL DEFAULT '[]',
    warnings TEXT NOT NULL DEFAULT '[]',
    trace TEXT NOT NULL DEFAULT '[]',
    requested_at REAL NOT NULL,
    updated_at REAL NOT NULL,
    finished_at REAL
);
CREATE INDEX IF NOT EXISTS captures_subject ON captures(subject);
CREATE TABLE IF NOT EXISTS avatars (
    capture_id TEXT PRIMARY KEY REFERENCES captures(capture_id),
    subject TEXT NOT NULL,
    files TEXT NOT NULL DEFAULT '{}',
    ipd_mm REAL,
    height_m REAL,
    created_at REAL NOT NULL
);
"""

JSON_COLUMNS = ("overrides", "qa", "warnings", "trace", "files")
CAPTURE_COLUMNS = ("subject", "state", "stage", "reason", "run_id", "runs", "recording", "store_dir", "overrides",
                   "notes", "qa", "warnings", "trace", "requested_at", "updated_at", "finished_at")


class StoreError(ValueError):
    """A capture or subject that is not in the catalogue, or an unusable store folder."""


class Catalogue:
    """SQLite catalogue of subjects, captures and avatars.

    The coordinator owns it (``Catalogue(path)``: created if missing, written); readers of a
    station's catalogue — the console, the exporter naming a subject — open it with
    ``read_only=True``, which never creates or changes the file and raises sqlite3.Error when
    there is none.
    """

    def __init__(self, path: str | os.PathLike, *, read_only: bool = False):
        self.path = Path(path)
        self._lock = threading.Lock()
        if read_only:
            self.db = sqlite3.connect(f"file:{self.path.resolve()}?mode=ro", uri=True, timeout=2.0,
                                      check_same_thread=False)
            self.db.row_factory = sqlite3.Row
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.db = sqlite3.connect(str(self.path), timeout=10.0, check_same_thread=False)
        self.db.row_factory = sqlite3.Row
        try:
            mode = self.db.execute("PRAGMA journal_mode=WAL").fetchone()[0]
        except sqlite3.OperationalError:
            mode = ""
        #: commits without an fsync are safe only with the write-ahead log (in rollback-journal
        #: mode a power loss could corrupt the file): elsewhere every write is durable
        self.wal = str(mode).lower() == "wal"
        self.db.execute("PRAGMA synchronous=FULL")
        self._synchronous = "FULL"
        self.db.executescript(SCHEMA)
        self.db.commit()

    @contextlib.contextmanager
    def _transaction(self, durable: bool = True):
        """One write transaction; ``durable``: fsync'd before the commit returns (see the module
        docstring for which writes need it)."""
        level = "FULL" if durable or not self.wal else "NORMAL"
        with self._lock:
            if level != self._synchronous:     # a connection's setting, changed between transactions
                self.db.execute(f"PRAGMA synchronous={level}")
                self._synchronous = level
            with self.db:
                yield self.db

    def close(self):
        self.db.close()

    # -- writes
    def add_capture(self, capture_id: str, subject: str, *, recording: str = "", store_dir: str = "",
                    overrides: dict | None = None, notes: str = "", run_id: str = "", state: str = "requested") -> None:
        now = time.time()
        with self._transaction():
            self.db.execute("INSERT OR IGNORE INTO subjects(name, created_at) VALUES (?, ?)", (subject, now))
            self.db.execute(
                "INSERT INTO captures(capture_id, subject, state, run_id, recording, store_dir, overrides, notes,"
                " requested_at, updated_at) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (capture_id, subject, state, run_id, recording, store_dir, json.dumps(overrides or {}), notes, now, now))

    def update(self, capture_id: str, *, durable: bool = True, **fields) -> None:
        """Set ``fields`` of a capture; ``durable=False`` for progress a restart can redo (no fsync)."""
        bad = [k for k in fields if k not in CAPTURE_COLUMNS]
        if bad:
            raise StoreError(f"unknown capture column(s) {bad}")
        fields.setdefault("updated_at", time.time())
        cols = ", ".join(f"{k} = ?" for k in fields)
        vals = [json.dumps(v, default=str) if k in JSON_COLUMNS else v for k, v in fields.items()]
        with self._transaction(durable):
            self.db.execute(f"UPDATE captures SET {cols} WHERE capture_id = ?", (*vals, capture_id))

    def add_avatar(self, capture_id: str, subject: str, files: dict, ipd_mm=None, height_m=None, *,
                   durable: bool = True) -> None:
        with self._transaction(durable):
            self.db.execute("INSERT OR REPLACE INTO avatars(capture_id, subject, files, ipd_mm, height_m, created_at)"
                            " VALUES (?, ?, ?, ?, ?, ?)", (capture_id, subject, json.dumps(files), ipd_mm, height_m, time.time()))

    # -- reads
    @staticmethod
    def _row(row) -> dict:
        d = dict(row)
        for k in JSON_COLUMNS:
            if k in d and isinstance(d[k], str):
                try:
                    d[k] = json.loads(d[k])
                except ValueError:
                    pass
        return d

    def get(self, capture_id: str) -> dict | None:
        with self._lock:
            row = self.db.execute("SELECT * FROM captures WHERE capture_id = ?", (capture_id,)).fetchone()
            av = self.db.execute("SELECT * FROM avatars WHERE capture_id = ?", (capture_id,)).fetchone()
        if row is None:
            return None
        d = self._row(row)
        d["avatar"] = self._row(av) if av is not None else None
        return d

    def captures_with_avatars(self, limit: int = 100) -> list[dict]:
        """The newest captures, each with its ``avatar`` row (None before export)."""
        rows = self.captures(limit=limit)
        ids = [r["capture_id"] for r in rows]
        avatars = {}
        if ids:
            marks = ",".join("?" * len(ids))
            with self._lock:
                avatars = {r["capture_id"]: self._row(r) for r in
                           self.db.execute(f"SELECT * FROM avatars WHERE capture_id IN ({marks})", ids).fetchall()}
        for r in rows:
            r["avatar"] = avatars.get(r["capture_id"])
        return rows

    def captures(self, subject: str | None = None, state: str | None = None, limit: int = 100) -> list[dict]:
        q, args = "SELECT * FROM captures", []
        where = []
        if subject is not None:
            where.append("subject = ?")
            args.append(subject)
        if state is not None:
            where.append("state = ?")
            args.append(state)
        if where:
            q += " WHERE " + " AND ".join(where)
        q += " ORDER BY requested_at DESC LIMIT ?"
        args.append(int(limit))
        with self._lock:
            return [self._row(r) for r in self.db.execute(q, args).fetchall()]

    def subjects(self) -> list[str]:
        with self._lock:
            return [r[0] for r in self.db.execute("SELECT name FROM subjects ORDER BY name")]

    def exists(self, capture_id: str) -> bool:
        with self._lock:
            return self.db.execute("SELECT 1 FROM captures WHERE capture_id = ?", (capture_id,)).fetchone() is not None

    def forget(self, subject: str) -> dict:
        """Delete a subject's rows; returns {captures: [ids], avatars: [{capture_id, files}]}."""
        with self._transaction():
            ids = [r[0] for r in self.db.execute("SELECT capture_id FROM captures WHERE subject = ?", (subject,))]
            avatars = [self._row(r) for r in self.db.execute("SELECT * FROM avatars WHERE subject = ?", (subject,))]
            stores = [r[0] for r in self.db.execute("SELECT store_dir FROM captures WHERE subject = ?", (subject,))]
            self.db.execute("DELETE FROM avatars WHERE subject = ?", (subject,))
            self.db.execute("DELETE FROM captures WHERE subject = ?", (subject,))
            self.db.execute("DELETE FROM subjects WHERE name = ?", (subject,))
        return {"captures": ids, "avatars": avatars, "store_dirs": stores}


class CaptureStore:
    """Capture folders + catalogue under one root."""

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root).resolve()
        self.root.mkdir(parents=True, exist_ok=True)
        self.catalogue = Catalogue(self.root / "catalogue.sqlite")

    def capture_dir(self, capture_id: str) -> Path:
        if not capture_id or "/" in capture_id or capture_id in (".", "..") or "\\" in capture_id:
            raise StoreError(f"capture id {capture_id!r} cannot name a folder; use letters, digits, '-' and '_'")
        return self.root / capture_id

    def new_capture_id(self, hint: str = "") -> str:
        """A fresh id: ``hint`` when free (e.g. a recording's own id), else a timestamped one."""
        if hint and not self.catalogue.exists(hint) and not (self.root / hint).exists():
            return hint
        base = hint or time.strftime("%Y%m%d-%H%M%S", time.gmtime())
        n = 2 if hint else 1
        while True:
            cid = f"{base}-{n}" if (hint or n > 1) else base
            if not self.catalogue.exists(cid) and not (self.root / cid).exists():
                return cid
            n += 1

    def forget(self, subject: str, out_dir: str | os.PathLike | None = None) -> dict:
        """Remove a subject's capture folders, avatar folders and catalogue rows."""
        rows = self.catalogue.forget(subject)
        removed = []
        for cid, sdir in zip(rows["captures"], rows["store_dirs"]):
            for folder in {self.root / cid, Path(sdir) if sdir else None}:
                if folder is not None and folder.is_dir() and _inside(folder, self.root):
                    shutil.rmtree(folder, ignore_errors=True)
                    removed.append(str(folder))
        for av in rows["avatars"]:
            for path in (av.get("files") or {}).values():
                p = Path(path)
                if p.is_file():
                    p.unlink(missing_ok=True)
                    removed.append(str(p))
                    try:
                        p.parent.rmdir()
                    except OSError:
                        pass
        if out_dir is not None:
            out = Path(out_dir)
            for cid in rows["captures"]:
                d = out / cid
                if d.is_dir():
                    shutil.rmtree(d, ignore_errors=True)
                    removed.append(str(d))
            refresh_index(out)
        return {"subject": subject, "captures": rows["captures"], "removed": sorted(set(removed))}

    def close(self):
        self.catalogue.close()


def folder_problem(name: str, folder: str | os.PathLike, min_free_mb: float) -> str:
    """Why ``folder`` cannot take a capture's files now — read-only, or under ``min_free_mb`` free — or ""."""
    folder = Path(folder)
    probe = folder if folder.exists() else folder.parent
    if not os.access(probe, os.W_OK):
        return (f"the {name} folder {folder} is read-only (or not writable); make it writable — "
                f"captures are taken again once it is")
    try:
        st = os.statvfs(probe)
    except OSError as exc:
        return f"the {name} folder {folder} cannot be read ({exc.strerror})"
    free_mb = st.f_bavail * st.f_frsize / (1 << 20)
    if free_mb < min_free_mb:
        return (f"the {name} folder {folder} is full ({free_mb:.1f} MB free, the station keeps {min_free_mb:.0f} MB "
                f"for the captures in flight); free space there — captures are taken again once it has room")
    return ""


def _inside(path: Path, root: Path) -> bool:
    try:
        path.resolve().relative_to(root)
        return True
    except ValueError:
        return False


def refresh_index(out: Path) -> None:
    """Rebuild OUT/index.json after a forget, so no forgotten visitor stays listed in it.

    An index that cannot be written raises (OSError naming the file): a forget that leaves the
    person in the index must not look as if it succeeded.
    """
    if not out.is_dir():
        return
    from avatarbooth.nodes.exporter.index import update_index

    update_index(out)
