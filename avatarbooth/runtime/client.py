"""Talking to a running station from the command line (or a console, or a test).

``Station.find(run_dir)`` reads ``RUN/station.json`` written by the launcher; ``request`` sends one
JSON request to the coordinator or the bus control endpoint (REQ, with a timeout, linger 0);
``subscribe`` opens a SUB on the telemetry PUB.
"""
from __future__ import annotations

import json
import os
import time
from pathlib import Path

from . import protocol as P
from .lifecycle import pid_alive


class StationNotRunning(RuntimeError):
    pass


class StationClient:
    def __init__(self, endpoints: dict, state: dict | None = None, run_dir: Path | None = None, curve: dict | None = None):
        import zmq

        self.zmq = zmq
        self.ctx = zmq.Context.instance()
        self.endpoints = endpoints
        self.state = state or {}
        self.run_dir = run_dir
        self.curve = curve if curve is not None else (state or {}).get("curve")

    @classmethod
    def find(cls, run_dir: str | os.PathLike | None = None, station: str | None = None) -> "StationClient":
        """The station whose state file is in ``run_dir`` (default: the only one under the default run root)."""
        candidates = []
        if run_dir:
            candidates = [Path(run_dir)]
        else:
            root = P.default_run_dir()
            if station:
                candidates = [root / station]
            elif root.is_dir():
                candidates = sorted((d for d in root.iterdir() if (d / "station.json").is_file()),
                                    key=lambda d: (d / "station.json").stat().st_mtime, reverse=True)
        for d in candidates:
            f = d / "station.json"
            if f.is_file():
                try:
                    state = json.loads(f.read_text())
                except ValueError:
                    continue
                pid = int(state.get("launcher_pid", 0))
                if pid and pid_alive(pid):
                    return cls(state["endpoints"], state, d)
        where = run_dir or P.default_run_dir()
        raise StationNotRunning(f"no running station found in {where}; start one with `avatarbooth launch FILE` "
                                f"(or pass --run DIR of the station)")

    def request(self, which: str, req: dict, timeout_s: float = 5.0) -> dict:
        """One JSON request to ``which`` ("coordinator" or "ctl" = the bus) -> the JSON reply."""
        zmq = self.zmq
        sock = self.ctx.socket(zmq.REQ)
        sock.setsockopt(zmq.LINGER, 0)
        P.curve_client(sock, self.curve)
        try:
            sock.connect(self.endpoints[which])
            sock.send(json.dumps(req).encode())
            if not sock.poll(int(timeout_s * 1000)):
                raise TimeoutError(f"no reply from {which} at {self.endpoints[which]} within {timeout_s:.0f} s")
            return json.loads(sock.recv())
        finally:
            sock.close(0)

    def subscribe(self, topics=(), hwm: int = 10_000):
        zmq = self.zmq
        sock = self.ctx.socket(zmq.SUB)
        sock.setsockopt(zmq.LINGER, 0)
        sock.setsockopt(zmq.RCVHWM, hwm)
        P.curve_client(sock, self.curve)
        sock.connect(self.endpoints["pub"])
        for t in topics or [""]:
            sock.setsockopt(zmq.SUBSCRIBE, t.encode())
        return sock

    def processes(self) -> list[dict]:
        """Every process of the station from the launcher's state file, with liveness checked now."""
        out = []
        try:
            state = json.loads((self.run_dir / "station.json").read_text()) if self.run_dir else self.state
        except (OSError, ValueError):
            state = self.state
        for p in state.get("processes", []):
            p = dict(p)
            if p.get("pid") and not pid_alive(int(p["pid"])) and p.get("state") == "ready":
                p["state"] = "dead"
            out.append(p)
        return out

    def wait_terminal(self, capture_ids, timeout_s: float, poll_s: float = 0.25, progress: str | None = None
                      ) -> list[dict]:
        """Poll the coordinator until every capture is exported or failed (or the timeout passes);
        with ``progress`` (a label) the count of finished captures is shown on stderr."""
        deadline = time.time() + timeout_s
        ids = list(capture_ids)
        rows: list = []

        def finished():   # yields once for each capture that reaches its terminal state
            nonlocal rows
            done = 0
            while time.time() < deadline:
                rows = self.request("coordinator", {"cmd": "status", "ids": ids}).get("captures", [])
                n = sum(r["state"] in ("exported", "failed") for r in rows)
                while done < n:
                    done += 1
                    yield done
                if len(rows) == len(ids) and n == len(ids):
                    return
                time.sleep(poll_s)

        if progress:
            from avatarbooth.progress import track

            for _ in track(finished(), progress, total=len(ids)):
                pass
        else:
            for _ in finished():
                pass
        return rows
