"""Where a capture's time goes through the station: per stage, the hops, the queue and the work.

A capture's catalogue row holds the trace of its AvatarReady envelope (every stage it passed),
one row per stage visit: ``[stage, replica, started_at, ms, input_at, ready_at, sent_at]``
(``messages.TraceEntry``; epoch seconds, ms), then ``["done", 0, created_at, 0]`` for the
AvatarReady itself. From them, per stage visit (all durations in ms):

- ``hop_in``   ``ready_at - input_at``: the newest input's encode, its PUT to the bus, the bus's
  validation and journal append, routing (and a join's completion by it);
- ``queue``    ``sent_at - ready_at``: waiting for a replica with credit (another capture's
  work, or this capture's other outputs of the same node);
- ``hop_out``  ``started_at - sent_at``: the WORK item to the replica and its strict decode;
- ``work``     ``ms``: the node's ``process``;
- ``publish``  ``input_at`` of the next stage on the path ``-`` this stage's end: what the
  producer did between its ``process`` and the message the next stage waited for (the ACK waits
  of outputs it published first).

The critical path walks back from the AvatarReady through the input each stage waited for
last (the producer whose work ended last before the stage's ``input_at``), so its segments add
up to the capture's latency: ``admission`` (requested -> triggered, the coordinator's admission
control) + the segments of every stage on the path + ``finish`` (AvatarReady made -> the
coordinator marks the capture exported).
"""
from __future__ import annotations

import numpy as np

SEGMENTS = ("publish", "hop_in", "queue", "hop_out", "work")


def trace_rows(row: dict) -> list[tuple]:
    """A catalogue row's trace as 7-tuples (rows of an older station, without the bus's times,
    padded with 0.0)."""
    out = []
    for e in row.get("trace") or []:
        e = list(e) + [0.0] * (7 - len(e))
        out.append((str(e[0]), int(e[1]), float(e[2]), float(e[3]), float(e[4]), float(e[5]), float(e[6])))
    return out


def stage_segments(entry: tuple) -> dict:
    """One stage visit -> its ``hop_in``, ``queue``, ``hop_out`` and ``work`` (ms; None where the
    trace lacks the bus's times)."""
    _stage, _replica, started, ms, input_at, ready_at, sent_at = entry
    known = input_at > 0 and ready_at > 0 and sent_at > 0
    return {"hop_in": 1e3 * (ready_at - input_at) if known else None,
            "queue": 1e3 * (sent_at - ready_at) if known else None,
            "hop_out": 1e3 * (started - sent_at) if known else None,
            "work": ms}


def critical_path(entries: list[tuple]) -> list[tuple]:
    """The stage visits the AvatarReady waited for, first (the coordinator's trigger) to last
    (the exporter): from the last stage back, each time the visit whose work ended last at or
    before the current visit's ``input_at``."""
    visits = [e for e in entries if e[0] != "done"]
    if not visits:
        return []
    done = [e for e in entries if e[0] == "done"]
    t_next = done[-1][2] if done else max(e[2] + e[3] / 1e3 for e in visits)
    path = []
    left = list(visits)
    while left:
        ends = [(e[2] + e[3] / 1e3, e) for e in left if e[2] + e[3] / 1e3 <= t_next + 1e-4]
        if not ends:
            break
        _end, e = max(ends, key=lambda x: x[0])
        path.append(e)
        left.remove(e)
        if e[4] <= 0:
            break      # the first stage (the coordinator's trigger) or an old trace: the walk ends
        t_next = e[4]
        left = [x for x in left if x[2] < e[2]]
    return path[::-1]


def capture_breakdown(row: dict) -> dict | None:
    """One exported capture's catalogue row -> ``{"total": ms, "admission": ms, "finish": ms,
    "path": [{"stage", segments...}], "stages": {stage: segments}}`` (None without a trace)."""
    entries = trace_rows(row)
    done = [e for e in entries if e[0] == "done"]
    path = critical_path(entries)
    if not path or not done or not row.get("finished_at") or not row.get("requested_at"):
        return None
    steps = []
    for i, e in enumerate(path):
        seg = stage_segments(e)
        t_out = path[i + 1][4] if i + 1 < len(path) else done[-1][2]
        seg["publish"] = 1e3 * (t_out - (e[2] + e[3] / 1e3)) if t_out > 0 else None
        steps.append({"stage": e[0], **seg})
    stages = {}
    for e in entries:
        if e[0] != "done":
            stages.setdefault(e[0], stage_segments(e))
    return {"total": 1e3 * (float(row["finished_at"]) - float(row["requested_at"])),
            "admission": 1e3 * (path[0][2] - float(row["requested_at"])),
            "finish": 1e3 * (float(row["finished_at"]) - done[-1][2]),
            "path": steps, "stages": stages}


def _pct(values, q):
    values = [v for v in values if v is not None]
    return round(float(np.percentile(values, q)), 1) if values else None


def breakdown_summary(rows: list[dict]) -> dict:
    """p50/p95 over exported captures of every stage's segments (ms), of the critical path's
    segments (summed per segment kind over the path) and of the admission and finish.

    Returns ``{"n", "total", "admission", "finish", "stages": {stage: {segment: {p50, p95}}},
    "path": {segment: {p50, p95}}, "path_stages": [stage, ...]}``; each p50 is taken on its own, so
    the p50s need not add up to the total's."""
    per = [b for b in (capture_breakdown(r) for r in rows if r.get("state") == "exported") if b]
    if not per:
        return {"n": 0}
    stages: dict[str, dict] = {}
    for b in per:
        for name, seg in b["stages"].items():
            for k, v in seg.items():
                stages.setdefault(name, {}).setdefault(k, []).append(v)
    path_sums = {k: [sum(s[k] or 0.0 for s in b["path"]) for b in per] for k in SEGMENTS}
    common = max((tuple(s["stage"] for s in b["path"]) for b in per), key=[tuple(s["stage"] for s in b["path"]) for b in per].count)
    return {"n": len(per),
            **{k: {"p50": _pct([b[k] for b in per], 50), "p95": _pct([b[k] for b in per], 95)}
               for k in ("total", "admission", "finish")},
            "stages": {name: {k: {"p50": _pct(v, 50), "p95": _pct(v, 95)} for k, v in segs.items()}
                       for name, segs in stages.items()},
            "path": {k: {"p50": _pct(v, 50), "p95": _pct(v, 95)} for k, v in path_sums.items()},
            "path_stages": list(common)}


def format_breakdown(summary: dict, title: str) -> list[str]:
    """The summary as printed lines: one row per stage (p50 ms of each segment), then the
    critical path's sums."""
    if not summary.get("n"):
        return [f"{title}: no exported capture with a trace"]

    def f(d):
        return "-" if d is None or d.get("p50") is None else f"{d['p50']:.1f}"

    lines = [f"{title} (n {summary['n']}; p50 ms; total p50 {f(summary['total'])}, p95 "
             f"{summary['total']['p95'] if summary['total']['p95'] is not None else '-'})",
             f"  {'stage':20s} {'hop_in':>7s} {'queue':>7s} {'hop_out':>7s} {'work':>7s}"]
    for name, segs in summary["stages"].items():
        lines.append(f"  {name:20s} " + " ".join(f"{f(segs.get(k)):>7s}" for k in ("hop_in", "queue", "hop_out", "work")))
    p = summary["path"]
    lines.append(f"  critical path {' > '.join(summary['path_stages'])}: admission {f(summary['admission'])}, "
                 + ", ".join(f"{k} {f(p[k])}" for k in SEGMENTS) + f", finish {f(summary['finish'])}")
    return lines
