"""Capture store + SQLite catalogue: ids, updates, avatars, forget."""
from __future__ import annotations


import pytest

from avatarbooth.store import CaptureStore, StoreError


def test_catalogue_lifecycle_and_forget(tmp_path):
    store = CaptureStore(tmp_path / "store")
    out = tmp_path / "out"
    cid = store.new_capture_id("rec")
    assert cid == "rec"
    store.catalogue.add_capture(cid, "Ada", overrides={"gender": "female"}, store_dir=str(store.capture_dir(cid)))
    assert store.new_capture_id("rec") == "rec-2"
    store.capture_dir(cid).mkdir()
    (store.capture_dir(cid) / "c1.jpg").write_bytes(b"x")
    (out / cid).mkdir(parents=True)
    (out / cid / "avatar.glb").write_bytes(b"glb")
    store.catalogue.update(cid, state="exported", qa=[{"check": "blur", "ok": False, "advice": "hold still"}], warnings=["w"])
    store.catalogue.add_avatar(cid, "Ada", {"glb": str(out / cid / "avatar.glb")}, 63.0, 1.7)
    other = store.new_capture_id()
    store.catalogue.add_capture(other, "Bob")
    row = store.catalogue.get(cid)
    assert row["state"] == "exported" and row["overrides"] == {"gender": "female"} and row["qa"][0]["advice"] == "hold still"
    assert row["avatar"]["files"]["glb"].endswith("avatar.glb") and row["avatar"]["ipd_mm"] == 63.0
    assert [r["capture_id"] for r in store.catalogue.captures(subject="Ada")] == [cid]
    rep = store.forget("Ada", out)
    assert rep["captures"] == [cid]
    assert not store.capture_dir(cid).exists() and not (out / cid).exists()
    assert store.catalogue.get(cid) is None and store.catalogue.subjects() == ["Bob"]
    assert store.forget("Nobody", out)["captures"] == []
    with pytest.raises(StoreError, match="cannot name a folder"):
        store.capture_dir("../etc")
    with pytest.raises(StoreError, match="unknown capture column"):
        store.catalogue.update(other, colour="red")
    store.close()


def test_coordinator_start_fails_captures_of_a_stopped_station_and_follows_those_of_its_bus(tmp_path):
    import time

    from avatarbooth.nodes.coordinator.node import Coordinator

    co = Coordinator({"store": str(tmp_path / "store"), "out": str(tmp_path / "out")})
    co.setup()
    try:
        cat = co.store.catalogue
        for cid, state in (("old", "processing"), ("mid-run", "captured"), ("queued", "requested"), ("done", "exported")):
            cat.add_capture(cid, "S", run_id=f"{cid}.1.x", state=state)
        cat.update("old", updated_at=time.time() - 3600)      # last touched an hour before this bus started
        co.resume_or_fail_unfinished(bus_started=time.time() - 60)
        old = cat.get("old")
        assert old["state"] == "failed" and "reprocess" in old["reason"] and old["stage"] == "exporter"
        assert set(co.live) == {"mid-run", "queued"} and list(co.waiting) == ["queued"]
        assert co.live["mid-run"]["triggered"] and co.live["mid-run"]["run_id"] == "mid-run.1.x"
        assert not co.live["queued"]["triggered"] and cat.get("done")["state"] == "exported"
        co.live.clear()
        co.waiting.clear()
        co.resume_or_fail_unfinished(bus_started=None)        # no bus answering: nothing can finish
        assert {cat.get(c)["state"] for c in ("mid-run", "queued")} == {"failed"}
    finally:
        co.teardown()


def test_progress_is_committed_without_an_fsync_and_survives_a_killed_writer(tmp_path):
    """WAL mode: the writes a restart can redo go without an fsync (synchronous=NORMAL), the others
    with one (FULL); a writer killed (SIGKILL) right after its non-durable commits loses none."""
    import os
    import signal
    import subprocess
    import sys

    from avatarbooth.store import Catalogue

    cat = Catalogue(tmp_path / "catalogue.sqlite")
    level = lambda: cat.db.execute("PRAGMA synchronous").fetchone()[0]  # noqa: E731 — 1 NORMAL, 2 FULL
    assert cat.wal
    cat.add_capture("c1", "Ada")
    assert level() == 2
    cat.update("c1", state="processing", qa=[{"check": "blur"}], durable=False)
    assert level() == 1
    cat.update("c1", state="exported")
    assert level() == 2
    cat.close()
    script = ("import os, sys, signal\nfrom avatarbooth.store import Catalogue\n"
              "cat = Catalogue(sys.argv[1])\n"
              "for i in range(20):\n"
              "    cat.add_capture(f'k{i}', 'Bob')\n"
              "    cat.update(f'k{i}', state='processing', durable=False)\n"
              "    cat.add_avatar(f'k{i}', 'Bob', {'vrm': 'x.vrm'}, durable=False)\n"
              "print('written', flush=True)\n"
              "os.kill(os.getpid(), signal.SIGKILL)\n")
    res = subprocess.run([sys.executable, "-c", script, str(tmp_path / "catalogue.sqlite")], capture_output=True,
                         text=True, timeout=60)
    assert res.returncode == -signal.SIGKILL and "written" in res.stdout, res.stderr
    cat = Catalogue(tmp_path / "catalogue.sqlite")
    rows = {r["capture_id"]: r for r in cat.captures_with_avatars(limit=100)}
    assert all(rows[f"k{i}"]["state"] == "processing" and rows[f"k{i}"]["avatar"] for i in range(20))
    assert rows["c1"]["state"] == "exported" and os.path.getsize(tmp_path / "catalogue.sqlite") > 0
    cat.close()
