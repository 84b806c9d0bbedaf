"""End to end in one process: `avatarbooth process`, `evaluate`, `bench` on a synthetic capture,
through the nodes of launch/replay.yaml on the in-process transport."""
from __future__ import annotations

import json

import numpy as np
import pytest

SCALE = 0.35  # a reduced-resolution capture: eye corners ≈ 200 px apart, enough for the detector


@pytest.fixture(scope="module")
def capture_dir(tmp_path_factory):
    from avatarbooth.synth.commands import synthesize

    out = tmp_path_factory.mktemp("e2e")
    synthesize(out, 1, seed=21, dslr_scale=SCALE)
    return out / "syn-0021-000"


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory):
    from avatarbooth.pipeline.inprocess import Pipeline

    with Pipeline(tmp_path_factory.mktemp("avatars")) as p:
        yield p


@pytest.fixture(scope="module")
def processed(capture_dir, pipeline):
    from avatarbooth.recording import read_capture

    return read_capture(capture_dir), pipeline.run(capture_dir), pipeline.out


def test_the_pipeline_runs_the_nodes_of_the_replay_launch_file(pipeline):
    """process/evaluate/bench run the classes and parameters launch/replay.yaml names (not a copy)."""
    from avatarbooth.launch.launchfile import load_launch
    from avatarbooth.runtime.worker import resolve_node_class

    station = load_launch("replay", out=str(pipeline.out), store=str(pipeline.store))
    specs = {s.name: s for s in station.nodes if s.name != "coordinator"}
    assert set(pipeline.graph.nodes) == set(specs)
    for name, node in pipeline.graph.nodes.items():
        assert type(node) is resolve_node_class(specs[name].target), name
        assert node.params == specs[name].params, name


def test_process_makes_avatar_files(processed):
    cap, res, out = processed
    assert res.status == "exported", res.reason
    for key in ("glb", "vrm", "json"):
        path = res.files[key]
        assert path.startswith(str(out / cap.capture_id))
        with open(path, "rb") as fh:
            head = fh.read(4)
        assert head == b"glTF" or key == "json"
    sidecar = json.loads(open(res.files["json"]).read())
    assert sidecar  # the exporter's sidecar
    assert (out / "index.json").is_file()
    for stage in ("landmarks", "face_fit", "texture", "gender", "body_fit", "export"):
        assert res.results[stage]["status"] == "ok"
        assert res.timings_ms[stage] > 0
    assert res.timings_ms["processing"] >= sum(res.timings_ms[s] for s in ("landmarks", "face_fit", "export"))


def test_process_estimates_are_near_the_truth(processed, pipeline):
    from avatarbooth.pipeline.evaluate import evaluate_capture
    from avatarbooth.rig import load_rig

    cap, res, _ = processed
    row = evaluate_capture(cap, load_rig(), res, np.random.default_rng(0), pipeline)
    assert row["height_cm"] < 5.0
    assert row["ipd_mm"] < 6.0
    assert row["landmark_3d_inner_mm"] < 10.0
    assert row["gender_correct"] == (res.results["gender"]["label"] == cap.truth["gender"])
    # the face-fit node on 1 px noisy truth landmarks recovers the rendered weights (DESIGN accuracy)
    assert row["face_weights_se_1px"] ** 0.5 < 0.1


@pytest.mark.slow
def test_process_command_json(capture_dir, tmp_path, capsys):
    from avatarbooth.cli import main

    code = main(["process", str(capture_dir), "--out", str(tmp_path), "--json"])
    doc = json.loads(capsys.readouterr().out)
    assert code == 0 and doc["status"] == "exported"
    assert set(doc["timings_ms"]) >= {"landmarks", "face_fit", "texture", "gender", "body_fit", "export", "processing"}
    assert (tmp_path / doc["capture_id"] / "avatar.glb").is_file()


@pytest.mark.slow
def test_evaluate_and_bench_report_the_contract_keys(capture_dir, capsys):
    from avatarbooth.cli import main

    assert main(["eval", "captures", str(capture_dir.parent), "--json"]) == 0
    ev = json.loads(capsys.readouterr().out)
    assert ev["count"] == 1
    for key in ("height_cm", "ipd_mm"):
        assert set(ev[key]) >= {"mean", "std", "max"} and ev[key]["mean"] >= 0
    for key in ("face_weights_rmse", "gender_accuracy", "reprojection_px", "landmark_nme"):
        assert key in ev
    assert main(["bench", "station", str(capture_dir.parent), "--no-station", "--warmup", "0", "--json"]) == 0
    b = json.loads(capsys.readouterr().out)
    assert set(b["stages"]) >= {"landmarks", "face_fit", "texture", "body_fit", "gender", "export"}
    assert b["stages"]["landmarks"]["p50_ms"] > 0
    assert set(b["processing_ms"]) >= {"p50", "p95"} and set(b["throughput_per_min"]) == {"1", "2"}
    assert any("station" in m for m in b["not_measured"])


def test_process_rejects_a_folder_that_is_not_a_capture(tmp_path, capsys):
    from avatarbooth.cli import main

    assert main(["process", str(tmp_path), "--out", str(tmp_path / "out")]) == 1
    assert "capture.json is missing" in capsys.readouterr().err
    assert main(["eval", "captures", str(tmp_path)]) == 1
    assert "truth.json" in capsys.readouterr().err


@pytest.mark.slow
def test_bench_through_the_launched_station(capture_dir, tmp_path):
    """Latency, a burst of two, a short throughput window through launch/replay.yaml, where the
    time went and a profile per process (slow: starts the station)."""
    from avatarbooth.pipeline.station import measure_station
    from avatarbooth.runtime.breakdown import SEGMENTS

    res = measure_station(capture_dir.parent, 1, seconds=8, latency_count=2, backlog=3, drain_s=120, in_flight=(2,),
                          profile=tmp_path / "prof")
    assert res["error"] == "" and res["exit_code"] == 0
    assert res["latency_ms"]["n"] >= 1 and res["latency_ms"]["p50"] > 0
    assert res["submitted"] >= 3 and res["lost"] == 0 and res["failed"] == 0
    assert res["per_min"] is None or res["per_min"] > 0
    assert res["in_flight"]["2"]["preview_ms"]["n"] == 2 and res["in_flight"]["2"]["latency_ms"]["n"] == 2
    # every segment measured through the real bus, none negative (the clocks are one host's)
    b = res["breakdown"]["backlog_3"]
    assert b["n"] >= 3 and b["path_stages"][0] == "coordinator" and b["path_stages"][-1] == "exporter"
    assert "landmark_detector" in b["path_stages"]
    for stage, segs in b["stages"].items():
        for k, v in segs.items():
            assert stage == "coordinator" or v["p50"] is not None, (stage, k)
            assert v["p50"] is None or v["p50"] >= -1.0, (stage, k, v)
    assert all(b["path"][k]["p50"] >= -1.0 for k in SEGMENTS) and b["admission"]["p50"] >= 0
    procs = res["profiles"]["processes"]
    assert {"bus", "landmark_detector-0", "exporter-0"} <= set(procs), sorted(procs)
    assert procs["landmark_detector-0"]["calls"] >= 5 and procs["landmark_detector-0"]["top"]
