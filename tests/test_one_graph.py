"""One graph: `process` runs the nodes of the launch file in one process, and gives the avatar
the launched station gives.

The fast tests run the in-process transport on the test-only stages of
``tests/runtime_test_nodes.py`` (the real players, the launcher's loader, the real codec); the
equality test runs one small synthetic capture through ``avatarbooth process`` and through
``avatarbooth launch launch/replay.yaml`` (every real stage its own process, the real bus) and
compares the two avatars.
"""
from __future__ import annotations

import json
import struct
import subprocess
from pathlib import Path

import numpy as np
import pytest
import yaml

from avatarbooth.runtime import Node

from tests.runtime_helpers import PY, env, fake_graph, make_recording, short_run_dir

REPO = Path(__file__).resolve().parents[1]
REPLAY = REPO / "launch" / "replay.yaml"


def _graph(tmp_path):
    from avatarbooth.launch.launchfile import load_launch
    from avatarbooth.runtime.inprocess import InProcessGraph

    return InProcessGraph(load_launch(fake_graph(tmp_path)))


def _trigger(folder):
    from avatarbooth.messages import Trigger

    return Trigger(subject="Test Subject", recording=str(folder))


def test_the_launch_files_nodes_run_joined_by_capture_in_dataflow_order(tmp_path):
    rec = make_recording(tmp_path / "recs" / "c0", capture_id="c0")
    with _graph(tmp_path) as graph:
        assert "coordinator" not in graph.nodes            # it needs the station's sockets
        assert type(graph.nodes["landmark_detector"]).__name__ == "FakeLandmarks"   # the launch file's module:
        run = graph.run([_trigger(rec)], "c0")
    schemas = [s.schema for s in run.sent]
    # each join ran once, when all its inputs had arrived
    assert schemas.count("BodyShape") == 1 and schemas.count("AvatarReady") == 1
    assert sorted(schemas) == sorted(["Trigger", "StereoPair", "DepthFrame", "FaceLandmarks", "FaceShape",
                                      "FaceTexture", "BodyShape", "AvatarReady"])
    ready = run.last("AvatarReady")
    assert ready.envelope.capture_id == "c0" and ready.envelope.producer == "exporter"
    # the envelope's trace names every node on the way to the avatar, as over the bus
    stages = [e.stage for e in ready.envelope.trace]
    assert stages[0] == "coordinator" and stages[-1] == "exporter"
    assert set(stages) == {"coordinator", "dslr_trigger", "depth_grabber", "landmark_detector", "face_fitter",
                           "texture_builder", "body_fitter", "exporter"}
    # through the codec: blobs and arrays are framed without a copy (views of the producer's
    # buffers), decoded strictly for each consumer
    pair, depth = run.last("StereoPair"), run.last("DepthFrame")
    assert pair.message().c1_jpeg == b"\xff\xd8fake-jpeg-c1"
    assert isinstance(depth.frames[2], memoryview) and not isinstance(depth.frames[2].obj, bytes)
    assert depth.message().depth.shape == (424, 512)
    assert (tmp_path / "out" / "c0" / "avatar.json").is_file()


def test_a_stage_failure_fails_the_capture_at_that_stage_and_stops_its_joins(tmp_path):
    from avatarbooth.pipeline.inprocess import Pipeline

    make_recording(tmp_path / "recs" / "bad", capture_id="bad", c1=b"NOFACE")
    with Pipeline(tmp_path / "out", launch=fake_graph(tmp_path)) as pipeline:
        res = pipeline.run(tmp_path / "recs" / "bad")
    assert res.status == "failed" and res.stage == "landmarks" and "no face found in c1.jpg" in res.reason
    assert res.results["landmarks"]["status"] == "failed"
    assert res.results["face_fit"]["status"] == "skipped" and res.results["export"]["status"] == "skipped"
    assert not (tmp_path / "out" / "bad").exists()
    assert [n for n, _, _ in res.trace] == ["dslr_trigger", "depth_grabber", "landmark_detector"]


class SilentTexture(Node):
    """A texture stage that publishes nothing (a bug): the exporter's join never completes."""

    name = "texture_builder"
    inputs = ["FaceLandmarks"]
    outputs = ["FaceTexture"]

    def process(self, inputs, ctx):
        return []


def test_a_join_left_incomplete_names_what_the_node_never_got(tmp_path):
    from avatarbooth.pipeline.inprocess import Pipeline

    launch = fake_graph(tmp_path)
    doc = yaml.safe_load(launch.read_text())
    for node in doc["nodes"]:
        if node["name"] == "texture_builder":
            node["module"] = "tests.test_one_graph:SilentTexture"
    launch.write_text(yaml.safe_dump(doc))
    rec = make_recording(tmp_path / "recs" / "c2", capture_id="c2")
    with Pipeline(tmp_path / "out", launch=launch) as pipeline:
        res = pipeline.run(rec)
    assert res.status == "failed" and res.stage == "export"
    assert "exporter never got FaceTexture" in res.reason
    assert res.results["body_fit"]["status"] == "ok" and res.results["export"]["status"] == "failed"


def test_a_missing_recording_file_fails_at_the_player_naming_the_file(tmp_path):
    from avatarbooth.pipeline.inprocess import Pipeline

    rec = make_recording(tmp_path / "recs" / "c1", capture_id="c1")
    (rec / "depth.png").unlink()
    with Pipeline(tmp_path / "out", launch=fake_graph(tmp_path)) as pipeline:
        res = pipeline.run(rec)
    assert res.status == "failed" and res.stage == "depth_grabber" and "depth.png is missing" in res.reason


def test_a_message_the_wire_refuses_fails_the_capture_like_the_station(tmp_path):
    """A StereoPair whose frames are cut short: the landmark node gets the worker's bad_message error."""
    from avatarbooth.messages import StereoPair, encode, make_envelope
    from avatarbooth.runtime.inprocess import GraphRun, Sent

    with _graph(tmp_path) as graph:
        pair = StereoPair(c1_jpeg=b"\xff\xd8a", c2_jpeg=b"\xff\xd8b", calibration={})
        env_ = make_envelope(pair, "cut", producer="test")
        frames = encode(pair, env_)[:-1]
        graph._run = GraphRun()
        graph._work(graph.nodes["landmark_detector"], [Sent(env_, frames)], route=False)
        (err,) = graph._run.errors()
    assert err.kind == "bad_message" and err.stage == "landmark_detector" and "truncated StereoPair" in err.reason


def test_process_refuses_a_folder_that_is_not_a_capture_before_loading_models(tmp_path, capsys):
    from avatarbooth.cli import main

    assert main(["process", str(tmp_path), "--out", str(tmp_path / "out")]) == 1
    assert "capture.json is missing" in capsys.readouterr().err


# ------------------------------------------------------------------------------ the same avatar

def glb_chunks(path: Path) -> tuple[dict, bytes]:
    """(the JSON chunk as a dict, the BIN chunk's bytes) of a binary glTF file."""
    data = Path(path).read_bytes()
    magic, _version, length = struct.unpack_from("<III", data, 0)
    assert magic == 0x46546C67 and length == len(data), f"{path}: not a .glb"
    chunks, pos = {}, 12
    while pos < length:
        n, kind = struct.unpack_from("<II", data, pos)
        chunks[kind] = data[pos + 8:pos + 8 + n]
        pos += 8 + n
    return json.loads(chunks[0x4E4F534A]), chunks.get(0x004E4942, b"")


def glb_images(doc: dict, binary: bytes) -> list[bytes]:
    """The bytes of every image embedded in the BIN chunk (the face texture among them)."""
    out = []
    for im in doc.get("images", []):
        view = doc["bufferViews"][im["bufferView"]]
        start = view.get("byteOffset", 0)
        out.append(binary[start:start + view["byteLength"]])
    return out


#: sidecar keys that name the run or the moment, not the avatar
RUN_KEYS = {"exported_at", "run_id", "files", "glb", "vrm", "json"}


def without_run_keys(x):
    if isinstance(x, dict):
        return {k: without_run_keys(v) for k, v in x.items() if k not in RUN_KEYS}
    if isinstance(x, list):
        return [without_run_keys(v) for v in x]
    return x


@pytest.fixture(scope="module")
def small_capture(tmp_path_factory) -> Path:
    from avatarbooth.synth.commands import synthesize

    out = tmp_path_factory.mktemp("one_graph_caps")
    synthesize(out, 1, seed=21, dslr_scale=0.35)
    return out


@pytest.mark.slow
def test_process_and_the_launched_station_give_the_same_avatar(small_capture, tmp_path):
    """One capture through `avatarbooth process` and through `avatarbooth launch launch/replay.yaml`
    (slow: starts every stage as its own process)."""
    from avatarbooth.cli import main

    folder = next(p for p in small_capture.iterdir() if (p / "capture.json").is_file())
    cid = json.loads((folder / "capture.json").read_text())["capture_id"]
    station_out = tmp_path / "station"
    p = subprocess.run([PY, "-m", "avatarbooth.runtime.commands", "launch", str(REPLAY), "--recordings", str(small_capture),
                        "--out", str(station_out / "out"), "--store", str(station_out / "store"),
                        "--run", str(short_run_dir(tmp_path)), "--timeout", "240", "--json"],
                       env=env(), capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    launched = json.loads(p.stdout)
    assert launched["exported"] == 1, launched
    assert main(["process", str(folder), "--out", str(tmp_path / "process")]) == 0

    a, b = tmp_path / "process" / cid, station_out / "out" / cid
    side_a, side_b = (json.loads((d / "avatar.json").read_text()) for d in (a, b))
    for key in ("height_m", "ipd_mm"):
        assert side_a[key] == side_b[key], key
    for key in ("face_weights", "body_weights"):
        assert side_a[key] == side_b[key] and len(side_a[key]) > 0, key
    assert without_run_keys(side_a) == without_run_keys(side_b)
    for name in ("avatar.glb", "avatar.vrm"):
        (doc_a, bin_a), (doc_b, bin_b) = glb_chunks(a / name), glb_chunks(b / name)
        assert doc_a["accessors"] == doc_b["accessors"] and doc_a["bufferViews"] == doc_b["bufferViews"], name
        assert without_run_keys(doc_a) == without_run_keys(doc_b), name
        assert len(bin_a) > 100_000 and bin_a == bin_b, f"{name}: mesh/texture buffers differ"
        images = glb_images(doc_a, bin_a)
        assert images and images == glb_images(doc_b, bin_b)
    # the figures are the avatar's, not placeholders: near the synthetic subject's truth
    truth = json.loads((folder / "truth.json").read_text())
    assert abs(side_a["height_m"] - truth["height_m"]) < 0.05
    assert abs(side_a["ipd_mm"] - truth["ipd_mm"]) < 6.0
    assert np.isfinite(list(side_a["face_weights"].values())).all()
