"""Capture store + SQLite catalogue: ids, updates, avatars, forget."""
from __future__ import annotations

import json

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
