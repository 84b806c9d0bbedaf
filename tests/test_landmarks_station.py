"""The real landmark detector and face fitter on the station runtime (real processes, ipc://
sockets): recordings of the astronaut picture at head height replayed through coordinator +
players + LandmarkDetector (2 replicas) + FaceFitter, the other stages test fakes. A corrupt
photo and a photo without a face fail their capture at landmark_detector, naming the photo, and
the replicas keep serving the rest."""
from __future__ import annotations

import importlib
import json
import subprocess

import numpy as np
import pytest
import yaml

importlib.import_module("dlib")
importlib.import_module("skimage.data")
importlib.import_module("avatarbooth.runtime.worker")

from tests.runtime_helpers import PY, env, short_run_dir  # noqa: E402

pytestmark = pytest.mark.timeout(180)


def _recording(folder, capture_id, c1, c2, cal):
    from avatarbooth.recording import Capture, write_capture

    depth = np.full((424, 512), 2000, np.uint16)
    meta = {"capture_id": capture_id, "subject": "Astronaut", "serials": {"c1": cal.c1.serial, "c2": cal.c2.serial,
                                                                          "depth": cal.depth.serial}}
    write_capture(folder, Capture(meta, cal, c1, c2, depth, depth.copy()))


def test_station_runs_real_landmark_and_face_nodes(tmp_path):
    import cv2

    from avatarbooth.nodes.landmark_detector.bench import station_calibration
    from avatarbooth.nodes.landmark_detector.synthetic import planar_face_photos, scaled_calibration

    cal = scaled_calibration(station_calibration(), 4)
    c1, c2 = planar_face_photos(cal)
    recs = tmp_path / "recs"
    for i in range(3):
        _recording(recs / f"ok{i}", f"ok{i}", c1, c2, cal)
    _recording(recs / "truncated", "truncated", c1[: len(c1) // 3], c2, cal)
    blank = cv2.imencode(".jpg", np.full((1296, 864, 3), 120, np.uint8))[1].tobytes()
    _recording(recs / "noface", "noface", c1, blank, cal)

    nodes = [
        {"name": "coordinator", "impl": "default", "params": {"max_in_flight": 8}},
        {"name": "dslr_trigger", "impl": "player"},
        {"name": "depth_grabber", "impl": "player"},
        {"name": "landmark_detector", "module": "avatarbooth.nodes.landmark_detector.node:LandmarkDetector", "replicas": 2,
         "params": {"backend": "dlib", "limits": {"max_yaw_deg": 20}}},
        {"name": "face_fitter", "module": "avatarbooth.nodes.face_fitter.node:FaceFitter", "params": {"max_rms_mm": 200}},
        {"name": "texture_builder", "module": "tests.runtime_test_nodes:FakeTexture"},
        {"name": "body_fitter", "module": "tests.runtime_test_nodes:FakeBody"},
        {"name": "exporter", "module": "tests.runtime_test_nodes:FakeExporter"},
    ]
    doc = {"station": {"name": "lm", "run_dir": str(short_run_dir(tmp_path)), "out": str(tmp_path / "out"),
                       "store": str(tmp_path / "store"), "capture_deadline_s": 120},
           "bus": {"heartbeat_s": 0.5, "liveness": 6, "join_deadline_s": 120}, "nodes": nodes}
    graph = tmp_path / "graph.yaml"
    graph.write_text(yaml.safe_dump(doc))
    p = subprocess.run([PY, "-m", "avatarbooth.cli", "launch", str(graph), "--recordings", str(recs), "--json"],
                       env=env(), capture_output=True, timeout=170)
    assert p.returncode in (0, 1), p.stderr.decode()[-3000:]
    out = json.loads(p.stdout)
    by_id = {r["capture_id"]: r for r in out["results"]}
    assert out["captures"] == 5
    for i in range(3):
        assert by_id[f"ok{i}"]["state"] == "exported", by_id[f"ok{i}"]
    assert by_id["truncated"]["state"] == "failed" and by_id["truncated"]["stage"] == "landmark_detector"
    assert "c1.jpg" in by_id["truncated"]["reason"] and "truncated" in by_id["truncated"]["reason"]
    assert by_id["noface"]["state"] == "failed" and by_id["noface"]["stage"] == "landmark_detector"
    assert "no face found in c2.jpg" in by_id["noface"]["reason"]
    # the capture's trace went through both real stages
    t = subprocess.run([PY, "-m", "avatarbooth.cli", "bus", "trace", "ok0", "--store", str(tmp_path / "store"), "--json"],
                       env=env(), capture_output=True, timeout=60)
    trace = json.dumps(json.loads(t.stdout))
    assert "landmark_detector" in trace and "face_fitter" in trace
