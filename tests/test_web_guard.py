"""The shared web guard (avatarbooth/web) on a real uvicorn server: each attack refused, the honest request served.

A tiny Starlette app with a GET, a JSON POST, a file route and a WebSocket stands in for any
station server; requests go over real loopback sockets with raw ``http.client`` (no client-side
path normalisation, so ``..`` reaches the server as sent).
"""
from __future__ import annotations

import json
import os

import pytest
from starlette.applications import Starlette
from starlette.routing import Route, WebSocketRoute

from avatarbooth import web
from avatarbooth.web.guard import HostRule, split_host

from .web_helpers import raw, ws_handshake

pytestmark = pytest.mark.timeout(60)


def tiny_app(root):
    async def hello(request):
        return web.JSON({"hello": True})

    async def echo(request):
        return web.JSON({"got": await request.json()})

    async def file(request):
        return web.serve_from(root, request.path_params["rel"])

    async def ws(socket):
        await socket.accept()
        await socket.send_text("welcome")
        await socket.close()

    return Starlette(routes=[Route("/hello", hello), Route("/echo", echo, methods=["POST"]),
                             Route("/files/{rel:path}", file), WebSocketRoute("/ws", ws)],
                     exception_handlers=web.EXCEPTION_HANDLERS)


@pytest.fixture
def root(tmp_path):
    (tmp_path / "root" / "a").mkdir(parents=True)
    (tmp_path / "root" / "a" / "f.txt").write_text("inside")
    (tmp_path / "secret.txt").write_text("outside")
    os.symlink(tmp_path / "secret.txt", tmp_path / "root" / "link.txt")
    return tmp_path / "root"


@pytest.fixture
def local(root):
    srv = web.serve(tiny_app(root), "127.0.0.1", 0).start()
    try:
        yield srv
    finally:
        srv.stop()


@pytest.fixture
def remote(root):
    """allow_remote on the loopback interface (the test cannot reach another), token required."""
    srv = web.serve(tiny_app(root), "127.0.0.1", 0, allow_remote=True).start()
    try:
        yield srv
    finally:
        srv.stop()


def err(resp):
    return json.loads(resp[2])["error"]


# ------------------------------------------------------------------------------ honest requests
def test_honest_requests_are_served_with_the_security_headers(local):
    status, headers, body = raw(local, "GET", "/hello")
    assert status == 200 and json.loads(body) == {"hello": True}
    assert headers["X-Content-Type-Options"] == "nosniff" and headers["Referrer-Policy"] == "no-referrer"
    assert headers["Cache-Control"] == "no-store" and "uvicorn" not in str(headers).lower()
    own = {"Content-Type": "application/json", "Origin": f"http://127.0.0.1:{local.port}"}
    assert json.loads(raw(local, "POST", "/echo", json.dumps({"a": 1}), own)[2]) == {"got": {"a": 1}}
    status, _, body = raw(local, "POST", "/echo", iter([b'{"b":', b" 2}"]), {"Content-Type": "application/json"})
    assert status == 200 and json.loads(body) == {"got": {"b": 2}}        # a chunked body arrives whole
    assert raw(local, "GET", "/files/a/f.txt")[2] == b"inside"
    status, body = ws_handshake(local, headers={"Origin": f"http://localhost:{local.port}"})
    assert status.startswith("HTTP/1.1 101"), status


# ------------------------------------------------------------------------------ attacks
def test_dns_rebinding_host_is_refused(local):
    for host in ("rebound.example", f"rebound.example:{local.port}", f"127.0.0.1:{local.port + 1}", "127.0.0.1",
                 "", "127.0.0.1:80@evil.example", f"[::1]x:{local.port}"):
        resp = raw(local, "GET", "/hello", headers={"Host": host})
        assert resp[0] == 421 and "DNS rebinding" in err(resp), host
    status, body = ws_handshake(local, headers={"Host": "rebound.example"})
    assert " 421 " in status and b"DNS rebinding" in body


def test_cross_origin_post_is_refused(local):
    for headers in ({"Origin": "http://evil.example"}, {"Origin": f"http://evil.example:{local.port}"},
                    {"Origin": "null"}, {"Origin": f"http://127.0.0.1:{local.port + 1}"},
                    {"Sec-Fetch-Site": "cross-site"}):
        resp = raw(local, "POST", "/echo", json.dumps({"a": 1}), {"Content-Type": "application/json", **headers})
        assert resp[0] == 403 and resp[1]["Connection"] == "close", headers


def test_cross_origin_websocket_is_refused(local):
    status, body = ws_handshake(local, headers={"Origin": "http://evil.example"})
    assert " 403 " in status and "evil.example" in json.loads(body)["error"]


def test_oversized_and_non_json_bodies_are_refused(local):
    h = {"Content-Type": "application/json"}
    resp = raw(local, "POST", "/echo", b"x" * (64 * 1024 + 1), h)
    assert resp[0] == 413 and "65536 bytes" in err(resp)
    resp = raw(local, "POST", "/echo", iter([b"[" + b"1," * 20000] * 3), h)     # chunked, 120 kB, no length
    assert resp[0] == 413
    resp = raw(local, "POST", "/echo", b"a=1", {"Content-Type": "application/x-www-form-urlencoded"})
    assert resp[0] == 415 and "application/json" in err(resp)
    assert raw(local, "POST", "/echo", b"{}", {"Content-Type": "text/plain"})[0] == 415


def test_path_traversal_cannot_leave_the_root(local, root):
    for path in ("/files/../secret.txt", "/files/%2e%2e/secret.txt", "/files/a/../../secret.txt",
                 "/files/%2e%2e%2fsecret.txt", "/files//etc/passwd", f"/files/{root.parent}/secret.txt",
                 "/files/a%5c..%5c..%5csecret.txt", "/files/link.txt", "/files/a", "/files/.hidden",
                 "/files/a/f.txt%00", "/files/%252e%252e/secret.txt"):
        resp = raw(local, "GET", path)
        assert resp[0] == 404 and b"outside" not in resp[2], path
    assert web.safe_path(root, "a/f.txt") == (root / "a" / "f.txt").resolve()
    for rel in ("..", "a/..", "/a/f.txt", "a//f.txt", "", "a\\f.txt", "C:/x", ["a", ".."], "link.txt"):
        assert web.safe_path(root, rel) is None, rel


def test_ids_are_validated():
    assert web.valid_id("syn-0003-000") and web.valid_id("20261221-225031-2") and web.valid_id("a.b_c")
    for bad in ("", ".", "..", ".x", "a/b", "a\\b", "a\x00", "%2e%2e", "x" * 129, None, 3):
        assert not web.valid_id(bad), bad
    with pytest.raises(web.WebError, match="cannot name anything") as exc:
        web.check_id("../x")
    assert exc.value.status == 404


def test_token_is_required_with_allow_remote(remote):
    assert remote.token and len(remote.token) >= 32 and remote.token not in remote.url
    resp = raw(remote, "GET", "/hello")
    assert resp[0] == 401 and "token" in err(resp) and remote.token not in resp[2].decode()
    resp = raw(remote, "GET", "/hello", headers={"X-Station-Token": "guess"})
    assert resp[0] == 401 and "not this station's" in err(resp)
    assert raw(remote, "GET", "/hello?token=guess")[0] == 401
    assert raw(remote, "GET", "/hello", headers={"Cookie": f"{web.token_cookie_name(remote.port)}=guess"})[0] == 401
    assert " 401 " in ws_handshake(remote)[0]
    # the right token: by header, by bearer, by query (-> cookie), by cookie
    assert raw(remote, "GET", "/hello", headers={"X-Station-Token": remote.token})[0] == 200
    assert raw(remote, "GET", "/hello", headers={"Authorization": f"Bearer {remote.token}"})[0] == 200
    status, headers, _ = raw(remote, "GET", f"/hello?x=1&token={remote.token}")
    assert status == 303 and headers["Location"] == "/hello?x=1"
    cookie = headers["Set-Cookie"]
    assert "HttpOnly" in cookie and "SameSite=Strict" in cookie
    jar = {"Cookie": cookie.split(";")[0]}
    assert raw(remote, "GET", "/hello", headers=jar)[0] == 200
    assert raw(remote, "POST", "/echo", b"{}", {"Content-Type": "application/json", **jar})[0] == 200
    # a POST may not carry it in the URL (it would end up in logs and history)
    assert raw(remote, "POST", f"/echo?token={remote.token}", b"{}", {"Content-Type": "application/json"})[0] == 401
    assert ws_handshake(remote, f"/ws?token={remote.token}")[0].startswith("HTTP/1.1 101")
    assert remote.login_url == remote.url + f"?token={remote.token}"


def test_a_non_loopback_bind_needs_allow_remote(root):
    with pytest.raises(web.WebError, match="--allow-remote"):
        web.serve(tiny_app(root), "0.0.0.0", 0)
    srv = web.serve(tiny_app(root), "0.0.0.0", 0, allow_remote=True)
    try:
        assert srv.token and srv.url.startswith("http://127.0.0.1:")
    finally:
        srv.sock.close()


def test_host_rule():
    rule = HostRule("127.0.0.1", 8765)
    assert rule.allows("127.0.0.1:8765") and rule.allows("localhost:8765") and rule.allows("[::1]:8765")
    assert not rule.allows("127.0.0.1") and not rule.allows("evil:8765") and not rule.allows("10.0.0.2:8765")
    wild = HostRule("0.0.0.0", 80, frozenset({"booth"}))
    assert wild.allows("10.0.0.2") and wild.allows("booth:80") and wild.allows("[fe80::1]") and not wild.allows("evil")
    assert split_host("[::1]:80") == ("::1", 80) and split_host("a:b") is None and split_host("a:1234567") is None


def test_room_code_is_six_unambiguous_characters_from_the_capture_id():
    codes = {web.room_code(f"syn-0003-{i:03d}") for i in range(2000)}
    assert len(codes) == 2000                                   # 30 bits: no collision among 2000
    code = web.room_code("syn-0003-000")
    assert code == web.room_code("syn-0003-000") and len(code) == 6
    assert all(c in "23456789ABCDEFGHJKLMNPQRSTUVWXYZ" for c in "".join(codes))
    assert web.parse_room_code(f" {code[:3].lower()}-{code[3:]} ") == code
    assert web.parse_room_code("ABC10O") is None and web.parse_room_code("ABCDE") is None
