"""End to end in one process: `avatarbooth process`, `evaluate`, `bench` on a synthetic
capture, and clear reports of stages that are not available."""
from __future__ import annotations

import importlib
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


def _stages_present() -> list[str]:
    from avatarbooth.pipeline import STAGES, StageUnavailable, stage_function

    missing = []
    for s in STAGES:
        try:
            stage_function(s)
        except StageUnavailable:
            missing.append(s)
    return missing


@pytest.fixture(scope="module")
def processed(capture_dir, tmp_path_factory):
    missing = _stages_present()
    if missing:
        pytest.skip(f"stages not in this checkout yet: {missing}")
    from avatarbooth.pipeline import run_pipeline
    from avatarbooth.recording import read_capture
    from avatarbooth.rig import load_rig

    out = tmp_path_factory.mktemp("avatars")
    cap = read_capture(capture_dir)
    return cap, run_pipeline(cap, load_rig(), out), out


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


def test_process_estimates_are_near_the_truth(processed):
    from avatarbooth.pipeline import evaluate_capture
    from avatarbooth.rig import load_rig

    cap, res, _ = processed
    row = evaluate_capture(cap, load_rig(), res, np.random.default_rng(0))
    assert row["height_cm"] < 5.0
    assert row["ipd_mm"] < 6.0
    assert row["landmark_3d_inner_mm"] < 10.0
    assert row["gender_correct"] is (res.results["gender"]["label"] == cap.truth["gender"])


@pytest.mark.slow
def test_process_command_json(capture_dir, tmp_path, capsys):
    if _stages_present():
        pytest.skip("stages missing")
    from avatarbooth.cli import main

    code = main(["process", str(capture_dir), "--out", str(tmp_path), "--json"])
    doc = json.loads(capsys.readouterr().out)
    assert code == 0 and doc["status"] == "exported"
    assert set(doc["timings_ms"]) >= {"landmarks", "face_fit", "texture", "gender", "body_fit", "export", "processing"}
    assert (tmp_path / doc["capture_id"] / "avatar.glb").is_file()


@pytest.mark.slow
def test_evaluate_and_bench_report_the_contract_keys(capture_dir, capsys):
    if _stages_present():
        pytest.skip("stages missing")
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


def test_a_missing_stage_is_named(capture_dir, monkeypatch):
    import avatarbooth.pipeline as pipeline
    from avatarbooth.recording import read_capture
    from avatarbooth.rig import load_rig

    monkeypatch.setitem(pipeline.STAGE_FUNCTIONS, "face_fit", ("avatarbooth.nodes.no_such_fitter", "fit_face_shape"))
    monkeypatch.setitem(pipeline.STAGE_FUNCTIONS, "landmarks", ("avatarbooth.nodes.no_such_detector", "detect"))
    res = pipeline.run_pipeline(read_capture(capture_dir), load_rig(), None)
    assert res.status == "incomplete" and res.stage == "landmarks"
    assert "avatarbooth.nodes.no_such_detector" in res.reason and "not available" in res.reason
    assert res.results["face_fit"]["status"] == "skipped"
    assert res.results["export"]["status"] == "skipped"
    with pytest.raises(pipeline.StageUnavailable, match="face_fit"):
        pipeline.stage_function("face_fit")


def test_process_rejects_a_folder_that_is_not_a_capture(tmp_path, capsys):
    from avatarbooth.cli import main

    assert main(["process", str(tmp_path), "--out", str(tmp_path / "out")]) == 1
    assert "capture.json is missing" in capsys.readouterr().err
    assert main(["eval", "captures", str(tmp_path)]) == 1
    assert "truth.json" in capsys.readouterr().err


@pytest.mark.slow
def test_bench_through_the_launched_station(capture_dir):
    """Latency and a short throughput window through launch/replay.yaml (slow: starts the station)."""
    if _stages_present():
        pytest.skip("stages missing")
    importlib.import_module("avatarbooth.launch.launcher")
    from avatarbooth.pipeline import measure_station

    res = measure_station(capture_dir.parent, 1, seconds=8, latency_count=2, backlog=3, drain_s=120)
    assert res["error"] == "" and res["exit_code"] == 0
    assert res["latency_ms"]["n"] >= 1 and res["latency_ms"]["p50"] > 0
    assert res["submitted"] >= 3 and res["lost"] == 0 and res["failed"] == 0
    assert res["per_min"] is None or res["per_min"] > 0
