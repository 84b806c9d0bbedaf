"""Progress of the long commands (``rig build``, ``synth``, ``evaluate``, ``eval-*``, ``bench``,
``reprocess``, ``validate``): always on stderr, so stdout stays the command's result (pure JSON
with ``--json``).

* stderr is a terminal (and no ``--json``): a ``rich`` progress bar - label, bar, done/total,
  elapsed time and ETA; nested loops get a bar each.
* otherwise (a pipe, a log file, CI, or ``--json``): plain lines ``synth 3/10  4.2 s  ETA 9.8 s``,
  one per item (at most one a second past the first 20 items, and always the last).

A call site wraps its loop's iterable: ``for path in track(paths, "validate"):``. The CLI calls
:func:`configure` once with the command's ``--json`` flag.
"""
from __future__ import annotations

import sys
import time

_state = {"json": False, "live": None}


def configure(json_mode: bool = False) -> None:
    """Set the mode for this process's commands: ``json_mode`` forces plain lines."""
    _state["json"] = bool(json_mode)


def use_bar(stream=None) -> bool:
    """A rich bar when the stream is an interactive terminal and the command is not in --json mode."""
    stream = stream or sys.stderr
    try:
        tty = stream.isatty()
    except (AttributeError, ValueError):
        tty = False
    return tty and not _state["json"]


def format_line(label: str, done: int, total: int | None, elapsed_s: float) -> str:
    """``label done/total  elapsed  ETA`` (ETA from the mean time per item so far)."""
    if total:
        eta = elapsed_s / done * (total - done) if done else float("nan")
        eta_text = f"  ETA {eta:.1f} s" if done else ""
        return f"{label} {done}/{total}  {elapsed_s:.1f} s{eta_text}"
    return f"{label} {done}  {elapsed_s:.1f} s"


def track(iterable, label: str, total: int | None = None, stream=None):
    """Yield the items of ``iterable``, showing progress on stderr as the module docstring says."""
    if total is None:
        try:
            total = len(iterable)
        except TypeError:
            total = None
    stream = stream or sys.stderr
    if use_bar(stream):
        yield from _track_bar(iterable, label, total, stream)
    else:
        yield from _track_lines(iterable, label, total, stream)


def _track_lines(iterable, label, total, stream):
    t0 = time.perf_counter()
    last = 0.0
    done = 0
    for item in iterable:
        yield item
        done += 1
        now = time.perf_counter()
        if done <= 20 or now - last >= 1.0 or done == total:
            print(format_line(label, done, total, now - t0), file=stream, flush=True)
            last = now


def _track_bar(iterable, label, total, stream):
    from rich.console import Console
    from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn,
                               TimeRemainingColumn)

    owner = _state["live"] is None
    if owner:
        _state["live"] = Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                                  TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn(),
                                  console=Console(file=stream, force_terminal=True), transient=False)
        _state["live"].start()
    bar = _state["live"]
    task = bar.add_task(label, total=total)
    try:
        for item in iterable:
            yield item
            bar.advance(task)
    finally:
        if owner:
            bar.stop()
            _state["live"] = None
        else:
            bar.remove_task(task)
