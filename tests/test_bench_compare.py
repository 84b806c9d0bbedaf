"""`bench station --compare --profile`, `bench scaling` and the CPU hog on one small synthetic capture."""
from __future__ import annotations

import json

import pytest

SCALE = 0.35


@pytest.fixture(scope="module")
def capture_dir(tmp_path_factory):
    from avatarbooth.synth.commands import synthesize

    out = tmp_path_factory.mktemp("compare")
    synthesize(out, 1, seed=22, dslr_scale=SCALE)
    return out


@pytest.mark.slow
def test_compare_reports_both_paths_ratio_rss_and_profiles(capture_dir, tmp_path, capsys):
    from avatarbooth.cli import main

    prof = tmp_path / "prof"
    assert main(["bench", "station", str(capture_dir), "--compare", "--repeats", "1", "--warmup", "0",
                 "--profile", str(prof), "--load", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    lm = doc["stages"]["landmarks"]
    for path in ("full", "purpose"):
        assert lm[path]["n"] == 1 and lm[path]["p50_ms"] > 0 and lm[path]["peak_rss_mb"] > 50
        assert doc["processing_ms"][path]["n"] == 1
    assert lm["ratio_p50"] > 0 and doc["load"]
    assert doc["landmarks_parts_ms_both_photos"]["purpose"]["decode_ms"] > 0
    assert (prof / "landmark_detector-purpose.txt").is_file() and (prof / "face_fitter-full.html").is_file()
    tops = doc["profiles"]["top_costs"]["landmark_detector-purpose"]
    assert 1 <= len(tops) <= 3 and all(t["self_ms"] >= 0 for t in tops)


@pytest.mark.slow
def test_scaling_table_and_plot(capture_dir, tmp_path, capsys):
    import cv2

    from avatarbooth.cli import main

    png = tmp_path / "scaling.png"
    assert main(["bench", "scaling", "--sizes", f"1={capture_dir}", f"2={capture_dir}@1.4", "--subjects", "1", "2",
                 "--repeats", "1", "--plot", str(png), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    rows = doc["rows"]
    assert {(r["subjects"], r["decode"]) for r in rows} == {(n, p) for n in (1, 2) for p in ("full", "purpose")}
    assert len({r["megapixels"] for r in rows}) == 2
    assert all(r["wall_ms"] > 0 and r["peak_rss_mb"] > 0 for r in rows)
    img = cv2.imread(str(png))
    assert img is not None and img.shape[1] > 500


def test_scaling_rejects_a_bad_size_argument(capsys):
    from avatarbooth.cli import main

    assert main(["bench", "scaling", "--sizes", "18"]) == 2
    assert "LABEL=FOLDER" in capsys.readouterr().err


def test_station_rss_sums_every_process_under_the_bench(tmp_path):
    """The whole station's peak RSS counts each child process (here one holding ≈ 200 MB)."""
    import subprocess
    import sys
    import time

    from avatarbooth.pipeline.station import StationRss

    flag = tmp_path / "ready"
    code = ("import numpy as np, pathlib, time; a = np.ones(200 * 2**20, np.uint8); "
            f"pathlib.Path({str(flag)!r}).write_text('1'); time.sleep(30)")
    with StationRss(period=0.02) as rss:
        child = subprocess.Popen([sys.executable, "-c", code])
        try:
            t0 = time.time()
            while not flag.exists() and time.time() - t0 < 30:
                time.sleep(0.05)
            time.sleep(0.2)
        finally:
            child.kill()
            child.wait(10)
    assert flag.exists() and rss.peak_mb is not None and rss.peak_mb >= 200
    assert rss.peak_pss_mb is not None and rss.peak_pss_mb >= 150 and max(rss.per_node_mb.values()) >= 200


def test_perf_targets_are_judged_from_the_bench_figures():
    from avatarbooth.pipeline.bench import PERF_TARGETS, perf_target_rows

    run = {"per_min": 320.0, "peak_pss_mb_station": 1200.0, "peak_rss_mb_station": 1700.0,
           "preview_ms": {"one_in_flight": {"p50": 170.0}}}
    rows = {r["target"]: r for r in perf_target_rows({"landmarks": {"p50_ms": 55.0}},
                                                      {"runs": {"1": run, "2": None},
                                                       "latency_ms": {"p50": 240.0, "p95": 510.0}})}
    assert set(rows) == set(PERF_TARGETS)
    assert rows["landmarks_p50_ms"]["met"] and rows["capture_to_avatar_p50_ms"]["met"]
    assert rows["capture_to_avatar_p95_ms"]["met"] is False and rows["preview_p50_ms"]["met"] is False
    assert rows["throughput_per_min"]["met"] and rows["throughput_per_min"]["at_least"]
    assert rows["station_peak_mb"]["ours"] == 1200.0 and "1700" in rows["station_peak_mb"]["note"]
    empty = perf_target_rows({}, {"runs": {}})
    assert all(r["met"] is None for r in empty)
