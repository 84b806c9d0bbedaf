"""Profile mode of a station's processes: one pyinstrument profile per node replica and the bus.

``avatarbooth bench station --profile DIR`` sets ``AVATARBOOTH_PROFILE=DIR`` for the station it
launches; every process started from it reads it here. A node replica profiles each work item
it handles (decode, ``process``, publishing the outputs and waiting for their ACKs), the bus its
whole loop (its top costs leave out the idle poll); each writes ``DIR/<name>.top.json`` (the
three functions with the most own time), ``.txt`` and ``.html`` when it stops.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

ENV = "AVATARBOOTH_PROFILE"


def top_costs(session, n: int = 3, idle=()) -> list[dict]:
    """The ``n`` functions with the most self time in a pyinstrument session (ms, share of the
    session's time), leaving out the functions named in ``idle`` (a loop's wait for work)."""
    own: dict[str, float] = {}
    root = session.root_frame() if session is not None else None
    if root is None:
        return []
    stack = [root]
    while stack:
        f = stack.pop()
        stack.extend(f.children)
        if f.function.startswith("["):   # pyinstrument's synthetic [self]/[await] frames: the parent's own time
            continue
        if f.function in idle:
            continue
        key = f"{f.function} ({Path(f.file_path or '?').name}:{f.line_no})"
        own[key] = own.get(key, 0.0) + f.time - sum(c.time for c in f.children if not c.function.startswith("["))
    total = max(root.time, 1e-9)
    best = sorted(own.items(), key=lambda kv: -kv[1])[:n]
    return [{"function": k, "self_ms": round(1000 * v, 1), "share": round(v / total, 3)} for k, v in best]


class ProcessProfile:
    """A pyinstrument profiler started around each call of the functions it wraps (the sessions
    of all calls combined), written under ``folder`` as ``name``."""

    def __init__(self, folder: str | Path, name: str, interval: float = 0.001, idle=()):
        from pyinstrument import Profiler

        self.folder, self.name, self.idle = Path(folder), name, tuple(idle)
        self.profiler = Profiler(interval=interval)
        self.calls = 0

    def wrap(self, fn):
        def profiled(*args, **kwargs):
            if self.profiler.is_running:   # a wrapped call inside another: already profiled
                return fn(*args, **kwargs)
            self.calls += 1
            self.profiler.start()
            try:
                return fn(*args, **kwargs)
            finally:
                self.profiler.stop()
        return profiled

    def write(self) -> Path | None:
        """``<name>.txt``, ``.html`` and ``.top.json`` (calls, top three by own time); None when
        nothing was profiled."""
        session = self.profiler.last_session
        if session is None:
            return None
        self.folder.mkdir(parents=True, exist_ok=True)
        stem = self.folder / self.name
        Path(f"{stem}.top.json").write_text(json.dumps({"calls": self.calls, "seconds": round(session.duration, 3),
                                                        "top": top_costs(session, idle=self.idle)}))
        Path(f"{stem}.txt").write_text(self.profiler.output_text(unicode=False, color=False))
        Path(f"{stem}.html").write_text(self.profiler.output_html())
        return stem


def from_environment(name: str, idle=(), interval: float = 0.001) -> ProcessProfile | None:
    """The profile of this process when the station runs in profile mode (``AVATARBOOTH_PROFILE``), else None."""
    folder = os.environ.get(ENV)
    return ProcessProfile(folder, name, interval=interval, idle=idle) if folder else None


def read_tops(folder: str | Path) -> dict:
    """{process name: {calls, seconds, top}} of every profile written under ``folder``."""
    out = {}
    for p in sorted(Path(folder).glob("*.top.json")):
        try:
            out[p.name[:-len(".top.json")]] = json.loads(p.read_text())
        except (OSError, ValueError):
            continue
    return out
