"""The bus journal: record format (torn tails, corruption), replay into a new bus (redelivery with
the same work id, output dedupe across the restart), compaction once a capture run is terminal,
and a real bus process SIGKILLed mid-run with a station that still exports every capture once."""
from __future__ import annotations

import os
import random
import shutil
import signal
import tempfile
import threading
import time

import numpy as np
import pytest

from avatarbooth.messages import CaptureStatus, StereoPair
from avatarbooth.runtime import journal as J
from avatarbooth.runtime import protocol as P
from avatarbooth.runtime.bus import Bus
from tests.runtime_helpers import StationProc, fake_graph, make_recording, short_run_dir
from tests.test_runtime_bus import Client, shape

pytestmark = pytest.mark.timeout(120)


def write_records(folder, n=12, seed=0):
    rng = np.random.default_rng(seed)
    j = J.Journal(folder)
    list(j.replay())
    written = []
    for i in range(n):
        frames = [rng.integers(0, 255, int(rng.integers(0, 5000)), dtype=np.uint8).tobytes() for _ in range(int(rng.integers(1, 4)))]
        j.append(J.MESSAGE, {"i": i + 1, "r": f"run{i % 3}", "k": f"k{i}"}, frames)
        written.append(frames)
    j.sync()
    j.close()
    return j.path(j.active), written


def replayed(folder):
    j = J.Journal(folder)
    out = [(r.meta["i"], [bytes(f) for f in r.frames]) for r in j.replay() if r.kind == J.MESSAGE]
    j.close()
    return out


def test_records_round_trip_and_a_torn_tail_is_cut_at_a_record_boundary_never_misread(tmp_path):
    seg, written = write_records(tmp_path / "j")
    full = seg.read_bytes()
    assert replayed(tmp_path / "j") == [(i + 1, w) for i, w in enumerate(written)]
    # record boundaries, from the file itself
    bounds = [0] + [off + n for off, _, _, _, n in J.parse_records(full)]
    assert bounds[-1] == len(full)
    rng = random.Random(3)
    for cut in sorted(rng.sample(range(1, len(full)), 25)) + [bounds[5] + 1, bounds[5] + J.HEADER.size + 2]:
        d = tmp_path / f"cut{cut}"
        d.mkdir()
        (d / seg.name).write_bytes(full[:cut])        # a crash mid-write of the record holding byte `cut`
        whole = max(i for i, b in enumerate(bounds) if b <= cut)
        assert replayed(d) == [(i + 1, w) for i, w in enumerate(written[:whole])]
        assert (d / seg.name).stat().st_size == bounds[whole]      # the torn tail is truncated
    # a flipped byte inside the last record fails its CRC: that record is dropped, none mis-read
    d = tmp_path / "flip"
    d.mkdir()
    bad = bytearray(full)
    bad[bounds[-2] + (bounds[-1] - bounds[-2]) // 2] ^= 0x40
    (d / seg.name).write_bytes(bytes(bad))
    assert replayed(d) == [(i + 1, w) for i, w in enumerate(written[:-1])]
    # a record of a future format version is not read as this one
    d = tmp_path / "version"
    d.mkdir()
    bad = bytearray(full)
    bad[bounds[3] + 2] = J.VERSION + 1
    (d / seg.name).write_bytes(bytes(bad))
    assert [i for i, _ in replayed(d)] == [1, 2, 3]


class BusThread:
    """A bus with a journal in a thread of this process (the fast, exact tests)."""

    def __init__(self, journal_dir, groups, **kw):
        self.run = tempfile.mkdtemp(prefix="abjn-", dir="/tmp")
        self.eps = P.ipc_endpoints(self.run)
        self.stop = threading.Event()
        box = {}

        def serve():
            bus = Bus(self.eps, heartbeat_s=0.2, groups=groups, journal={"dir": str(journal_dir), **kw})
            box["bus"] = bus
            try:
                bus.serve(self.stop)
            finally:
                bus.close()

        self.th = threading.Thread(target=serve, daemon=True)
        self.th.start()
        t_end = time.time() + 10
        while "bus" not in box and time.time() < t_end:
            time.sleep(0.01)
        self.bus = box["bus"]

    def close(self):
        self.stop.set()
        self.th.join(5)
        shutil.rmtree(self.run, ignore_errors=True)


GROUPS = [{"name": "lm", "inputs": ["StereoPair"]}, {"name": "ex", "inputs": ["FaceShape"]}]


def pair():
    return StereoPair(c1_jpeg=b"\xff\xd8" + bytes(range(256)) * 40, c2_jpeg=b"\xff\xd8c2", calibration={})


def test_records_carry_zlibs_crc32_computed_by_isa_l(tmp_path):
    """The checksum is zlib's CRC-32 (the record format is unchanged) computed with ISA-L's, which
    the bus's journal uses (a missing isal package is this test's failure)."""
    import zlib

    assert J.crc32.__module__ == "isal.isal_zlib"
    path, written = write_records(tmp_path, n=4, seed=3)
    data = path.read_bytes()
    pos = 0
    for frames in written:
        nparts = J.HEADER.unpack_from(data, pos)[3]
        lengths = np.frombuffer(data, "<u4", nparts, pos + J.HEADER.size)
        stop = pos + J.HEADER.size + 4 * nparts + int(lengths.sum())
        assert J.CRC.unpack_from(data, stop)[0] == zlib.crc32(data[pos:stop])
        assert [bytes(data[stop - sum(lengths[1:]):stop])] == [b"".join(frames)]
        pos = stop + J.CRC.size
    assert pos == len(data)


def test_a_restarted_bus_redelivers_the_same_item_and_still_deduplicates_its_outputs(tmp_path):
    jdir = tmp_path / "journal"
    b1 = BusThread(jdir, GROUPS)
    src, lm = Client(b1.eps), Client(b1.eps, "lm", ["StereoPair"])
    assert src.put(pair(), "cap", run_id="cap.1.x") == P.ACK
    wid, msgs, _ = lm.work()
    assert lm.put(shape(), "cap", work_id=wid, k=0, run_id="cap.1.x") == P.ACK   # output acked, DONE never sent
    b1.close()                                                               # the bus dies

    b2 = BusThread(jdir, GROUPS)
    lm2, ex = Client(b2.eps, "lm", ["StereoPair"]), Client(b2.eps, "ex", ["FaceShape"])
    wid2, msgs2, header = lm2.work()
    assert wid2 == wid and bytes(msgs2[0][1].c1_jpeg) == bytes(msgs[0][1].c1_jpeg)   # the same item, photo intact
    assert lm2.put(shape(), "cap", work_id=wid2, k=0, run_id="cap.1.x") == P.ACK   # its output again: deduplicated
    lm2.done(wid2)
    ewid, emsgs, _ = ex.work()
    assert emsgs[0][0].capture_id == "cap" and emsgs[0][0].run_id == "cap.1.x"
    assert ex.nothing(0.6)                                                   # produced once, not twice
    ex.done(ewid)
    time.sleep(0.3)
    runs = b2.bus.stats()["journal"]["runs_in_flight"]
    assert runs == 1
    # the capture ends: its records are dead, a third bus holds nothing of it
    assert Client(b2.eps).put(CaptureStatus(state="exported"), "cap", run_id="cap.1.x") == P.ACK
    time.sleep(0.3)
    assert b2.bus.runs == {}
    b2.close()
    b3 = BusThread(jdir, GROUPS)
    try:
        assert all(not g.queue and not g.pending for g in b3.bus.groups.values())
        assert b3.bus.runs == {}
    finally:
        b3.close()


def test_compaction_keeps_the_journal_bounded_by_what_is_in_flight(tmp_path):
    jdir = tmp_path / "journal"
    b = BusThread(jdir, GROUPS, segment_bytes=64 << 10, max_sealed=2)
    try:
        src, lm = Client(b.eps), Client(b.eps, "lm", ["StereoPair"], window=4)
        stuck = "stuck.1.x"
        assert src.put(pair(), "stuck", run_id=stuck) == P.ACK       # one capture that stays in flight
        lm.done(lm.work()[0])
        for i in range(60):                                           # 60 captures come and go (~11 kB each)
            run = f"c{i}.1.x"
            assert src.put(pair(), f"c{i}", run_id=run) == P.ACK
            lm.done(lm.work()[0])
            assert src.put(CaptureStatus(state="exported"), f"c{i}", run_id=run) == P.ACK
        time.sleep(0.5)
        info = b.bus.stats()["journal"]
        assert info["records"] >= 180
        assert info["segments"] <= 4 and info["disk_bytes"] < 5 * (64 << 10), info
        assert set(b.bus.runs) == {stuck}
    finally:
        b.close()
    j = J.Journal(jdir)
    runs = {r.meta.get("r") for r in j.replay() if r.kind == J.MESSAGE}
    j.close()
    assert stuck in runs                                              # copied forward, never dropped


def test_bus_sigkilled_mid_run_the_station_still_exports_every_capture_once(tmp_path):
    rec = make_recording(tmp_path / "recs" / "r", capture_id="r")
    ex_log = tmp_path / "ex.log"
    st = StationProc(fake_graph(tmp_path, landmark_sleep=0.3, export_log=ex_log), short_run_dir(tmp_path))
    try:
        ids = [st.client.request("coordinator", {"cmd": "capture", "recording": str(rec)}, timeout_s=20)["capture_id"]
               for _ in range(6)]
        t_end = time.time() + 20
        while st.client.request("ctl", {"cmd": "stats"})["journal"]["runs_in_flight"] < 3 and time.time() < t_end:
            time.sleep(0.05)
        bus = [p for p in st.client.processes() if p["name"] == "bus"][0]
        os.kill(bus["pid"], signal.SIGKILL)
        rows, t_end = [], time.time() + 60
        while time.time() < t_end:
            try:
                rows = st.client.wait_terminal(ids, 2)
            except TimeoutError:
                continue
            if len(rows) == 6 and all(r["state"] in ("exported", "failed") for r in rows):
                break
        assert [r["state"] for r in rows] == ["exported"] * 6, [(r["capture_id"], r["state"], r["reason"]) for r in rows]
        assert sorted(ex_log.read_text().split()) == sorted(ids)      # each exported once
        info = st.client.request("ctl", {"cmd": "stats"})["journal"]
        assert info["replayed"] > 0 and info["runs_in_flight"] == 0
    finally:
        st.stop()
