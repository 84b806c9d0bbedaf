"""The room's copy of an exported avatar (nodes/room/lod.py): what the room drives is kept exactly,
the rest dropped; a valid glTF (the Khronos validator); made once per export, beside the .vrm."""
from __future__ import annotations

import os
import time

import numpy as np
import pytest

from avatarbooth.gltf.glb import pack_glb, read_accessor, read_glb
from avatarbooth.gltf.names import VISEMES
from avatarbooth.gltf.validate import khronos_available, validate_files
from avatarbooth.nodes.room.lod import LOD_NAME, ROOM_PRESETS, image_size, room_copy, room_lod
from avatarbooth.nodes.room.server import INDEX_POLL_S

from .room_helpers import export_avatars


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    out = tmp_path_factory.mktemp("lod") / "out"
    (res,) = export_avatars(out, ["lod-a"])
    src = out / "lod-a" / "avatar.vrm"
    return out, src, src.read_bytes()


#: the two kinds of export the room shows: the helmet, and the bare head with hair, eyebrows and
#: eyelashes (the latter two carry the animation morphs and are bound in the expressions)
HAIR = {"hair_class": "long", "hair_rgb": [120, 70, 40], "eyebrow_rgb": [80, 50, 30], "brows_and_lashes": "meshes"}


@pytest.fixture(scope="module")
def bare_head(tmp_path_factory) -> bytes:
    """An exported .vrm of the bare head (hair, eyebrows, eyelashes)."""
    out = tmp_path_factory.mktemp("lod-hair") / "out"
    export_avatars(out, ["lod-h"], helmet=False, hair=HAIR)
    return (out / "lod-h" / "avatar.vrm").read_bytes()


@pytest.fixture(scope="module", params=["helmet", "hair"])
def source(request):
    """(kind, the exported .vrm's bytes) of each kind of export."""
    if request.param == "helmet":
        return "helmet", request.getfixturevalue("exported")[2]
    return "hair", request.getfixturevalue("bare_head")


def _images(doc, binary):
    for img in doc["images"]:
        v = doc["bufferViews"][img["bufferView"]]
        yield image_size(binary[v.get("byteOffset", 0):v.get("byteOffset", 0) + v["byteLength"]])


def _moves(doc, binary, node: int, target: int | None) -> dict:
    """{rest position (rounded to 0.01 mm): its delta under ``target``} over every drawn vertex of
    ``node``'s mesh (one its triangles use; None: a mesh without targets, every delta 0)."""
    out = {}
    for prim in doc["meshes"][doc["nodes"][node]["mesh"]]["primitives"]:
        drawn = np.unique(read_accessor(doc, binary, prim["indices"]).astype(np.int64))
        p = read_accessor(doc, binary, prim["attributes"]["POSITION"])[drawn]
        d = read_accessor(doc, binary, prim["targets"][target]["POSITION"])[drawn] if target is not None else np.zeros_like(p)
        out.update({tuple(np.round(x, 5)): y for x, y in zip(p, d)})
    return out


def _has_targets(doc, node: int) -> bool:
    return any(p.get("targets") for p in doc["meshes"][doc["nodes"][node]["mesh"]]["primitives"])


def _assert_same_moves(doc, binary, lod, lbin):
    """Every kept expression moves the same vertices by the same amounts in the room's copy
    ``lod`` as in the original ``doc`` (the face half with its targets, the static half at rest,
    together = the original posed); a bind on a mesh the room's targets leave still is dropped
    with the targets, and that mesh does not move in the original either."""
    ex, lex = doc["extensions"]["VRMC_vrm"]["expressions"], lod["extensions"]["VRMC_vrm"]["expressions"]
    for group, names in (("custom", VISEMES), ("preset", ("blink", "lookLeft", "aa"))):
        for name in names:
            binds, lbinds = ex[group][name]["morphTargetBinds"], lex[group][name]["morphTargetBinds"]
            assert [b["node"] for b in binds if _has_targets(lod, b["node"])] == [b["node"] for b in lbinds]
            lbinds = iter(lbinds)
            for b in binds:
                want = _moves(doc, binary, b["node"], b["index"])
                if _has_targets(lod, b["node"]):
                    lb = next(lbinds)
                    assert lb["weight"] == b["weight"]
                    got = _moves(lod, lbin, lb["node"], lb["index"])
                else:
                    got = _moves(lod, lbin, b["node"], None)
                static = [i for i, n in enumerate(lod["nodes"]) if n.get("name") == lod["nodes"][b["node"]]["name"] + ".static"]
                if static:
                    got = {**_moves(lod, lbin, static[0], None), **got}
                assert got.keys() == want.keys(), (group, name, doc["nodes"][b["node"]]["name"])
                # the same moves, to the int16 steps the room's copy stores them in (1/32767 m)
                err = max(float(np.abs(got[k] - want[k]).max()) for k in want)
                assert err < 2e-5, (group, name, doc["nodes"][b["node"]]["name"], err)


def test_room_copy_keeps_what_the_room_drives(source):
    kind, data = source
    doc, binary = read_glb(data)
    lod, lbin = read_glb(room_lod(data))
    ex, lex = doc["extensions"]["VRMC_vrm"]["expressions"], lod["extensions"]["VRMC_vrm"]["expressions"]
    assert sorted(lex["custom"]) == sorted(VISEMES)
    assert sorted(lex["preset"]) == sorted(n for n in ROOM_PRESETS if n in ex["preset"])
    n_orig = len(doc["meshes"][0]["primitives"][0]["targets"])
    n_lod = len(lod["meshes"][0]["primitives"][0]["targets"])
    assert n_lod < n_orig / 2, (n_lod, n_orig)
    # every mesh the room's expressions move keeps its morph targets (the face, and on the bare
    # head the eyebrows and eyelashes); the hair has none
    mesh_nodes = {n["name"]: i for i, n in enumerate(lod["nodes"]) if "mesh" in n}
    morphed = {n for n, i in mesh_nodes.items() if _has_targets(lod, i)}
    want_morphed = {"Body", "HeadMesh"} | ({"Eyebrows", "Eyelashes"} if kind == "hair" else set())
    assert morphed == want_morphed, morphed
    assert ("Hair" in mesh_nodes) == (kind == "hair")
    _assert_same_moves(doc, binary, lod, lbin)
    # the body's half without morph targets: a node with the same skin, parent and first-person rule
    body = next(i for i, n in enumerate(lod["nodes"]) if n.get("name") == "Body.static")
    orig = next(i for i, n in enumerate(doc["nodes"]) if n.get("name") == "Body")
    assert lod["nodes"][body]["skin"] == doc["nodes"][orig]["skin"]
    assert not any(p.get("targets") for p in lod["meshes"][lod["nodes"][body]["mesh"]]["primitives"])
    ann = {a["node"]: a["type"] for a in lod["extensions"]["VRMC_vrm"]["firstPerson"]["meshAnnotations"]}
    assert ann[body] == ann[orig]
    tris = lambda d, b: sum(d["accessors"][p["indices"]]["count"] for m in d["meshes"] for p in m["primitives"])  # noqa: E731
    assert tris(lod, lbin) == tris(doc, binary)      # every triangle kept, once
    # textures at most 1024 px; the humanoid and the rest of VRMC_vrm unchanged
    sizes = [max(s) for s in _images(lod, lbin)]
    assert max(sizes) <= 1024 < max(max(s) for s in _images(doc, binary)) and 512 in sizes   # the body texture
    for key in ("humanoid", "lookAt", "meta"):
        assert lod["extensions"]["VRMC_vrm"][key] == doc["extensions"]["VRMC_vrm"][key]
    assert len(room_lod(data)) < len(data)


def test_a_bound_mesh_the_room_leaves_still_loses_its_targets_and_binds(bare_head, tmp_path):
    # the eyebrows of a style that no viseme, blink or look moves: their kept targets all zeros
    doc, binary = read_glb(bare_head)
    node = next(i for i, n in enumerate(doc["nodes"]) if n.get("name") == "Eyebrows")
    (prim,) = doc["meshes"][doc["nodes"][node]["mesh"]]["primitives"]
    n = doc["accessors"][prim["attributes"]["POSITION"]]["count"]
    doc["accessors"].append({"componentType": 5126, "count": n, "type": "VEC3", "min": [0, 0, 0], "max": [0, 0, 0]})
    prim["targets"] = [{"POSITION": len(doc["accessors"]) - 1} for _ in prim["targets"]]
    still = pack_glb(doc, binary)
    lod, lbin = read_glb(room_lod(still))
    assert not _has_targets(lod, node) and "weights" not in lod["meshes"][lod["nodes"][node]["mesh"]]
    lex = lod["extensions"]["VRMC_vrm"]["expressions"]
    binds = [b for g in lex.values() for e in g.values() for b in e.get("morphTargetBinds", [])]
    assert binds and node not in {b["node"] for b in binds}
    eyelashes = next(i for i, n in enumerate(lod["nodes"]) if n.get("name") == "Eyelashes")
    assert eyelashes in {b["node"] for b in lex["preset"]["blink"]["morphTargetBinds"]}
    _assert_same_moves(*read_glb(still), lod, lbin)
    ok, why = khronos_available()
    assert ok, why
    path = tmp_path / LOD_NAME
    path.write_bytes(room_lod(still))
    (res,) = validate_files([path])
    assert res["khronos"]["errors"] == 0, res["khronos"]


def test_room_copy_is_valid_gltf(source, tmp_path):
    ok, why = khronos_available()
    assert ok, why
    path = tmp_path / LOD_NAME
    path.write_bytes(room_lod(source[1]))
    (res,) = validate_files([path])
    assert res["khronos"]["errors"] == 0, res["khronos"]
    # our own checks of an exported avatar hold too, but the one that wants every animation morph
    failed = [c for c in res["checks"] if not c["ok"] and c["severity"] == "error"]
    assert [c["check"] for c in failed] == ["morph_target_names"], failed


def test_room_copy_made_once_beside_the_vrm(exported, capsys):
    out, src, _ = exported
    rel = room_copy(out, "lod-a/avatar.vrm")
    assert rel == f"lod-a/{LOD_NAME}" and (out / rel).is_file()
    made = (out / rel).stat().st_mtime_ns
    assert room_copy(out, "lod-a/avatar.vrm") == rel and (out / rel).stat().st_mtime_ns == made
    later = time.time() + 5
    os.utime(src, (later, later))        # a new export of the same capture: made again
    assert room_copy(out, "lod-a/avatar.vrm") == rel and (out / rel).stat().st_mtime_ns > made
    (out / "broken").mkdir()
    (out / "broken" / "avatar.vrm").write_bytes(b"glTF-not-really")
    assert room_copy(out, "broken/avatar.vrm") == "broken/avatar.vrm"      # the full file, and why
    assert "cannot make the room's copy" in capsys.readouterr().out


def test_the_room_lists_and_serves_the_copy(exported):
    from starlette.testclient import TestClient

    from avatarbooth.nodes.room.lod import recent_copy
    from avatarbooth.nodes.room.server import make_app, read_entries

    out, _, _ = exported
    (entry,) = read_entries(out)
    assert entry["url"].startswith(f"/out/lod-a/{LOD_NAME}?v=")
    with TestClient(make_app(out), base_url="http://127.0.0.1:8770") as client:
        res = client.get(entry["url"])
        on_disk = (out / "lod-a" / LOD_NAME).read_bytes()
        assert res.status_code == 200 and res.content == on_disk
        assert recent_copy(out / "lod-a" / LOD_NAME) == on_disk    # made here: served from memory
        assert client.get(entry["url"]).content == on_disk
        assert res.headers["content-type"].startswith("model/gltf-binary")
        assert client.get("/out/lod-a/avatar.vrm").content == (out / "lod-a" / "avatar.vrm").read_bytes()


def test_the_room_node_promises_the_copy_and_serves_it(tmp_path):
    import urllib.request

    from avatarbooth.messages import AvatarReady
    from avatarbooth.nodes.room.node import Room
    from avatarbooth.runtime.testing import InlineNode

    out = tmp_path / "out"
    node = InlineNode(Room, params={"out": str(out), "port": 0})
    try:
        (res,) = export_avatars(out, ["lod-b"])
        node.run({"AvatarReady": AvatarReady(files=res.files, ipd_mm=res.sidecar["ipd_mm"],
                                             height_m=res.sidecar["height_m"], subject="B")}, capture_id="lod-b")
        room = node.node.server.room
        deadline = time.monotonic() + 10.0   # announce hands the entry to the server's loop
        while "lod-b" not in room.avatars and time.monotonic() < deadline:
            time.sleep(0.02)
        entry = room.avatars["lod-b"]
        assert entry["url"].startswith(f"/out/lod-b/{LOD_NAME}?v=") and entry["source"] == "lod-b/avatar.vrm"
        time.sleep(2 * INDEX_POLL_S)         # the index poll has seen the export: it promises, makes nothing
        assert not (out / "lod-b" / LOD_NAME).exists()      # made when a page asks for it, not before
        got = urllib.request.urlopen(node.node.server.url + entry["url"].lstrip("/"), timeout=30).read()
        assert got == (out / "lod-b" / LOD_NAME).read_bytes()
        assert read_glb(got)[0]["asset"]["extras"]["avatarbooth_room_lod"]["texture_px"] == 1024
    finally:
        node.node.teardown()
