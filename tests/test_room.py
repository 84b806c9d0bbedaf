"""The VR room's server (nodes/room): /api/room, the avatar push, claims, the frame relay, its
limits and the guards — Starlette's TestClient on the real app, fast; plus the idle clip and the
Room node on a real uvicorn server."""
from __future__ import annotations

import json
import time
import urllib.request

import pytest
from starlette.testclient import TestClient, WebSocketDenialResponse
from starlette.websockets import WebSocketDisconnect

from avatarbooth.nodes.room import protocol as P
from avatarbooth.nodes.room.server import make_app
from avatarbooth.web import Guard, room_code


def guarded(out, *, host="127.0.0.1", port=8770, token=None, poll_s=0.25):
    """The room's app behind avatarbooth.web's Guard, as RoomServer serves it."""
    app = make_app(out, poll_s=poll_s)
    g = Guard(app, host=host, port=port, token=token)
    return g, app.state.room

BASE = "http://127.0.0.1:8770"
WS = "ws://127.0.0.1:8770/ws"


def write_index(out, rows):
    out.mkdir(parents=True, exist_ok=True)
    (out / "index.json").write_text(json.dumps({"avatars": rows}))


def row(cid, subject="", ipd=63.0, at="2026-01-01T00:00:00Z"):
    return {"capture_id": cid, "subject": subject, "ipd_mm": ipd, "height_m": 1.7, "vrm": f"{cid}/avatar.vrm",
            "exported_at": at}


@pytest.fixture
def room(tmp_path):
    out = tmp_path / "out"
    write_index(out, [row("cap-a", "Ada", 61.5), row("cap-b", "Bo", 66.0)])
    (out / "cap-a").mkdir()
    (out / "cap-a" / "avatar.vrm").write_bytes(b"glTF-not-really")
    app, rm = guarded(out, poll_s=0.05)
    with TestClient(app, base_url=BASE) as client:
        yield client, rm, out


def hello(ws):
    msg = ws.receive_json()
    assert msg["type"] == "hello"
    return msg


def claim(ws, **kw):
    """Claim an avatar; returns the reply (a claim is then broadcast to every page, this one too)."""
    ws.send_text(json.dumps({"type": "claim", **kw}))
    reply = ws.receive_json()
    if reply["type"] == "claimed":
        assert ws.receive_json()["type"] == "participants"
    return reply


def test_api_room_lists_avatars_with_ipd_and_code(room):
    client, _, _ = room
    body = client.get("/api/room").json()
    assert set(body) == {"avatars", "participants"}
    assert body["avatars"] == [
        {"capture_id": "cap-a", "subject": "Ada", "ipd_mm": 61.5, "code": room_code("cap-a")},
        {"capture_id": "cap-b", "subject": "Bo", "ipd_mm": 66.0, "code": room_code("cap-b")}]
    assert body["participants"] == []


def test_page_files_and_avatar_files_are_served(room):
    client, _, _ = room
    assert "importmap" in client.get("/").text
    assert client.get("/static/room.js").status_code == 200
    assert client.get("/static/idle.vrma").content[:4] == b"glTF"
    assert client.get("/out/cap-a/avatar.vrm").content == b"glTF-not-really"
    assert client.get("/out/cap-a/../../index.json").status_code == 404
    assert client.get("/vendor/three/package.json").status_code == 200
    assert client.get("/vendor/gltf-validator/package.json").status_code == 404   # not a page library


def test_claim_relay_and_only_own_avatar(room):
    client, _, _ = room
    with client.websocket_connect(WS) as a, client.websocket_connect(WS) as b, client.websocket_connect(WS) as c:
        h = hello(a)
        assert {x["capture_id"] for x in h["avatars"]} == {"cap-a", "cap-b"}
        assert h["visemes"][0] == "viseme_sil" and len(h["visemes"]) == 15
        hello(b), hello(c)
        assert claim(a, capture_id="cap-a")["type"] == "claimed"
        for ws in (b, c):
            assert ws.receive_json()["type"] == "participants"
        # the same avatar cannot be claimed twice; a code names the other one
        assert "already taken" in claim(b, capture_id="cap-a")["error"]
        got = claim(b, code=room_code("cap-b").lower())
        assert got == {"type": "claimed", "capture_id": "cap-b", "id": got["id"]}
        assert a.receive_json()["type"] == "participants"
        assert c.receive_json()["type"] == "participants"
        frame = P.encode_frame(head=(0, 1.6, 0, 0, 0.38, 0, 0.92), visemes={"viseme_aa": 0.8, "viseme_sil": 0.0})
        b.send_bytes(frame)
        for ws in (a, c):
            cid, f = P.parse_relayed(ws.receive_bytes())
            assert cid == "cap-b"                 # tagged by the server with b's claim, not by b
            assert f["visemes"]["viseme_aa"] == pytest.approx(0.8, abs=1 / 255)
            assert f["head"][4] == pytest.approx(0.38)
        parts = client.get("/api/room").json()["participants"]
        assert {p["capture_id"] for p in parts} == {"cap-a", "cap-b"}
        assert next(p for p in parts if p["capture_id"] == "cap-b")["frames_per_s"] == 1.0


def test_frames_before_a_claim_are_refused(room):
    client, _, _ = room
    with client.websocket_connect(WS) as a:
        hello(a)
        a.send_bytes(P.encode_frame())
        with pytest.raises(WebSocketDisconnect) as exc:
            a.receive_json()
        assert exc.value.code == 1008 and "claim" in exc.value.reason


def test_claim_by_code_errors_name_the_problem(room):
    client, _, _ = room
    with client.websocket_connect(WS) as a:
        hello(a)
        assert "not a room code" in claim(a, code="x!")["error"]
        assert "no avatar has the code" in claim(a, code="ZZZZZZ" if room_code("cap-a") != "ZZZZZZ" else "YYYYYY")["error"]
        assert "no avatar 'cap-q'" in claim(a, capture_id="cap-q")["error"]


@pytest.mark.parametrize("payload, code, words", [
    (b"\x01" * (P.FRAME_BYTES + 1), 1009, "bytes"),          # oversized
    (b"\x07" + b"\0" * (P.FRAME_BYTES - 1), 1003, "kind"),   # not a frame
    (b"\x01" * 10, 1003, "112 bytes"),                       # short
])
def test_bad_frames_disconnect_only_the_sender(room, payload, code, words):
    client, _, _ = room
    with client.websocket_connect(WS) as good, client.websocket_connect(WS) as bad:
        hello(good), hello(bad)
        claim(bad, capture_id="cap-a")
        good.receive_json()
        bad.send_bytes(payload)
        with pytest.raises(WebSocketDisconnect) as exc:
            bad.receive_json()
        assert exc.value.code == code and words in exc.value.reason
        assert good.receive_json()["type"] == "participants"      # bad's release; good still served
        assert claim(good, capture_id="cap-a")["type"] == "claimed"   # its avatar is free again


def test_a_flooding_page_is_disconnected_the_others_keep_receiving(room):
    client, _, _ = room
    with client.websocket_connect(WS) as calm, client.websocket_connect(WS) as flood:
        hello(calm), hello(flood)
        claim(flood, capture_id="cap-a")
        calm.receive_json()
        for _ in range(300):                       # 300 frames at once: 4 s worth at the limit
            flood.send_bytes(P.encode_frame())
        got = 0
        while True:
            msg = calm.receive()
            if msg.get("bytes") is not None:
                got += 1
            elif msg.get("text") and json.loads(msg["text"])["type"] == "participants":
                break                               # flood was cut off and released its avatar
        assert P.FRAME_BURST <= got < 200        # the burst went through, then the sender was cut off
        while (msg := flood.receive())["type"] != "websocket.close":
            pass
        assert msg["code"] == 1008 and "frames/s" in msg["reason"]
        assert claim(calm, capture_id="cap-b")["type"] == "claimed"


def test_control_messages_are_limited(room):
    client, _, _ = room
    with client.websocket_connect(WS) as a:
        hello(a)
        a.send_text("x" * (P.MAX_TEXT_BYTES + 1))
        with pytest.raises(WebSocketDisconnect) as exc:
            a.receive_json()
        assert exc.value.code == 1009
    with client.websocket_connect(WS) as a:
        hello(a)
        a.send_text(json.dumps({"type": "teleport"}))
        with pytest.raises(WebSocketDisconnect) as exc:
            a.receive_json()
        assert exc.value.code == 1003 and "teleport" in exc.value.reason


def test_new_export_is_pushed_to_open_pages(room):
    client, rm, out = room
    with client.websocket_connect(WS) as a:
        hello(a)
        write_index(out, [row("cap-a", "Ada", 61.5), row("cap-b", "Bo", 66.0), row("cap-c", "Cy", 58.0)])
        msg = a.receive_json()                      # the index poll (0.05 s here)
        assert msg["type"] == "avatars" and "cap-c" in {x["capture_id"] for x in msg["avatars"]}
        entry = {**msg["avatars"][0], "capture_id": "cap-d", "code": room_code("cap-d"), "exported_at": "now"}
        rm.announce(entry)                          # what the Room node does on AvatarReady
        msg = a.receive_json()
        assert "cap-d" in {x["capture_id"] for x in msg["avatars"]}
    assert "cap-d" in {x["capture_id"] for x in client.get("/api/room").json()["avatars"]}


def test_loopback_host_check_and_foreign_origin(room):
    client, _, _ = room
    r = client.get("/api/room", headers={"host": "attacker.example:8770"})
    assert r.status_code == 421
    with pytest.raises(WebSocketDenialResponse) as exc:
        with client.websocket_connect(WS, headers={"origin": "http://attacker.example"}) as ws:
            ws.receive_json()
    assert exc.value.status_code == 403
    with client.websocket_connect(WS, headers={"origin": BASE}) as ws:
        assert hello(ws)["id"]


def test_remote_room_needs_its_token(tmp_path):
    out = tmp_path / "out"
    write_index(out, [row("cap-a")])
    (out / "cap-a").mkdir()
    (out / "cap-a" / "avatar.vrm").write_bytes(b"glTF")
    app, _ = guarded(out, host="10.1.2.3", port=8770, token="s3cret-token")
    remote = "http://10.1.2.3:8770"
    with TestClient(app, base_url=remote, follow_redirects=False) as client:
        assert client.get("/api/room").status_code == 401
        assert client.get("/out/cap-a/avatar.vrm").status_code == 401
        assert client.get("/?token=wrong").status_code == 401
        with pytest.raises(WebSocketDenialResponse) as exc:
            with client.websocket_connect("ws://10.1.2.3:8770/ws") as ws:
                ws.receive_json()
        assert exc.value.status_code == 401
        with pytest.raises(WebSocketDenialResponse):
            with client.websocket_connect("ws://10.1.2.3:8770/ws?token=s3cret-token",
                                          headers={"origin": "http://evil.example"}) as ws:
                ws.receive_json()
        login = client.get("/?token=s3cret-token")          # the page's address: answered with a cookie
        assert login.status_code == 303 and "s3cret-token" not in login.headers["location"]
        client.cookies.update(login.cookies)
        assert client.get("/api/room").json()["avatars"][0]["capture_id"] == "cap-a"
        assert client.get("/out/cap-a/avatar.vrm").content == b"glTF"
        with client.websocket_connect("ws://10.1.2.3:8770/ws", headers={"origin": remote}) as ws:
            assert hello(ws)["type"] == "hello"


def test_non_loopback_bind_needs_allow_remote(tmp_path):
    from avatarbooth.nodes.room.server import RoomServer
    from avatarbooth.web import WebError

    with pytest.raises(WebError, match="allow-remote"):
        RoomServer(tmp_path, host="0.0.0.0", port=0)


def test_frame_round_trip_and_rate_bucket():
    f = P.encode_frame(seq=70000, sent_ms=1234.5, head=(1, 2, 3, 0, 0, 0, 1), right=(0.1, 0.2, 0.3, 0, 0, 0, 1),
                       visemes={"viseme_O": 1.0}, xr=True)
    assert len(f) == P.FRAME_BYTES
    d = P.decode_frame(f)
    assert d["flags"] == P.FLAG_HEAD | P.FLAG_RIGHT | P.FLAG_XR and d["seq"] == 70000 & 0xFFFF
    assert d["sent_ms"] == 1234.5 and d["head"][:3] == (1, 2, 3) and d["visemes"]["viseme_O"] == 1.0
    bucket = P.TokenBucket(30, 5, now=0.0)
    assert sum(bucket.take(now=0.0) for _ in range(10)) == 5
    assert sum(bucket.take(now=0.1) for _ in range(5)) == 3      # 0.1 s at 30/s gives 3 back


def test_idle_clip_is_what_the_generator_makes():
    from avatarbooth.gltf.glb import read_glb
    from avatarbooth.nodes.room.idle import IDLE_FILE, idle_vrma

    data = idle_vrma()
    assert IDLE_FILE.read_bytes() == data, "regenerate it: python -m avatarbooth.nodes.room.idle"
    doc, _ = read_glb(data)
    ext = doc["extensions"]["VRMC_vrm_animation"]
    assert ext["specVersion"] == "1.0" and {"hips", "head", "leftUpperArm"} <= set(ext["humanoid"]["humanBones"])
    assert all(n.get("rotation") is None for n in doc["nodes"])           # T-pose rest: identity rotations
    assert len(doc["animations"][0]["channels"]) >= 15


def test_room_node_serves_and_pushes_avatar_ready(tmp_path):
    """The Room node on a real uvicorn server: AvatarReady (through the wire codec) → /api/room."""
    from avatarbooth.messages import AvatarReady
    from avatarbooth.nodes.room.node import Room
    from avatarbooth.runtime.testing import InlineNode

    out = tmp_path / "out"
    (out / "cap-z").mkdir(parents=True)
    (out / "cap-z" / "avatar.vrm").write_bytes(b"glTF")
    (out / "cap-z" / "avatar.json").write_text(json.dumps({"exported_at": "t1"}))
    node = InlineNode(Room, params={"out": str(out), "port": 0})
    try:
        url = node.node.server.url
        assert json.load(urllib.request.urlopen(url + "api/room", timeout=5))["avatars"] == []
        node.run({"AvatarReady": AvatarReady(files={"vrm": str(out / "cap-z" / "avatar.vrm"),
                                                    "json": str(out / "cap-z" / "avatar.json")},
                                             ipd_mm=62.0, height_m=1.7, subject="Zed")}, capture_id="cap-z")
        t_end = time.time() + 5
        while True:
            body = json.load(urllib.request.urlopen(url + "api/room", timeout=5))
            if body["avatars"] or time.time() > t_end:
                break
            time.sleep(0.02)
        assert body["avatars"] == [{"capture_id": "cap-z", "subject": "Zed", "ipd_mm": 62.0, "code": room_code("cap-z")}]
        # the pages are promised the room's copy; this .vrm cannot be copied, so they get the file itself
        assert urllib.request.urlopen(url + "out/cap-z/avatar.room.vrm?v=t1", timeout=10).read() == b"glTF"
        from avatarbooth.runtime.node import StageFailure

        with pytest.raises(StageFailure, match="outside the room's folder"):
            node.run({"AvatarReady": AvatarReady(files={"vrm": str(tmp_path / "elsewhere.vrm")})}, capture_id="x")
    finally:
        node.node.teardown()
