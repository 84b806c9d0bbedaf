"""The bus in-process (a thread) with raw protocol clients: joins, fan-out, dedupe, redelivery,
poison items, backpressure. Fast and exact; the process-level behaviour is in test_runtime_integration."""
from __future__ import annotations

import json
import shutil
import tempfile
import threading
import time
import uuid

import numpy as np
import pytest
import zmq

from avatarbooth.messages import FaceShape, FaceTexture, StereoPair, decode, encode, make_envelope
from avatarbooth.runtime import protocol as P
from avatarbooth.runtime.bus import Bus

pytestmark = pytest.mark.timeout(60)


@pytest.fixture
def bus_factory():
    made = []

    def make(**kw):
        run = tempfile.mkdtemp(prefix="abbus-", dir="/tmp")
        eps = P.ipc_endpoints(run)
        box = {}
        stop = threading.Event()

        def serve():
            bus = Bus(eps, heartbeat_s=kw.pop("heartbeat_s", 0.2), **kw)
            box["bus"] = bus
            try:
                bus.serve(stop)
            finally:
                bus.close()

        th = threading.Thread(target=serve, daemon=True)
        th.start()
        while "bus" not in box:
            time.sleep(0.01)
        made.append((stop, th, run))
        return eps, box["bus"]

    yield make
    for stop, th, run in made:
        stop.set()
        th.join(5)
        shutil.rmtree(run, ignore_errors=True)


class Client:
    def __init__(self, eps, name=None, inputs=(), join=True, pid=999_999_999, window=1, beat=True):
        self.sock = zmq.Context.instance().socket(zmq.DEALER)
        self.sock.setsockopt(zmq.LINGER, 0)
        self.key = f"{name or 'src'}.{uuid.uuid4().hex}".encode()
        self.sock.setsockopt(zmq.IDENTITY, self.key)
        self.sock.connect(eps["work"])
        self.n = 0
        if name:
            self.sock.send_multipart([P.HELLO, json.dumps({"node": name, "group": name, "inputs": list(inputs), "join": join,
                                                           "pid": pid, "window": window}).encode()])
            assert self.recv()[0] == P.WELCOME
            if beat:
                threading.Thread(target=self._beat, args=(eps["hb"],), daemon=True).start()

    def _beat(self, endpoint):
        hb = zmq.Context.instance().socket(zmq.DEALER)
        hb.setsockopt(zmq.LINGER, 0)
        hb.connect(endpoint)
        while not self.sock.closed:
            hb.send_multipart([P.HB, self.key, b"{}"])
            if hb.poll(100):
                hb.recv_multipart()
            time.sleep(0.05)
        hb.close(0)

    def recv(self, timeout=3.0):
        assert self.sock.poll(int(timeout * 1000)), "nothing from the bus"
        return self.sock.recv_multipart()

    def put(self, msg, cid, work_id=b"", k=None, run_id=""):
        self.n += 1
        seq = f"{k if k is not None else 'x'}:{self.n}".encode()
        self.sock.send_multipart([P.PUT, seq, work_id, *encode(msg, make_envelope(msg, cid, run_id=run_id))])
        rep = self.recv()
        assert rep[1] == seq
        return rep[0]

    def work(self, timeout=3.0):
        fr = self.recv(timeout)
        assert fr[0] == P.WORK, fr[0]
        counts = json.loads(fr[2])["parts"]
        msgs, pos = [], 3
        for c in counts:
            msgs.append(decode(fr[pos:pos + c]))
            pos += c
        return fr[1], msgs, json.loads(fr[2])

    def nothing(self, timeout=0.4):
        return not self.sock.poll(int(timeout * 1000))

    def done(self, wid):
        self.sock.send_multipart([P.DONE, wid])


def shape():
    return FaceShape(weights={}, rotation=np.eye(3), translation=np.zeros(3), ipd_mm=60.0)


def test_join_delivers_one_bundle_in_input_order_and_ignores_duplicates(bus_factory):
    eps, bus = bus_factory()
    exp = Client(eps, "exporter", ["FaceShape", "FaceTexture"])
    src = Client(eps)
    assert src.put(FaceTexture(png=b"png"), "c1") == P.ACK
    assert exp.nothing()
    assert src.put(shape(), "c1") == P.ACK
    wid, msgs, _ = exp.work()
    assert [e.schema for e, _ in msgs] == ["FaceShape", "FaceTexture"] and msgs[1][1].png == b"png"
    exp.done(wid)
    assert src.put(shape(), "c1") == P.ACK          # a duplicate input of a finished join
    assert exp.nothing()


def test_work_header_says_when_the_join_was_complete_and_when_it_was_sent(bus_factory):
    eps, bus = bus_factory()
    exp = Client(eps, "exporter", ["FaceShape", "FaceTexture"])
    src = Client(eps)
    t0 = time.time()
    assert src.put(FaceTexture(png=b"png"), "c1") == P.ACK
    time.sleep(0.05)
    t1 = time.time()
    assert src.put(shape(), "c1") == P.ACK
    wid, msgs, header = exp.work()
    parts, ready_at, sent_at = P.parse_work_header(json.dumps(header).encode(), sum(header["parts"]))
    assert parts == header["parts"]
    assert t1 <= ready_at <= sent_at <= time.time()     # ready when the second input came, not the first
    assert msgs[1][0].created_at >= t0
    exp.done(wid)
    assert P.parse_work_header(b'{"parts": [2]}', 2) == ([2], 0.0, 0.0)   # an older bus: no times


def test_fan_out_to_every_consuming_group_and_one_replica_each(bus_factory):
    eps, bus = bus_factory()
    a1, a2 = Client(eps, "face", ["FaceShape"]), Client(eps, "face", ["FaceShape"])
    b = Client(eps, "rec", ["*"], join=False)
    src = Client(eps)
    for i in range(4):
        assert src.put(shape(), f"c{i}") == P.ACK
    got_b = []
    for _ in range(4):
        wid, msgs, _ = b.work()
        got_b.append(msgs[0][0].capture_id)
        b.done(wid)
    taken = []
    for worker in (a1, a2):
        wid, msgs, _ = worker.work()
        taken.append(msgs[0][0].capture_id)
        worker.done(wid)
    for worker in (a1, a2):
        wid, msgs, _ = worker.work()
        taken.append(msgs[0][0].capture_id)
        worker.done(wid)
    assert sorted(got_b) == sorted(taken) == ["c0", "c1", "c2", "c3"]


def test_outputs_of_a_work_item_are_deduplicated(bus_factory):
    eps, bus = bus_factory()
    sink = Client(eps, "sink", ["FaceTexture"])
    w = Client(eps, "tex", [])
    assert w.put(FaceTexture(png=b"a"), "c1", work_id=b"item-1", k=0) == P.ACK
    assert w.put(FaceTexture(png=b"a"), "c1", work_id=b"item-1", k=0) == P.ACK    # redelivered item, same output
    wid, msgs, _ = sink.work()
    sink.done(wid)
    assert sink.nothing()


def test_unacked_work_is_redelivered_when_a_replica_leaves_or_stops_beating(bus_factory):
    eps, bus = bus_factory(heartbeat_s=0.1)
    w1 = Client(eps, "slow", ["FaceShape"], beat=False)
    src = Client(eps)
    src.put(shape(), "c1")
    wid, msgs, hdr = w1.work()
    assert hdr["attempt"] == 0
    w2 = Client(eps, "slow", ["FaceShape"])          # idle replica; w1 never sends a heartbeat
    wid2, msgs2, hdr2 = w2.work(timeout=3.0)           # ... so after 3 intervals its item moves here
    assert wid2 == wid and msgs2[0][0].capture_id == "c1" and hdr2["attempt"] == 1
    assert bus.groups["slow"].redelivered == 1


def test_free_brings_the_next_item_and_a_freed_item_is_still_redelivered(bus_factory):
    eps, bus = bus_factory(heartbeat_s=0.1)
    w1 = Client(eps, "fit", ["FaceShape"])             # window 1
    src = Client(eps)
    src.put(shape(), "c1")
    src.put(shape(), "c2")
    wid1, msgs, _ = w1.work()
    assert msgs[0][0].capture_id == "c1" and w1.nothing(0.3)     # one at a time
    w1.sock.send_multipart([P.FREE, wid1])              # processed, its outputs not yet ACKed
    wid2, msgs, _ = w1.work()
    assert msgs[0][0].capture_id == "c2"
    w1.sock.close(0)                                    # dies before DONE of either
    w2 = Client(eps, "fit", ["FaceShape"])
    got = []
    for _ in range(2):                                  # both come again, the freed one too
        wid, msgs, hdr = w2.work(timeout=3.0)
        got.append(msgs[0][0].capture_id)
        assert hdr["attempt"] == 1
        w2.done(wid)
    assert sorted(got) == ["c1", "c2"] and w2.nothing(0.3)
    assert bus.groups["fit"].redelivered == 2


def test_an_item_that_kills_every_replica_fails_its_capture(bus_factory):
    # groups declared up front, as the launcher does from the launch file
    eps, bus = bus_factory(max_attempts=2, groups=[{"name": "fragile", "inputs": ["FaceShape"]}])
    errors = Client(eps, "coordinator", ["StageError"], join=False)
    src = Client(eps)
    src.put(shape(), "poison", run_id="poison.1")
    for _ in range(2):
        w = Client(eps, "fragile", ["FaceShape"], beat=False)
        w.work()
        w.sock.send_multipart([P.BYE])               # its pid does not exist: a real death
        w.sock.close(0)
    wid, msgs, _ = errors.work()
    env, err = msgs[0]
    assert env.capture_id == "poison" and env.run_id == "poison.1" and err.stage == "fragile" and "stopped 2 times" in err.reason


def test_join_deadline_emits_stage_error_naming_the_missing_input(bus_factory):
    eps, bus = bus_factory(join_deadline_s=0.3)
    Client(eps, "exporter", ["FaceShape", "FaceTexture"])
    errors = Client(eps, "coordinator", ["StageError"], join=False)
    Client(eps).put(shape(), "late")
    wid, msgs, _ = errors.work(timeout=3)
    err = msgs[0][1]
    assert err.kind == "deadline" and err.stage == "exporter" and "FaceTexture" in err.reason
    errors.done(wid)
    time.sleep(0.2)
    assert bus.bytes == 0                              # the join's parts and the error were released


def test_backpressure_busy_beyond_the_byte_budget_then_ack_after_drain(bus_factory):
    eps, bus = bus_factory(queue_bytes=3_100_000)
    sink = Client(eps, "sink", ["StereoPair"])
    src = Client(eps)
    big = StereoPair(c1_jpeg=bytes(1_000_000), c2_jpeg=b"", calibration={})
    replies = [src.put(big, f"c{i}") for i in range(4)]
    assert replies == [P.ACK, P.ACK, P.ACK, P.BUSY]
    assert bus.bytes <= 3_100_000
    wid, _, _ = sink.work()
    sink.done(wid)
    time.sleep(0.2)
    assert src.put(big, "c3") == P.ACK
    assert bus.busy_replies == 1
