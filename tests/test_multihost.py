"""Two hosts, one station (docs/MULTIHOST.md): the bus host and a processing host over tcp:// with
CURVE and the allow-list. The loopback addresses stand in for the hosts: the bus host binds on
127.0.0.1, the processing host's sockets connect from 127.0.0.2 (ZeroMQ's ``source;destination``
endpoint form), so the bus sees them arrive from another address.

A processing host whose client key is not in the bus host's ``allowed/`` folder is refused: its
node never registers and its launcher gives up naming the reason; one whose key is allowed gets
the work, and the capture it processes is exported.
"""
from __future__ import annotations

import json
import shutil
import signal
import subprocess
import time
from pathlib import Path

import pytest
import yaml

from avatarbooth.runtime import protocol as P
from tests.runtime_helpers import PY, StationProc, env, fake_graph, make_recording, short_run_dir

pytestmark = pytest.mark.timeout(180)

#: the nodes the processing host runs
REMOTE = ("landmark_detector", "exporter")


def free_port(host="127.0.0.1") -> int:
    import socket

    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def host_keys(tmp: Path) -> dict[str, Path]:
    """Bus host keys, an allowed processing host's keys, and an intruder's (a key pair never allowed)."""
    keys = {"a": tmp / "keys-a", "b": tmp / "keys-b", "x": tmp / "keys-x"}
    P.make_keys(keys["a"])
    for h in ("b", "x"):
        P.make_client_keys(keys[h], keys["a"] / "server.key")
    shutil.copy(keys["b"] / "client.key", keys["a"] / "allowed" / "host-b.key")
    return keys


def bus_host_graph(tmp: Path, keys: Path, ports: dict) -> tuple[Path, dict]:
    """The fake-stage graph with the REMOTE nodes marked ``remote: true`` and tcp:// endpoints."""
    graph = fake_graph(tmp)
    doc = yaml.safe_load(graph.read_text())
    doc["station"]["curve"] = {"keys": str(keys)}
    doc["endpoints"] = {k: f"tcp://127.0.0.1:{p}" for k, p in ports.items()}
    doc["nodes"] = [{"name": nd["name"], "module": nd["module"], "remote": True} if nd["name"] in REMOTE else nd
                    for nd in doc["nodes"]]
    graph.write_text(yaml.safe_dump(doc))
    return graph, doc


def processing_host_graph(tmp: Path, name: str, keys: Path, ports: dict, export_log: Path, lm_log: Path,
                          ready_timeout_s: float = 60.0) -> Path:
    """Host B's launch file: station.attach, its own keys, the bus host's work/hb endpoints from 127.0.0.2."""
    folder = tmp / name
    folder.mkdir()
    doc = {"station": {"name": name, "attach": True, "run_dir": str(short_run_dir(folder)), "out": str(folder / "out"),
                       "store": str(folder / "store"), "curve": {"keys": str(keys)}},
           "bus": {"heartbeat_s": 0.4},
           "endpoints": {k: f"tcp://127.0.0.2:0;127.0.0.1:{ports[k]}" for k in ("work", "hb")},
           "nodes": [{"name": "landmark_detector", "module": "tests.runtime_test_nodes:FakeLandmarks",
                      "params": {"log": str(lm_log)}, "ready_timeout_s": ready_timeout_s},
                     {"name": "exporter", "module": "tests.runtime_test_nodes:FakeExporter",
                      "params": {"log": str(export_log)}, "ready_timeout_s": ready_timeout_s}]}
    path = folder / "host.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


def workers(station) -> list[dict]:
    return station.client.request("ctl", {"cmd": "workers"})["workers"]


def test_a_processing_host_with_an_allowed_key_is_served_and_an_unknown_key_refused(tmp_path):
    keys = host_keys(tmp_path)
    ports = {k: free_port() for k in P.ENDPOINT_NAMES}
    graph_a, _ = bus_host_graph(tmp_path, keys["a"], ports)
    rec = make_recording(tmp_path / "recs" / "r", capture_id="r")
    export_log, lm_log = tmp_path / "export.log", tmp_path / "lm.log"
    a = StationProc(graph_a, short_run_dir(tmp_path))
    b = None
    try:
        assert not [w for w in workers(a) if w["group"] in REMOTE]
        # a capture asked for before any processing host is up waits on the bus (its groups were declared)
        cid = a.client.request("coordinator", {"cmd": "capture", "recording": str(rec)}, timeout_s=20)["capture_id"]

        # the intruder: same launch file shape, a key pair the bus host never allowed
        intruder = processing_host_graph(tmp_path, "host-x", keys["x"], ports, tmp_path / "x-export.log",
                                         tmp_path / "x-lm.log", ready_timeout_s=4)
        t0 = time.time()
        p = subprocess.run([PY, "-m", "avatarbooth.runtime.commands", "launch", str(intruder)], env=env(),
                           capture_output=True, text=True, timeout=60)
        print(f"intruder launcher: exit {p.returncode} after {time.time() - t0:.1f} s: {p.stderr.strip()[-300:]}")
        assert p.returncode == 1 and "did not report ready within 4 s" in p.stderr
        assert not [w for w in workers(a) if w["group"] in REMOTE]      # never registered
        assert not (tmp_path / "x-lm.log").exists()                     # and never got the waiting capture
        assert a.client.request("coordinator", {"cmd": "status", "capture_id": cid})["captures"][0]["state"] not in ("exported", "failed")

        # the allowed processing host: registers from 127.0.0.2 and processes the capture
        b = StationProc(processing_host_graph(tmp_path, "host-b", keys["b"], ports, export_log, lm_log),
                        short_run_dir(tmp_path / "host-b"))
        row = a.client.wait_terminal([cid], timeout_s=60)[0]
        assert row["state"] == "exported", row
        remote = [w for w in workers(a) if w["group"] in REMOTE]
        print("bus host sees:", [(w["node"], w["address"], w["pid"]) for w in remote])
        assert sorted(w["group"] for w in remote) == sorted(REMOTE)
        assert {w["address"] for w in remote} == {"127.0.0.2"}
        assert export_log.read_text().split() == [cid]                  # exported on host B, once
        assert lm_log.read_text().split()[0] == cid
        assert (tmp_path / "host-b" / "out" / cid / "avatar.json").is_file()
        listed = subprocess.run([PY, "-m", "avatarbooth.runtime.commands", "nodes", "--run", str(a.run_dir), "--json"],
                                env=env(), capture_output=True, text=True, timeout=30)
        rows = {n["name"]: n for n in json.loads(listed.stdout)["nodes"]}
        assert rows["exporter"]["state"] == "remote 127.0.0.2" and rows["landmark_detector"]["processed"] == 1
    finally:
        if b is not None:
            b.stop()
        a.stop()


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_the_real_station_with_its_landmark_detector_on_the_second_host_exports_a_synthetic_capture(tmp_path):
    """launch/replay.yaml split over two hosts: the real landmark detector runs on 127.0.0.2."""
    import sys

    from avatarbooth.cli import main

    caps = tmp_path / "caps"
    assert main(["synth", "--out", str(caps), "--count", "1", "--seed", "7", "--scale", "0.5", "--same-station"]) == 0
    keys = host_keys(tmp_path)
    ports = {k: free_port() for k in P.ENDPOINT_NAMES}
    repo = Path(__file__).resolve().parents[1]
    doc = yaml.safe_load((repo / "launch" / "replay.yaml").read_text())
    doc["station"]["curve"] = {"keys": str(keys["a"])}
    doc["endpoints"] = {k: f"tcp://127.0.0.1:{p}" for k, p in ports.items()}
    lm = next(nd for nd in doc["nodes"] if nd["name"] == "landmark_detector")
    doc["nodes"] = [{"name": nd["name"], "module": nd["module"], "remote": True} if nd is lm else nd for nd in doc["nodes"]]
    graph_a = tmp_path / "booth-a.yaml"
    graph_a.write_text(yaml.safe_dump(doc))
    host_b = tmp_path / "host-b"
    host_b.mkdir()
    graph_b = host_b / "booth-b.yaml"
    graph_b.write_text(yaml.safe_dump({
        "station": {"name": "booth-b", "attach": True, "run_dir": str(short_run_dir(host_b)), "out": str(host_b / "out"),
                    "store": str(host_b / "store"), "curve": {"keys": str(keys["b"])}},
        "endpoints": {k: f"tcp://127.0.0.2:0;127.0.0.1:{ports[k]}" for k in ("work", "hb")},
        "nodes": [dict(lm, params={**lm.get("params", {}), "store": str(host_b / "store")})]}))
    out, run_a = tmp_path / "out", short_run_dir(tmp_path)
    (run_a / "station.json").unlink(missing_ok=True)
    # the bus host first: it replays the recording and waits for its capture to be exported; the
    # StereoPair waits on its bus until the processing host's landmark detector registers
    a = subprocess.Popen([sys.executable, "-m", "avatarbooth.cli", "launch", str(graph_a), "--recordings", str(caps),
                          "--out", str(out), "--store", str(tmp_path / "store"), "--run", str(run_a)],
                         env=env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    b = None
    try:
        t_end = time.time() + 240
        while not (run_a / "station.json").exists() and a.poll() is None and time.time() < t_end:
            time.sleep(0.2)
        assert a.poll() is None, a.communicate()[1][-3000:]
        b = StationProc(graph_b, short_run_dir(host_b), timeout=180)
        stdout, stderr = a.communicate(timeout=420)
        assert a.returncode == 0, stderr[-3000:] + stdout[-2000:]
        assert "1 exported, 0 failed of 1" in stdout
        index = json.loads((out / "index.json").read_text())
        assert len(index["avatars"]) == 1 and (out / index["avatars"][0]["glb"]).is_file()
        # the landmark stage ran on host B: its preview went to host B's store, not the bus host's
        cid = index["avatars"][0]["capture_id"]
        assert (host_b / "store" / cid / "landmarks_preview.jpg").is_file()
        assert not (tmp_path / "store" / cid / "landmarks_preview.jpg").exists()
    finally:
        if a.poll() is None:
            a.send_signal(signal.SIGINT)
            a.wait(timeout=30)
        if b is not None:
            b.stop()
