"""Integration tests over real processes and ipc:// sockets: redelivery, backpressure, bad
messages, failures, deadlines, shutdown, CLI introspection, record/replay.

Every wait is bounded; the graph uses the real bus, coordinator, players and launcher with the
test-only stage nodes of tests/runtime_test_nodes.py.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import pytest
import yaml

from tests.runtime_helpers import PY, StationProc, alive, env, fake_graph, make_recording, short_run_dir, wait_gone

pytestmark = pytest.mark.timeout(120)


def cli(*args, timeout=60, check=True):
    p = subprocess.run([PY, "-m", "avatarbooth.runtime.commands", *map(str, args)], env=env(), capture_output=True, timeout=timeout)
    if check and p.returncode != 0:
        raise AssertionError(f"avatarbooth {' '.join(map(str, args))} -> {p.returncode}: {p.stderr.decode()[-2000:]}")
    return p


def submit(client, recording, n=1, **kw):
    ids = []
    for _ in range(n):
        rep = client.request("coordinator", {"cmd": "capture", "recording": str(recording), **kw}, timeout_s=20)
        assert "error" not in rep, rep
        ids.append(rep["capture_id"])
    return ids


def lines(path):
    return Path(path).read_text().split("\n")[:-1] if Path(path).exists() else []


@pytest.mark.slow   # the default run's chaos test kills replicas and stages too
def test_two_replicas_one_sigkilled_all_50_exported_none_twice(tmp_path):
    rec = make_recording(tmp_path / "recs" / "r", capture_id="r")
    lm_log, ex_log = tmp_path / "lm.log", tmp_path / "ex.log"
    graph = fake_graph(tmp_path, landmark_replicas=2, landmark_sleep=0.12, log=lm_log, export_log=ex_log)
    st = StationProc(graph, short_run_dir(tmp_path))
    try:
        ids = submit(st.client, rec, 50)
        assert len(set(ids)) == 50
        procs = [p for p in st.client.processes() if p["name"] == "landmark_detector"]
        assert len(procs) == 2
        victim = procs[0]["pid"]
        t_end = time.time() + 30
        while time.time() < t_end:   # kill it while it holds an item, after some captures went through
            workers = st.client.request("ctl", {"cmd": "workers"})["workers"]
            busy = [w for w in workers if w["pid"] == victim and w["in_flight"] > 0]
            if len(lines(lm_log)) >= 8 and busy:
                break
            time.sleep(0.01)
        os.kill(victim, signal.SIGKILL)
        rows = st.client.wait_terminal(ids, timeout_s=60)
        states = {r["capture_id"]: r["state"] for r in rows}
        assert len(states) == 50 and set(states.values()) == {"exported"}, [r for r in rows if r["state"] != "exported"][:3]
        exported = lines(ex_log)
        assert sorted(exported) == sorted(ids)            # every capture exported exactly once
        stats = st.client.request("ctl", {"cmd": "stats"})
        assert stats["groups"]["landmark_detector"]["redelivered"] >= 1
        assert stats["groups"]["exporter"]["done"] == 50
        survivors = {int(l.split()[1]) for l in lines(lm_log)} - {victim}
        assert len(survivors) == 1
    finally:
        st.stop()


def source_sink_graph(tmp_path, count, nbytes, queue_bytes, sleep_s, first_sleep_s=0.0):
    doc = {"station": {"name": "bp", "run_dir": str(short_run_dir(tmp_path)), "out": str(tmp_path / "out"),
                       "store": str(tmp_path / "store")},
           "bus": {"heartbeat_s": 0.2, "queue_bytes": queue_bytes},
           "nodes": [{"name": "source", "module": "tests.runtime_test_nodes:Source",
                      "params": {"count": count, "nbytes": nbytes, "log": str(tmp_path / "src.log")}},
                     {"name": "sink", "module": "tests.runtime_test_nodes:SlowSink",
                      "params": {"sleep_s": sleep_s, "first_sleep_s": first_sleep_s, "nbytes": nbytes,
                                 "log": str(tmp_path / "sink.log")}}]}
    path = tmp_path / "bp.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


def test_slow_consumer_loses_nothing_and_memory_stays_bounded(tmp_path):
    import psutil

    count, nbytes, limit = 40, 4 << 20, 24 << 20            # 160 MB through a 24 MB bus
    # the sink holds its first message 5 s (the producer fills the 24 MB queue meanwhile, however
    # slow the machine or the journal's fsync), then takes 0.1 s a message
    st = StationProc(source_sink_graph(tmp_path, count, nbytes, limit, 0.1, first_sleep_s=5.0), short_run_dir(tmp_path))
    try:
        pids = st.pids()
        peak_rss = 0
        t_end = time.time() + 60
        while len(lines(tmp_path / "sink.log")) < count and time.time() < t_end:
            for pid in pids:
                try:
                    peak_rss = max(peak_rss, psutil.Process(pid).memory_info().rss)
                except psutil.NoSuchProcess:
                    pass
            time.sleep(0.05)
        got = lines(tmp_path / "sink.log")
        assert sorted(got) == sorted(f"src-{i:04d} ok" for i in range(count))   # all, intact, once
        stats = st.client.request("ctl", {"cmd": "stats"})
        assert stats["peak_bytes"] <= limit
        assert stats["busy_replies"] > 0                     # the producer was held back
        assert peak_rss < 1 << 30
    finally:
        st.stop()


@pytest.fixture(scope="module")
def station(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("station")
    ex_log = tmp / "ex.log"
    graph = fake_graph(tmp, export_log=ex_log, deadline=20.0)
    st = StationProc(graph, short_run_dir(tmp))
    st.tmp, st.ex_log = tmp, ex_log
    st.rec = make_recording(tmp / "recs" / "good", capture_id="good", subject="Ada")
    yield st
    st.stop()


def test_garbage_truncated_and_wrong_version_get_error_replies_and_bus_keeps_serving(station):
    import msgspec
    import zmq

    from avatarbooth.messages import Trigger, encode, make_envelope
    from avatarbooth.runtime import protocol as P

    sock = zmq.Context.instance().socket(zmq.DEALER)
    sock.setsockopt(zmq.LINGER, 0)
    sock.connect(station.client.endpoints["work"])

    def put(frames, seq):
        sock.send_multipart([P.PUT, seq, b"", *frames])
        assert sock.poll(5000), "no reply from the bus"
        return sock.recv_multipart()

    msg = Trigger(subject="x", recording="")
    good = [bytes(f) for f in encode(msg, make_envelope(msg, "ghost-capture"))]
    rep = put([b"\x00garbage\xff", b"more garbage"], b"1")
    assert rep[0] == P.NACK and rep[1] == b"1" and b"bad envelope" in rep[2]
    rep = put(good[:1], b"2")
    assert rep[0] == P.NACK and b"truncated" in rep[2]
    env = msgspec.msgpack.decode(good[0])
    env["version"] = 7
    rep = put([msgspec.msgpack.encode(env), good[1]], b"3")
    assert rep[0] == P.NACK and b"version mismatch" in rep[2] and b"v7" in rep[2]
    env["version"], env["schema"] = 1, "Bogus"
    rep = put([msgspec.msgpack.encode(env), good[1]], b"4")
    assert rep[0] == P.NACK and b"unknown schema" in rep[2]
    sock.send_multipart([b"NONSENSE"])
    assert sock.poll(5000) and b"unknown command" in sock.recv_multipart()[-1]
    sock.close(0)
    req = zmq.Context.instance().socket(zmq.REQ)          # the coordinator's control endpoint too
    req.setsockopt(zmq.LINGER, 0)
    req.connect(station.client.endpoints["coordinator"])
    for bad, match in ((b"\xff not json", "codec"), (b"not json", "Expecting value"), (b'{"cmd": "explode"}', "unknown command"),
                       (b'{"cmd": "capture", "subject": "x", "overrides": {"gender": "robot"}}', "gender")):
        req.send(bad)
        assert req.poll(5000)
        assert match in json.loads(req.recv())["error"]
    req.close(0)
    assert station.client.request("ctl", {"cmd": "stats"})["nacks"] >= 4
    # ... and the station still serves
    ids = submit(station.client, station.rec)
    rows = station.client.wait_terminal(ids, 30)
    assert rows[0]["state"] == "exported"


def test_stage_failure_fails_capture_with_reason_and_node_keeps_serving(station):
    bad = make_recording(station.tmp / "recs" / "noface", capture_id="noface", c1=b"NOFACE")
    ids = submit(station.client, bad) + submit(station.client, station.rec)
    rows = {r["capture_id"]: r for r in station.client.wait_terminal(ids, 30)}
    failed = rows[ids[0]]
    assert failed["state"] == "failed" and failed["stage"] == "landmark_detector"
    assert "no face found" in failed["reason"]
    assert rows[ids[1]]["state"] == "exported"


def test_missing_recording_file_fails_at_the_player_naming_the_file(station):
    broken = make_recording(station.tmp / "recs" / "broken", capture_id="broken")
    (broken / "depth.png").unlink()
    ids = submit(station.client, broken)
    row = station.client.wait_terminal(ids, 30)[0]
    assert row["state"] == "failed" and row["stage"] == "depth_grabber" and "depth.png is missing" in row["reason"]


def test_serial_mismatch_is_warned(station):
    odd = make_recording(station.tmp / "recs" / "odd", capture_id="odd", serial_c1="OTHER")
    ids = submit(station.client, odd)
    row = station.client.wait_terminal(ids, 30)[0]
    assert row["state"] == "exported"
    assert any("c1" in w and "OTHER" in w and "recalibrate" in w for w in row["warnings"])


def test_cli_capture_status_nodes_topics_trace_reprocess_forget(station):
    run = str(station.run_dir)
    p = cli("capture", "Grace", "--recording", station.rec, "--gender", "female", "--wait", 30, "--json", "--run", run)
    cap = json.loads(p.stdout)
    cid = cap["capture_id"]
    assert cap["state"] == "exported" and cap["overrides"] == {"gender": "female"}
    assert (station.store_dir / cid / "capture.json").is_file() if hasattr(station, "store_dir") else True

    nodes = json.loads(cli("nodes", "--json", "--run", run).stdout)["nodes"]
    names = {n["name"] for n in nodes}
    assert {"bus", "coordinator", "dslr_trigger", "depth_grabber", "landmark_detector", "exporter"} <= names
    assert all(isinstance(n["pid"], int) and n["state"] in ("ready", "busy") for n in nodes), nodes

    topics = json.loads(cli("topics", "--json", "--run", run).stdout)
    assert topics["topics"]["StereoPair"]["count"] >= 1 and "landmark_detector" in topics["topics"]["StereoPair"]["consumers"]

    trace = json.loads(cli("trace", cid, "--json", "--run", run).stdout)
    stages = [s["stage"] for s in trace["stages"]]
    assert stages[0] == "coordinator" and "exporter" in stages and "body_fitter" in stages
    assert trace["total_ms"] is not None and trace["total_ms"] >= 0

    status = json.loads(cli("status", cid, "--json", "--run", run).stdout)["captures"][0]
    assert status["subject"] == "Grace" and status["avatar"]["files"]["json"].endswith("avatar.json")

    before = len(lines(station.ex_log))
    proc = cli("reprocess", cid, "--wait", 30, "--json", "--run", run)
    rep = json.loads(proc.stdout)
    assert rep["state"] == "exported" and rep["runs"] == 2
    assert f"reprocess {cid} 1/1" in proc.stderr.decode()   # its progress, plain lines off a terminal
    assert lines(station.ex_log)[before:] == [cid]         # a new run of the same capture, exported once more

    avatar = Path(status["avatar"]["files"]["json"])
    store_dir = Path(status["store_dir"])
    assert avatar.is_file() and store_dir.is_dir()
    rep = json.loads(cli("forget", "Grace", "--json", "--run", run).stdout)
    assert cid in rep["captures"]
    assert not avatar.exists() and not store_dir.exists()
    assert cli("status", cid, "--run", run, check=False).returncode == 1
    assert cli("capture", "--run", run, check=False).returncode == 1     # no subject, no recording


def test_messages_command_lists_schemas():
    out = json.loads(cli("messages", "--json").stdout)
    names = {s["schema"]: s["version"] for s in out["schemas"]}
    assert names["FaceLandmarks"] == 2 and "StageError" in names


def test_join_deadline_fails_capture_naming_the_missing_input(tmp_path):
    graph = fake_graph(tmp_path, deadline=2.0)
    doc = yaml.safe_load(graph.read_text())
    doc["nodes"] = [n for n in doc["nodes"] if n["name"] != "texture_builder"]
    doc["station"]["capture_deadline_s"] = 30
    graph.write_text(yaml.safe_dump(doc))
    rec = make_recording(tmp_path / "r", capture_id="r")
    st = StationProc(graph, short_run_dir(tmp_path))
    try:
        row = st.client.wait_terminal(submit(st.client, rec), 20)[0]
        assert row["state"] == "failed" and row["stage"] == "exporter" and "FaceTexture" in row["reason"]
    finally:
        st.stop()


def test_ctrl_c_stops_every_process_within_5_s(tmp_path):
    st = StationProc(fake_graph(tmp_path), short_run_dir(tmp_path))
    pids = st.pids()
    assert len(pids) == 9 and all(alive(p) for p in pids)
    t0 = time.time()
    os.killpg(st.p.pid, signal.SIGINT)     # what a terminal's Ctrl-C does: the launcher's whole group
    st.p.wait(timeout=10)
    left = wait_gone(pids + [st.p.pid], 5.0 - (time.time() - t0))
    assert not left, f"still running after Ctrl-C: {left}"
    assert st.p.returncode == 0
    assert not (st.run_dir / "station.json").exists()


def test_sigkill_of_the_launcher_leaves_no_orphan(tmp_path):
    st = StationProc(fake_graph(tmp_path), short_run_dir(tmp_path))
    pids = st.pids()
    os.kill(st.p.pid, signal.SIGKILL)
    st.p.wait(timeout=5)
    left = wait_gone(pids, 8.0)
    if left:
        for p in left:
            os.kill(p, signal.SIGKILL)
    assert not left, f"orphans after the launcher was killed: {left}"


def test_launch_with_recordings_exits_when_all_terminal(tmp_path):
    for i in range(3):
        make_recording(tmp_path / "recs" / f"c{i}", capture_id=f"c{i}")
    make_recording(tmp_path / "recs" / "bad", capture_id="bad", c1=b"NOFACE")
    mcap = tmp_path / "all.mcap"
    graph = fake_graph(tmp_path, extra_nodes=[{"name": "recorder", "impl": "mcap", "params": {"path": str(mcap)}}])
    p = cli("launch", graph, "--recordings", tmp_path / "recs", "--json", timeout=90)
    out = json.loads(p.stdout)
    assert out["captures"] == 4 and out["exported"] == 3 and out["failed"] == 1
    bad = [r for r in out["results"] if r["capture_id"] == "bad"][0]
    assert bad["stage"] == "landmark_detector" and "face" in bad["reason"]
    assert (tmp_path / "store" / "c0" / "capture.json").is_file() and (tmp_path / "store" / "c0" / "c1.jpg").is_file()
    assert (tmp_path / "out" / "c1" / "avatar.json").is_file()
    # the catalogue survives the station: status/trace read the store directly
    st = json.loads(cli("status", "--store", tmp_path / "store", "--json").stdout)
    assert len(st["captures"]) == 4
    tr = json.loads(cli("trace", "c2", "--store", tmp_path / "store", "--json").stdout)
    assert tr["state"] == "exported" and len(tr["stages"]) >= 7
    # the recorder node (a consumer on the work path) recorded every message, frames included
    from avatarbooth.runtime.mcaprec import read_recording

    recorded = [e["schema"] for _, e, _ in read_recording(mcap)]
    assert recorded.count("StereoPair") == 4 and recorded.count("AvatarReady") == 3 and recorded.count("StageError") == 1


@pytest.mark.slow
def test_record_then_replay_replacing_a_node(station, tmp_path):
    from avatarbooth.messages import decode
    from avatarbooth.runtime.mcaprec import read_recording

    st = station
    mcap = tmp_path / "messages.mcap"
    recorder = subprocess.Popen([PY, "-m", "avatarbooth.runtime.commands", "record", "-o", str(mcap), "--run", str(st.run_dir),
                                 "--json", "--duration", "20"], env=env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    time.sleep(1.0)   # the SUB must be connected before the messages flow (a tap, not a work edge)
    ids = submit(st.client, st.rec, 2)
    rows = st.client.wait_terminal(ids, 30)
    assert {r["state"] for r in rows} == {"exported"}, rows
    time.sleep(0.3)
    recorder.send_signal(signal.SIGINT)
    out = json.loads(recorder.communicate(timeout=20)[0])
    assert out["messages"] >= 2 * 8
    assert out["unrecorded"] == 0        # compared with what the bus stored meanwhile
    msgs = [m for m in read_recording(mcap) if m[1]["capture_id"] in ids]
    schemas = {e["schema"] for _, e, _ in msgs}
    assert {"Trigger", "StereoPair", "DepthFrame", "FaceLandmarks", "AvatarReady", "CaptureStatus"} <= schemas
    pair = [f for _, e, f in msgs if e["schema"] == "StereoPair"][0]
    assert decode(pair)[1].c1_jpeg == b"\xff\xd8fake-jpeg-c1"          # frames included

    # replay into a fresh graph without the landmark detector: its recorded outputs stand in for it
    tmp2 = tmp_path / "again"
    tmp2.mkdir()
    ex_log = tmp2 / "ex.log"
    graph = fake_graph(tmp2, export_log=ex_log)
    p = cli("replay", mcap, "--launch", graph, "--replace", "landmark_detector", "depth_grabber", "--json", timeout=90)
    out = json.loads(p.stdout)
    assert out["injected"] >= 4 and set(ids) <= set(out["captures"])
    assert set(ids) <= set(lines(ex_log))


def test_bench_transport_reports_figures():
    out = json.loads(cli("bench-transport", "--json", "--size-mb", "0.5", "--count", "3", "--small", "50", timeout=60).stdout)
    assert out["small_messages"] == 50 and out["hop_ms_p50"] > 0 and out["e2e_ms_p50"] >= out["hop_ms_p50"]


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_tcp_endpoints_with_curve_admit_only_allowed_keys(tmp_path):
    import zmq

    from avatarbooth.runtime import protocol as P

    keys = tmp_path / "keys"
    P.make_keys(keys)
    graph = fake_graph(tmp_path)
    doc = yaml.safe_load(graph.read_text())
    doc["station"]["curve"] = {"keys": str(keys)}
    doc["endpoints"] = {k: f"tcp://127.0.0.1:{free_port()}" for k in P.ENDPOINT_NAMES}
    graph.write_text(yaml.safe_dump(doc))
    rec = make_recording(tmp_path / "r", capture_id="r")
    st = StationProc(graph, short_run_dir(tmp_path))
    try:
        row = st.client.wait_terminal(submit(st.client, rec), 30)[0]
        assert row["state"] == "exported"
        # a client without the allowed key gets nothing from the coordinator
        sock = zmq.Context.instance().socket(zmq.REQ)
        sock.setsockopt(zmq.LINGER, 0)
        intruder = zmq.curve_keypair()
        sock.setsockopt(zmq.CURVE_SERVERKEY, (keys / "server.key").read_text().split('public-key = "')[1].split('"')[0].encode())
        sock.setsockopt(zmq.CURVE_PUBLICKEY, intruder[0])
        sock.setsockopt(zmq.CURVE_SECRETKEY, intruder[1])
        sock.connect(doc["endpoints"]["coordinator"])
        sock.send(json.dumps({"cmd": "ping"}).encode())
        assert sock.poll(1500) == 0
        sock.close(0)
    finally:
        st.stop()
    bad = yaml.safe_load(graph.read_text())
    bad["station"].pop("curve")
    bad["endpoints"] = {"work": "tcp://10.1.2.3:5555"}
    graph.write_text(yaml.safe_dump(bad))
    p = cli("launch", graph, check=False)
    assert p.returncode == 1 and b"CURVE" in p.stderr


def test_echo_taps_topics_and_structured_logs(station):
    run = str(station.run_dir)
    procs = [subprocess.Popen([PY, "-m", "avatarbooth.runtime.commands", "echo", topic, "--count", "1", "--timeout", "20", "--json", "--run", run],
                              env=env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE) for topic in ("Log", "StereoPair")]
    time.sleep(1.5)   # a tap: it sees what flows after it connected
    ids = []
    t_end = time.time() + 20
    while time.time() < t_end and any(p.poll() is None for p in procs):   # a tap slow to start on a loaded host
        ids += submit(station.client, station.rec)                        # sees the next capture
        station.client.wait_terminal(ids[-1:], 30)
    log, pair = (json.loads(p.communicate(timeout=25)[0].decode().strip().splitlines()[0]) for p in procs)
    assert log["topic"] == "Log" and log["message"]["node"] and log["message"]["message"]
    assert pair["topic"] == "StereoPair" and pair["capture_id"] in ids and pair["message"]["c1_jpeg"] == {"bytes": len(b"\xff\xd8fake-jpeg-c1")}


def test_crashed_node_is_restarted_by_policy_and_the_station_recovers(station):
    procs = {p["name"]: p for p in station.client.processes()}
    old = procs["face_fitter"]
    os.kill(old["pid"], signal.SIGKILL)
    t_end = time.time() + 30
    new = old
    while time.time() < t_end:
        new = {p["name"]: p for p in station.client.processes()}["face_fitter"]
        if new["pid"] != old["pid"] and new["state"] == "ready":
            break
        time.sleep(0.1)
    assert new["pid"] != old["pid"] and new["state"] == "ready" and new["restarts"] == old["restarts"] + 1
    assert alive(new["pid"])
    rows = station.client.wait_terminal(submit(station.client, station.rec), 30)
    assert rows[0]["state"] == "exported"


def test_setup_failure_stops_the_launch_naming_the_problem(tmp_path):
    doc = {"station": {"name": "bad", "run_dir": str(short_run_dir(tmp_path)), "out": str(tmp_path / "o"), "store": str(tmp_path / "s")},
           "nodes": [{"name": "broken", "module": "tests.runtime_test_nodes:FailingSetup"}]}
    (tmp_path / "bad.yaml").write_text(yaml.safe_dump(doc))
    p = cli("launch", tmp_path / "bad.yaml", check=False, timeout=60)
    assert p.returncode == 1
    assert b"broken[0]" in p.stderr and b"camera c2 (serial 123) not found" in p.stderr
    p = cli("launch", tmp_path / "nope.yaml", check=False)
    assert p.returncode == 1 and b"no such launch file" in p.stderr
    doc["nodes"][0] = {"name": "dslr_trigger", "impl": "polaroid"}
    (tmp_path / "bad.yaml").write_text(yaml.safe_dump(doc))
    p = cli("launch", tmp_path / "bad.yaml", check=False)
    assert p.returncode == 1 and b"player" in p.stderr and b"ptp" in p.stderr


def test_bus_killed_is_restarted_and_nodes_register_again(station):
    procs = {p["name"]: p for p in station.client.processes()}
    n_workers = len(station.client.request("ctl", {"cmd": "workers"})["workers"])
    os.kill(procs["bus"]["pid"], signal.SIGKILL)
    t_end = time.time() + 30
    workers = []
    while time.time() < t_end:
        try:
            workers = station.client.request("ctl", {"cmd": "workers"}, timeout_s=1)["workers"]
        except TimeoutError:
            workers = []
        if len(workers) == n_workers:
            break
        time.sleep(0.2)
    assert len(workers) == n_workers, workers
    new = {p["name"]: p for p in station.client.processes()}["bus"]
    assert new["pid"] != procs["bus"]["pid"] and new["restarts"] == procs["bus"]["restarts"] + 1
    rows = station.client.wait_terminal(submit(station.client, station.rec), 30)
    assert rows[0]["state"] == "exported"


def test_capture_request_published_on_the_bus_is_taken_by_the_coordinator(station):
    from avatarbooth.messages import CaptureRequest, encode, make_envelope
    from avatarbooth.runtime.bus_commands import inject

    msg = CaptureRequest(subject="Console User", recording=str(station.rec), capture_id="from-console")
    inject(station.client.endpoints, iter([(0.0, {}, encode(msg, make_envelope(msg, "", producer="console")))]))
    t_end = time.time() + 10
    rows = []
    while time.time() < t_end and not rows:
        rows = station.client.request("coordinator", {"cmd": "status", "subject": "Console User"})["captures"]
        time.sleep(0.1)
    assert rows and rows[0]["capture_id"] == "from-console"
    assert station.client.wait_terminal(["from-console"], 30)[0]["state"] == "exported"


@pytest.mark.slow
def test_hung_process_is_health_killed_redelivered_then_failed_as_poison(tmp_path):
    graph = fake_graph(tmp_path, bus={"max_attempts": 2})
    doc = yaml.safe_load(graph.read_text())
    lm = [n for n in doc["nodes"] if n["name"] == "landmark_detector"][0]
    lm.update(restart="on-failure", timeout_s=1.0)
    graph.write_text(yaml.safe_dump(doc))
    hang = make_recording(tmp_path / "hang", capture_id="hang", c1=b"HANG")
    good = make_recording(tmp_path / "good", capture_id="good")
    st = StationProc(graph, short_run_dir(tmp_path))
    try:
        ids = submit(st.client, hang) + submit(st.client, good)
        rows = {r["capture_id"]: r for r in st.client.wait_terminal(ids, 40)}
        assert rows["hang"]["state"] == "failed" and rows["hang"]["stage"] == "landmark_detector"
        assert "stopped 2 times" in rows["hang"]["reason"]
        assert rows["good"]["state"] == "exported"
        lm_proc = [p for p in st.client.processes() if p["name"] == "landmark_detector"][0]
        assert lm_proc["restarts"] >= 2
    finally:
        st.stop()


def test_replaying_into_the_station_that_recorded_it_runs_the_stages_again(station):
    """`avatarbooth bus replay` into a running station: each replay is a new run, not a duplicate the bus drops."""
    from avatarbooth.messages import encode, make_envelope
    from avatarbooth.nodes.depth_grabber import depth_frame_from_folder
    from avatarbooth.nodes.dslr_trigger import stereo_pair_from_folder
    from avatarbooth.runtime.bus_commands import inject

    recorded = []
    for msg in (stereo_pair_from_folder(station.rec), depth_frame_from_folder(station.rec)):
        env = make_envelope(msg, "replayed", producer=msg.schema, run_id="replayed.1.abc")
        recorded.append((0.0, {}, [bytes(f) for f in encode(msg, env)]))
    for n in (1, 2):   # the same recorded messages twice
        assert inject(station.client.endpoints, iter(recorded)) == 2
        t_end = time.time() + 20
        while lines(station.ex_log).count("replayed") < n and time.time() < t_end:
            time.sleep(0.1)
        assert lines(station.ex_log).count("replayed") == n


def test_heartbeats_of_every_replica_are_published_as_typed_messages(station):
    from avatarbooth.messages import Heartbeat, decode

    sock = station.client.subscribe(["Heartbeat"])
    seen = {}
    try:
        t_end = time.time() + 15
        names = {p["name"] for p in station.client.processes()} - {"bus"}
        while set(seen) != names and time.time() < t_end:
            if sock.poll(200):
                env, msg = decode(sock.recv_multipart()[1:])
                assert isinstance(msg, Heartbeat)
                seen[msg.node] = msg
    finally:
        sock.close(0)
    assert set(seen) == names
    assert all(h.pid > 0 and h.state in ("ready", "busy") for h in seen.values())


def test_forget_during_processing_leaves_no_avatar_or_raw_capture(tmp_path):
    """A visitor forgotten while their capture is still in the pipeline: what the stages write after
    the forget (the exporter's avatar) is removed too."""
    rec = make_recording(tmp_path / "recs" / "r", capture_id="r", subject="Visitor")
    ex_log = tmp_path / "ex.log"
    st = StationProc(fake_graph(tmp_path, landmark_sleep=1.5, export_log=ex_log), short_run_dir(tmp_path))
    try:
        [cid] = submit(st.client, rec)
        t_end = time.time() + 20
        while not (tmp_path / "store" / cid / "c1.jpg").exists() and time.time() < t_end:
            time.sleep(0.05)
        rep = st.client.request("coordinator", {"cmd": "forget", "subject": "Visitor"})
        assert rep["captures"] == [cid]
        # the bus drops the forgotten capture's queued work; a stage already running may still
        # finish (the exporter then writes an avatar the coordinator must erase): wait until the
        # exporter ran or the pipeline would long have ended (landmarks take 1.5 s here)
        t_end = time.time() + 8
        while cid not in lines(ex_log) and time.time() < t_end:
            time.sleep(0.05)
        t_end = time.time() + 10
        while ((tmp_path / "out" / cid).exists() or (tmp_path / "store" / cid).exists()) and time.time() < t_end:
            time.sleep(0.05)
        assert not (tmp_path / "out" / cid).exists() and not (tmp_path / "store" / cid).exists()
        assert st.client.request("coordinator", {"cmd": "status", "subject": "Visitor"})["captures"] == []
    finally:
        st.stop()


def test_a_restarted_coordinator_follows_the_captures_in_flight_to_their_end(tmp_path):
    """SIGKILL of the coordinator mid-capture: the launcher restarts it, it takes the capture up again
    from the catalogue, and the capture still ends exported (not failed as if the station had stopped)."""
    rec = make_recording(tmp_path / "recs" / "r", capture_id="r")
    st = StationProc(fake_graph(tmp_path, landmark_sleep=2.0), short_run_dir(tmp_path))
    try:
        [cid] = submit(st.client, rec)
        t_end = time.time() + 20
        while st.client.request("coordinator", {"cmd": "status", "capture_id": cid})["captures"][0]["state"] != "captured":
            assert time.time() < t_end, "the capture was never captured"
            time.sleep(0.05)
        old = {p["name"]: p for p in st.client.processes()}["coordinator"]
        os.kill(old["pid"], signal.SIGKILL)        # while the landmark stage still works on the capture
        t_end = time.time() + 30
        new = old
        while time.time() < t_end and not (new["pid"] != old["pid"] and new["state"] == "ready"):
            new = {p["name"]: p for p in st.client.processes()}["coordinator"]
            time.sleep(0.1)
        assert new["pid"] != old["pid"] and new["state"] == "ready"
        row = st.client.wait_terminal([cid], 30)[0]
        assert row["state"] == "exported", row
    finally:
        st.stop()
