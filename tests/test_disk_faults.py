"""Disk faults on a real size-limited filesystem: the station's output folder (avatars and the bus
journal) is a 6 MB tmpfs mounted for the test (``mount -t tmpfs -o size=6m``, as root), filled
up, then made read-only by a read-only bind mount over it (``mount --bind -o ro``; Linux refuses
``remount,ro`` while the bus holds its journal segment open for writing, so that open file keeps
writing, while every file opened by path — avatars, new journal segments — gets EROFS) — not a
fault-injecting writer.

The station (real bus with its journal, coordinator, players, launcher; test-only stages) must
say which folder is full or read-only, refuse new CaptureRequests with that reason, hold the
captures in flight (the journal answers BUSY, nothing is acknowledged that is not on disk),
leave no torn journal record, no half-written avatar or temporary file, an intact catalogue, and
carry on by itself once space returns. Node logs rotate by size.
"""
from __future__ import annotations

import os
import sqlite3
import subprocess
import time
from pathlib import Path

import pytest
import yaml

from avatarbooth.runtime import journal as J
from tests.runtime_helpers import StationProc, fake_graph, make_recording, short_run_dir

pytestmark = pytest.mark.timeout(180)


@pytest.fixture
def small_out(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    if os.geteuid() != 0:
        pytest.skip("mounting a size-limited tmpfs needs root")
    p = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=6m", "tmpfs", str(out)], capture_output=True, text=True)
    if p.returncode != 0:
        pytest.skip(f"this machine does not allow a tmpfs mount: {p.stderr.strip()}")
    try:
        yield out
    finally:
        for _ in range(2):      # the read-only bind (if a failed test left it) and the tmpfs
            subprocess.run(["umount", "-l", str(out)], capture_output=True)


def fill(folder: Path) -> Path:
    """Write a filler file until the filesystem is full."""
    filler = folder / "filler.bin"
    chunk = b"\0" * (64 << 10)
    with open(filler, "wb") as fh:
        try:
            while True:
                fh.write(chunk)
                fh.flush()
        except OSError:
            pass
    return filler


def capture(client, rec, cid):
    return client.request("coordinator", {"cmd": "capture", "recording": str(rec), "capture_id": cid}, timeout_s=20)


def states(client, ids):
    return {r["capture_id"]: r for r in client.request("coordinator", {"cmd": "status", "ids": ids}, timeout_s=20)["captures"]}


def wait_states(client, ids, want, timeout=40):
    t_end = time.time() + timeout
    rows = {}
    while time.time() < t_end:
        rows = states(client, ids)
        if len(rows) == len(ids) and all(r["state"] in want for r in rows.values()):
            return rows
        time.sleep(0.2)
    return rows


def test_full_then_read_only_output_folder_refuses_captures_keeps_the_rest_and_recovers(tmp_path, small_out):
    rec = make_recording(tmp_path / "recs" / "r", capture_id="r")
    graph = fake_graph(tmp_path, landmark_sleep=1.0, deadline=90)
    doc = yaml.safe_load(graph.read_text())
    doc["station"]["logs"] = {"max_mb": 0.0003, "keep": 2}
    doc["nodes"][0]["params"]["min_free_mb"] = 1
    graph.write_text(yaml.safe_dump(doc))
    run = short_run_dir(tmp_path)
    st = StationProc(graph, run)
    try:
        assert wait_states(st.client, [capture(st.client, rec, "before")["capture_id"]], ("exported",))["before"]["state"] == "exported"

        # out of space while two captures are in flight (the landmark stage holds them ~1 s each)
        ids = [capture(st.client, rec, f"inflight-{i}")["capture_id"] for i in range(2)]
        time.sleep(0.3)
        filler = fill(small_out)
        time.sleep(1.5)
        rep = capture(st.client, rec, "refused")
        assert "error" in rep and "full" in rep["error"] and str(small_out) in rep["error"], rep
        assert st.client.request("coordinator", {"cmd": "ping"})["disk"].startswith(f"the output folder {small_out} is full")
        time.sleep(2.0)
        held = states(st.client, ids)
        assert all(r["state"] not in ("exported", "failed") for r in held.values()), held   # held, not lost, not failed
        journal = st.client.request("ctl", {"cmd": "stats"})["journal"]
        assert "full" in journal["error"] or "No space" in journal["error"], journal
        assert str(small_out) in journal["error"]
        filler.unlink()                                   # space returns: the station carries on by itself
        rows = wait_states(st.client, ids, ("exported",))
        assert [r["state"] for r in rows.values()] == ["exported", "exported"], rows
        t_end = time.time() + 5
        while "error" in capture(st.client, rec, "after-space") and time.time() < t_end:
            time.sleep(0.5)
        assert wait_states(st.client, ["after-space"], ("exported",))["after-space"]["state"] == "exported"

        # read-only output folder
        assert subprocess.run(["mount", "--bind", "-o", "ro", str(small_out), str(small_out)]).returncode == 0
        time.sleep(1.2)
        rep = capture(st.client, rec, "refused-ro")
        assert "error" in rep and "read-only" in rep["error"] and str(small_out) in rep["error"], rep
        assert subprocess.run(["umount", str(small_out)]).returncode == 0      # the read-only layer goes
        t_end = time.time() + 5
        while "error" in capture(st.client, rec, "after-rw") and time.time() < t_end:
            time.sleep(0.5)
        assert wait_states(st.client, ["after-rw"], ("exported",))["after-rw"]["state"] == "exported"
        assert st.client.request("ctl", {"cmd": "stats"})["journal"]["error"] == ""
    finally:
        st.stop()

    # nothing half-written: no temporary files, every avatar whole, the journal and catalogue intact
    assert not [p for p in small_out.rglob("*") if ".tmp" in p.name]
    for cid in ("before", "inflight-0", "inflight-1", "after-space", "after-rw"):
        assert (small_out / cid / "avatar.json").read_text().startswith("{")
    assert not (small_out / "refused").exists() and not (small_out / "refused-ro").exists()
    jdir = small_out / ".bus-journal"
    j = J.Journal(jdir)
    records = list(j.replay())
    j.close()
    assert records is not None and j.stats["truncated_bytes"] == 0
    db = sqlite3.connect(tmp_path / "store" / "catalogue.sqlite")
    assert db.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    assert {r[0] for r in db.execute("SELECT capture_id FROM captures")} == {"before", "inflight-0", "inflight-1", "after-space", "after-rw"}
    db.close()
    # the nodes' logs rotated by size (300 bytes here), the rotations bounded by `keep`
    logs = sorted(p.name for p in (run / "logs").iterdir())
    assert any(n.endswith(".log.1") for n in logs), logs
    assert not any(n.endswith(".log.3") for n in logs), logs
