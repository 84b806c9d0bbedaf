"""The per-capture time breakdown (runtime/breakdown.py) from a catalogue row's trace, and the
bus's ready/sent times that feed it."""
from __future__ import annotations

import pytest

from avatarbooth.runtime.breakdown import breakdown_summary, capture_breakdown, critical_path, format_breakdown, trace_rows


def row(t=100.0):
    """A capture requested at t: triggered 40 ms later; both players; landmarks; face fit and texture
    and body in parallel (the body fit ends last); the exporter; exported 20 ms after its AvatarReady."""
    return {"capture_id": "c", "state": "exported", "requested_at": t, "finished_at": t + 0.500, "trace": [
        ["coordinator", 0, t + 0.040, 0.0],
        ["dslr_trigger", 0, t + 0.050, 20.0, t + 0.041, t + 0.043, t + 0.046],
        ["depth_grabber", 0, t + 0.049, 10.0, t + 0.041, t + 0.043, t + 0.045],
        ["landmark_detector", 0, t + 0.080, 100.0, t + 0.071, t + 0.072, t + 0.075],
        ["face_fitter", 0, t + 0.190, 5.0, t + 0.181, t + 0.183, t + 0.186],
        ["texture_builder", 0, t + 0.190, 30.0, t + 0.181, t + 0.183, t + 0.186],
        ["body_fitter", 0, t + 0.200, 60.0, t + 0.181, t + 0.190, t + 0.195],
        ["exporter", 0, t + 0.300, 150.0, t + 0.261, t + 0.270, t + 0.290],
        ["done", 0, t + 0.480, 0.0]]}


def test_the_critical_path_follows_the_input_each_stage_waited_for_last():
    path = [e[0] for e in critical_path(trace_rows(row()))]
    assert path == ["coordinator", "dslr_trigger", "landmark_detector", "body_fitter", "exporter"]


def test_segments_of_the_path_add_up_to_the_capture_latency():
    b = capture_breakdown(row())
    assert b["total"] == pytest.approx(500.0)
    assert b["admission"] == pytest.approx(40.0) and b["finish"] == pytest.approx(20.0)
    ex = b["path"][-1]
    assert (ex["hop_in"], ex["queue"], ex["hop_out"], ex["work"], ex["publish"]) == pytest.approx((9.0, 20.0, 10.0, 150.0, 30.0))
    body = b["path"][-2]
    assert body["publish"] == pytest.approx(1.0)      # ended at +0.260, the exporter's newest input made at +0.261
    summed = b["admission"] + b["finish"] + sum(s[k] or 0.0 for s in b["path"] for k in ("publish", "hop_in", "queue", "hop_out", "work"))
    assert summed == pytest.approx(b["total"])


def test_summary_and_printout_over_captures_and_an_old_trace_without_the_bus_times():
    old = {"capture_id": "o", "state": "exported", "requested_at": 10.0, "finished_at": 10.3,
           "trace": [["coordinator", 0, 10.01, 0.0], ["exporter", 0, 10.1, 100.0], ["done", 0, 10.25, 0.0]]}
    s = breakdown_summary([row(100.0), row(200.0), old, {"state": "failed", "trace": []}])
    assert s["n"] == 3
    assert s["stages"]["exporter"]["queue"]["p50"] == pytest.approx(20.0)
    assert s["path_stages"][-1] == "exporter"
    text = "\n".join(format_breakdown(s, "test"))
    assert "landmark_detector" in text and "critical path" in text
    assert breakdown_summary([]) == {"n": 0} and "no exported capture" in format_breakdown({"n": 0}, "x")[0]

