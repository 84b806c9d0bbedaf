"""The console's view of a station: the running coordinator and bus, else the last catalogue.

The station is looked up on every request (``StationClient.find``), so the console may start
before the station and survives its restarts.
"""
from __future__ import annotations

import json
import sqlite3
import threading
from pathlib import Path

from .views import ConsoleError


def catalogue_rows(path: Path, limit: int = 50) -> list[dict]:
    """The newest ``limit`` captures of a stopped station's catalogue, each with its ``avatar`` row,
    shaped like the coordinator's status rows; read-only (the console never writes the catalogue)."""
    from avatarbooth.store import JSON_COLUMNS

    def decode(r) -> dict:
        d = dict(r)
        for k in JSON_COLUMNS:
            if isinstance(d.get(k), str):
                try:
                    d[k] = json.loads(d[k])
                except ValueError:
                    pass
        return d

    db = sqlite3.connect(f"file:{Path(path).resolve()}?mode=ro", uri=True, timeout=2.0)
    db.row_factory = sqlite3.Row
    try:
        rows = [decode(r) for r in db.execute("SELECT * FROM captures ORDER BY requested_at DESC LIMIT ?", (int(limit),))]
        ids = [r["capture_id"] for r in rows]
        avatars = {}
        if ids:
            marks = ",".join("?" * len(ids))
            avatars = {a["capture_id"]: a for a in
                       (decode(r) for r in db.execute(f"SELECT * FROM avatars WHERE capture_id IN ({marks})", ids))}
    finally:
        db.close()
    for r in rows:
        r["avatar"] = avatars.get(r["capture_id"])
    return rows


class StationSource:
    """The console's view of a station: the running coordinator and bus when there is one, else the
    catalogue of the last known station (``--run DIR``'s station.json, or ``--store DIR``)."""

    def __init__(self, run_dir=None, store=None, out=None, timeout_s: float = 3.0):
        self.run_dir = Path(run_dir) if run_dir else None
        self.store = Path(store) if store else None
        self.out_override = Path(out) if out else None
        self.timeout_s = timeout_s
        self._avatars: dict = {}   # (capture_id, run_id) -> avatar row of an exported run
        self._lock = threading.Lock()

    # -- finding the station
    def client(self):
        from avatarbooth.runtime.client import StationClient

        return StationClient.find(self.run_dir)

    def state_file(self) -> dict:
        """station.json of the running station, else the newest one (alive or not) of ``--run DIR``
        or the default run root."""
        from avatarbooth.runtime.protocol import default_run_dir

        try:
            return self.client().state
        except RuntimeError:
            pass
        if self.run_dir is not None:
            files = [self.run_dir / "station.json"]
        else:
            root = default_run_dir()

            def mtime(f):
                try:
                    return f.stat().st_mtime
                except OSError:
                    return 0.0

            files = sorted(root.glob("*/station.json"), key=mtime, reverse=True) if root.is_dir() else []
        for f in files:
            try:
                return json.loads(f.read_text())
            except (OSError, ValueError):
                continue
        return {}

    def out_root(self) -> Path | None:
        if self.out_override is not None:
            return self.out_override
        out = self.state_file().get("out")
        return Path(out) if out else None

    def store_root(self) -> Path | None:
        if self.store is not None:
            return self.store
        st = self.state_file().get("store")
        return Path(st) if st else None

    def info(self) -> dict:
        try:
            state = self.client().state
            running, error = True, ""
        except RuntimeError as exc:
            state = self.state_file()
            running, error = False, str(exc)
        return {"running": running, "name": state.get("station", ""), "launch_file": state.get("launch_file", ""),
                "error": error}

    # -- requests
    def coordinator(self, req: dict) -> dict:
        from avatarbooth.runtime.client import StationNotRunning

        try:
            client = self.client()
        except StationNotRunning as exc:
            raise ConsoleError(503, str(exc)) from None
        try:
            rep = client.request("coordinator", req, timeout_s=self.timeout_s)
        except TimeoutError as exc:
            raise ConsoleError(503, f"{exc}; is the coordinator overloaded or stopped? (`avatarbooth nodes`)") from None
        if "error" in rep:
            raise ConsoleError(404 if "no capture" in str(rep["error"]) else 400, str(rep["error"]))
        return rep

    def captures(self, limit: int = 50) -> tuple[list[dict], str]:
        """(catalogue rows, source): "station" when the coordinator answered, else "catalogue"."""
        try:
            rows = self.coordinator({"cmd": "status", "limit": int(limit)})["captures"]
        except ConsoleError as exc:
            if exc.status != 503:
                raise
        else:
            return self.with_avatars(rows), "station"
        store = self.store_root()
        path = store / "catalogue.sqlite" if store else None
        if path is None or not path.is_file():
            return [], "none"
        try:
            return catalogue_rows(path, int(limit)), "catalogue"
        except sqlite3.Error as exc:
            raise ConsoleError(503, f"no station runs and its catalogue {path} cannot be read ({exc})") from None

    def with_avatars(self, rows: list[dict]) -> list[dict]:
        """The coordinator's list rows lack the avatar (files, height, IPD) that a single-capture
        status has: fetch it once per exported run with one ``ids`` request, then cache it."""
        cache = self._avatars
        with self._lock:
            need = [r["capture_id"] for r in rows if r.get("state") == "exported" and not r.get("avatar")
                    and (r["capture_id"], r.get("run_id")) not in cache]
        full = []
        if need:
            try:
                full = self.coordinator({"cmd": "status", "ids": need})["captures"]
            except ConsoleError:
                full = []
        with self._lock:
            for f in full:
                if f.get("avatar"):
                    cache[(f["capture_id"], f.get("run_id"))] = f["avatar"]
            for r in rows:
                if not r.get("avatar"):
                    r["avatar"] = cache.get((r["capture_id"], r.get("run_id")))
            while len(cache) > 2000:
                cache.pop(next(iter(cache)))
        return rows

    def capture_row(self, capture_id: str) -> dict:
        rows = self.coordinator({"cmd": "status", "capture_id": capture_id})["captures"]
        if not rows:
            raise ConsoleError(404, f"no capture {capture_id!r} in the catalogue")
        return rows[0]

    def nodes(self) -> list[dict]:
        """Every process with its state and health (what ``avatarbooth nodes`` prints)."""
        from avatarbooth.runtime.client import StationNotRunning

        try:
            client = self.client()
        except StationNotRunning as exc:
            raise ConsoleError(503, str(exc)) from None
        try:
            workers = client.request("ctl", {"cmd": "workers"}, timeout_s=self.timeout_s).get("workers", [])
        except TimeoutError:
            workers = []
        by_pid = {w.get("pid"): w for w in workers}
        nodes = []
        for p in client.processes():
            w = by_pid.get(p.get("pid"), {})
            state = p.get("state", "")
            if state == "ready" and w.get("state") == "busy":
                state = "busy"
            if p.get("name") != "bus" and state in ("ready", "busy") and not w:
                state = "unregistered"
            nodes.append({"name": p.get("name", ""), "replica": p.get("replica", 0), "pid": p.get("pid"), "state": state,
                          "restarts": p.get("restarts", 0), "impl": p.get("node", ""),
                          **{k: w[k] for k in ("processed", "failed", "in_flight", "last_seen_s") if k in w}})
        return nodes

    def request_capture(self, req: dict) -> dict:
        return self.coordinator(req)
