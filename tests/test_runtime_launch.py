"""Launch files: parsing, impl words, substitution, endpoint rules (no processes)."""
from __future__ import annotations

import pytest
import yaml

from avatarbooth.launch.launchfile import LaunchError, load_launch
from avatarbooth.runtime import protocol as P


def write(tmp_path, doc):
    p = tmp_path / "x.yaml"
    p.write_text(yaml.safe_dump(doc))
    return p


def test_shipped_launch_files_resolve_every_node():
    replay = load_launch("replay")
    targets = {n.name: n.target for n in replay.nodes}
    assert targets["dslr_trigger"].endswith("player:DslrPlayer") and targets["depth_grabber"].endswith("player:DepthPlayer")
    assert targets["landmark_detector"] == "avatarbooth.nodes.landmark_detector.node:LandmarkDetector"
    station = load_launch("station.yaml")
    assert {n.name for n in station.nodes} == set(targets)
    assert station.nodes[1].target == "avatarbooth.nodes.dslr_trigger.ptp"


def test_impl_switch_by_one_word_and_replace(tmp_path):
    doc = {"nodes": [{"name": "dslr_trigger", "impl": "ptp"}, {"name": "depth_grabber", "impl": "kinect"}]}
    st = load_launch(write(tmp_path, doc), replace={"dslr_trigger": "player", "depth_grabber": "pkg.mod:Cls"})
    assert st.nodes[0].target.endswith("player:DslrPlayer") and st.nodes[1].target == "pkg.mod:Cls"
    for impl in ("realsense", "kinect", "player"):
        doc["nodes"][1]["impl"] = impl
        assert impl in load_launch(write(tmp_path, doc)).nodes[1].target


def test_params_substitution_and_station_settings(tmp_path):
    doc = {"station": {"out": str(tmp_path / "o"), "store": str(tmp_path / "s"), "run_dir": str(tmp_path / "r")},
           "nodes": [{"name": "exporter", "module": "a.b:C", "replicas": 3, "params": {"out_dir": "${out}/x", "l": ["${store}"]}}]}
    st = load_launch(write(tmp_path, doc))
    n = st.nodes[0]
    assert n.replicas == 3 and n.params["out_dir"] == f"{tmp_path / 'o'}/x" and n.params["l"] == [str(tmp_path / "s")]
    assert n.params["station"]["out"] == str(tmp_path / "o")
    assert st.endpoints["work"] == f"ipc://{(tmp_path / 'r').resolve()}/work.sock"


@pytest.mark.parametrize("node, match", [
    ({"name": "x"}, "module: package.module:Class"),
    ({"name": "dslr_trigger", "impl": "polaroid"}, "player, ptp"),
    ({"name": "x", "module": "a:B", "restart": "sometimes"}, "restart must be one of"),
    ({"name": "x", "module": "a:B", "replicas": 0}, "replicas must be a positive integer"),
    ({"module": "a:B"}, "needs a `name`"),
])
def test_bad_nodes_are_named(tmp_path, node, match):
    with pytest.raises(LaunchError, match=match):
        load_launch(write(tmp_path, {"nodes": [node]}))


def test_endpoint_rules(tmp_path):
    with pytest.raises(LaunchError, match="CURVE"):
        load_launch(write(tmp_path, {"endpoints": {"work": "tcp://192.168.1.5:5555"}, "nodes": []}))
    with pytest.raises(LaunchError, match="is not one of"):
        load_launch(write(tmp_path, {"endpoints": {"wrok": "ipc:///tmp/x"}, "nodes": []}))
    with pytest.raises(LaunchError, match="avatarbooth bus keys"):
        load_launch(write(tmp_path, {"station": {"curve": {"keys": str(tmp_path / "none")}}, "nodes": []}))
    assert P.check_endpoint("tcp://127.0.0.1:5000") and P.check_endpoint("tcp://10.0.0.2:5000", curve=True)
    with pytest.raises(ValueError, match="shorter"):
        P.ipc_endpoints("/tmp/" + "x" * 120)


def test_yaml_errors_name_the_file(tmp_path):
    p = tmp_path / "y.yaml"
    p.write_text("nodes: [unclosed")
    with pytest.raises(LaunchError, match="not valid YAML"):
        load_launch(p)
    p.write_text("station: {}\n")
    with pytest.raises(LaunchError, match="`nodes:` list"):
        load_launch(p)


def test_each_node_process_gets_one_library_thread_unless_the_operator_says_otherwise(tmp_path, monkeypatch):
    from avatarbooth.launch.launcher import THREAD_VARIABLES, thread_limits

    for k in THREAD_VARIABLES:
        monkeypatch.delenv(k, raising=False)
    doc = {"station": {"run_dir": str(tmp_path / "r")}, "nodes": [{"name": "exporter", "module": "a.b:C"}]}
    assert load_launch(write(tmp_path, doc)).threads_per_node == 1
    assert thread_limits(1) == {k: "1" for k in THREAD_VARIABLES}
    monkeypatch.setenv("OMP_NUM_THREADS", "4")              # the operator's own setting wins
    assert "OMP_NUM_THREADS" not in thread_limits(1) and thread_limits(2)["OPENCV_FOR_THREADS_NUM"] == "2"
    doc["station"]["threads_per_node"] = 0
    assert load_launch(write(tmp_path, doc)).threads_per_node == 0 and thread_limits(0) == {}
    doc["station"]["threads_per_node"] = "many"
    with pytest.raises(LaunchError, match="station.threads_per_node"):
        load_launch(write(tmp_path, doc))
