"""body_fitter on the launched station (launch/replay.yaml): DepthFrame + FaceLandmarks joined by
capture id over the real bus, on a synthetic capture with truth (slow: starts every node)."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest


@pytest.mark.slow
def test_replay_station_fits_the_body_of_a_synthetic_capture(tmp_path):
    from avatarbooth.synth.capture import synthesize_capture
    from avatarbooth.synth.options import SynthOptions
    from avatarbooth.recording import write_capture
    from avatarbooth.rig import load_rig
    from avatarbooth.synth.faces import load_face_photos

    rig = load_rig()
    capture, _ = synthesize_capture(0, 7, load_face_photos(None), rig, SynthOptions(dslr_scale=0.25))
    recs = tmp_path / "recs"
    write_capture(recs / capture.capture_id, capture)
    run = tmp_path / "r"
    cmd = [sys.executable, "-m", "avatarbooth.cli", "launch", "replay", "--recordings", str(recs),
           "--out", str(tmp_path / "out"), "--store", str(tmp_path / "store"), "--run", str(run),
           "--timeout", "150", "--json"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-2000:]
    doc = json.loads(proc.stdout)
    assert doc["exported"] == 1, doc
    sidecar = json.loads((tmp_path / "out" / capture.capture_id / "avatar.json").read_text())
    assert abs(sidecar["height_m"] - capture.truth["height_m"]) < 0.015
    assert set(sidecar["body_weights"]) == {"torso_upper", "torso_middle", "torso_lower", "female"}
