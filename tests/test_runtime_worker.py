"""A node's own runtime against a fake bus: garbage, truncated and wrong-version work items sent to
the node are each answered with a StageError naming the problem, and the node keeps serving."""
from __future__ import annotations

import json
import shutil
import tempfile
import threading
import time

import msgspec
import numpy as np
import pytest
import zmq

from avatarbooth.messages import FaceShape, decode, encode, make_envelope
from avatarbooth.runtime import Node
from avatarbooth.runtime import protocol as P
from avatarbooth.runtime.lifecycle import Lifecycle
from avatarbooth.runtime.worker import Runtime

pytestmark = pytest.mark.timeout(60)


class Echo(Node):
    name = "echo"
    inputs = ["FaceShape"]
    outputs = ["FaceShape"]

    def process(self, inputs, ctx):
        s = inputs["FaceShape"]
        return FaceShape(weights=s.weights, rotation=s.rotation, translation=s.translation, ipd_mm=s.ipd_mm + 1)


@pytest.fixture
def node_and_fake_bus():
    run = tempfile.mkdtemp(prefix="abwk-", dir="/tmp")
    eps = P.ipc_endpoints(run)
    ctx = zmq.Context.instance()
    work, hb = ctx.socket(zmq.ROUTER), ctx.socket(zmq.ROUTER)
    for s in (work, hb):
        s.setsockopt(zmq.LINGER, 0)
    work.bind(eps["work"])
    hb.bind(eps["hb"])
    life = Lifecycle()
    stop_hb = threading.Event()

    def answer_heartbeats():
        while not stop_hb.is_set():
            if hb.poll(50):
                f = hb.recv_multipart()
                hb.send_multipart([f[0], P.HB, b"ok"])

    def run_node():
        rt = Runtime(Echo({}), {"endpoints": eps, "heartbeat_s": 0.2}, life)
        try:
            rt.serve()
        finally:
            rt.close()

    threading.Thread(target=answer_heartbeats, daemon=True).start()
    th = threading.Thread(target=run_node, daemon=True)
    th.start()
    assert work.poll(5000)
    ident, cmd, info = work.recv_multipart()
    assert cmd == P.HELLO and json.loads(info)["inputs"] == ["FaceShape"]
    work.send_multipart([ident, P.WELCOME, b"{}"])
    yield work, ident
    life.stop.set()
    th.join(5)
    stop_hb.set()
    time.sleep(0.2)
    work.close(0)
    hb.close(0)
    shutil.rmtree(run, ignore_errors=True)


def send_work(work, ident, wid, frames):
    work.send_multipart([ident, P.WORK, wid, json.dumps({"parts": [len(frames)], "attempt": 0}).encode(), *frames])


def expect_output_then_done(work, ident, wid):
    assert work.poll(5000), "the node did not answer"
    f = work.recv_multipart()
    assert f[1] == P.PUT and f[3] == wid
    env, msg = decode(f[4:])
    assert work.poll(5000)        # processed, the output sent: the next item may come ...
    assert work.recv_multipart()[1:] == [P.FREE, wid]
    assert not work.poll(200)     # ... but it is not done before its output is ACKed
    work.send_multipart([ident, P.ACK, f[2]])
    assert work.poll(5000)
    done = work.recv_multipart()
    assert done[1:] == [P.DONE, wid]
    return env, msg


def test_bad_work_items_get_errors_and_the_node_keeps_serving(node_and_fake_bus):
    work, ident = node_and_fake_bus
    good_msg = FaceShape(weights={"a": 0.5}, rotation=np.eye(3), translation=np.zeros(3), ipd_mm=60.0)
    good = [bytes(f) for f in encode(good_msg, make_envelope(good_msg, "cap-1", run_id="cap-1.1"))]
    env_v9 = msgspec.msgpack.decode(good[0])
    env_v9["version"] = 9
    cases = [
        (b"w1", [b"\x00garbage", b"\xff\xfe"], "bad envelope"),
        (b"w2", good[:-1], "truncated"),
        (b"w3", [msgspec.msgpack.encode(env_v9), *good[1:]], "version mismatch"),
    ]
    for wid, frames, match in cases:
        send_work(work, ident, wid, frames)
        env, msg = expect_output_then_done(work, ident, wid)
        assert env.schema == "StageError" and msg.kind == "bad_message" and match in msg.reason, msg.reason
    send_work(work, ident, b"w4", good)
    env, msg = expect_output_then_done(work, ident, b"w4")
    assert env.schema == "FaceShape" and msg.ipd_mm == 61.0 and env.capture_id == "cap-1" and env.run_id == "cap-1.1"
    assert [t.stage for t in env.trace] == ["echo"]


@pytest.mark.parametrize("sig", ["SIGTERM", "SIGINT"])
def test_a_node_still_in_setup_exits_at_once_on_a_signal(tmp_path, sig):
    """Nothing to finish while setup() runs: a stop signal ends the process then, not after setup."""
    import os
    import signal
    import subprocess

    from tests.runtime_helpers import PY, env

    flag = tmp_path / "flag"
    spec = {"node": "tests.runtime_test_nodes:SlowSetup", "params": {"flag": str(flag)},
            "endpoints": P.ipc_endpoints(tmp_path), "parent_pid": os.getpid()}
    p = subprocess.Popen([PY, "-m", "avatarbooth.runtime.worker", json.dumps(spec)], env=env(),
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        t_end = time.time() + 30
        while not flag.exists() and time.time() < t_end and p.poll() is None:
            time.sleep(0.05)
        assert flag.exists(), "the node never reached setup()"
        p.send_signal(getattr(signal, sig))
        assert p.wait(timeout=5) == 128 + getattr(signal, sig)   # setup sleeps 60 s: only an early exit passes
    finally:
        if p.poll() is None:
            p.kill()
            p.wait(timeout=5)


def test_publish_while_stopping_gives_up_when_the_bus_does_not_answer(tmp_path):
    """A node asked to stop whose bus is gone does not resend for ever (every wait is bounded)."""
    eps = P.ipc_endpoints(tmp_path)
    silent = zmq.Context.instance().socket(zmq.ROUTER)    # takes the PUT, never ACKs it
    silent.setsockopt(zmq.LINGER, 0)
    silent.bind(eps["work"])
    life = Lifecycle()
    rt = Runtime(Echo({}), {"endpoints": eps, "heartbeat_s": 0.2, "ack_timeout_s": 0.3}, life)
    try:
        life.stop.set()
        msg = FaceShape(weights={}, rotation=np.eye(3), translation=np.zeros(3), ipd_mm=60.0)
        with pytest.raises(InterruptedError, match="did not acknowledge FaceShape"):
            rt.publish(msg, "cap-1")
        assert silent.poll(1000) and silent.recv_multipart()[1] == P.PUT
    finally:
        rt.close()
        silent.close(0)
