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
