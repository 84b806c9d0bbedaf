"""The operator console's HTTP API and file serving against a fake station, on the real uvicorn server
(a random loopback port; fast, no station processes), and each attack on it refused."""
from __future__ import annotations

import json
import urllib.error
import urllib.request
from pathlib import Path

import pytest

from avatarbooth import web
from avatarbooth.console import server as S

from .web_helpers import raw, ws_handshake

pytestmark = pytest.mark.timeout(60)


class FakeSource:
    """Stands in for StationSource: canned catalogue rows, records every coordinator request."""

    def __init__(self, out: Path, rows=None, running=True, store: Path | None = None):
        self.out = out
        self.store = store
        self.rows = list(rows or [])
        self.running = running
        self.requests: list[dict] = []

    def info(self):
        return {"running": self.running, "name": "fake", "launch_file": "", "error": "" if self.running else "not running"}

    def out_root(self):
        return self.out

    def store_root(self):
        return self.store

    def captures(self, limit=50):
        return self.rows[:limit], "station" if self.running else "catalogue"

    def nodes(self):
        if not self.running:
            raise S.ConsoleError(503, "no running station found")
        return [{"name": "coordinator", "replica": 0, "pid": 1, "state": "ready", "restarts": 0}]

    def capture_row(self, capture_id):
        for r in self.rows:
            if r["capture_id"] == capture_id:
                return r
        raise S.ConsoleError(404, f"no capture {capture_id!r} in the catalogue")

    def request_capture(self, req):
        if not self.running:
            raise S.ConsoleError(503, "no running station found; start one with `avatarbooth launch FILE`")
        self.requests.append(req)
        cid = f"new-{len(self.requests)}"
        return {"capture_id": cid, "state": "requested", "subject": req["subject"], "queued": 1}


def row(cid, state="exported", **kw):
    r = {"capture_id": cid, "subject": kw.pop("subject", "Ada"), "state": state, "stage": "", "reason": "", "run_id": cid + ".1",
         "runs": 1, "recording": "", "overrides": {}, "qa": [], "warnings": [], "requested_at": 1.0, "updated_at": 2.0,
         "finished_at": 3.0, "avatar": None}
    r.update(kw)
    return r


@pytest.fixture
def site(tmp_path):
    out = tmp_path / "out"
    (out / "cap-1").mkdir(parents=True)
    (out / "cap-1" / "avatar.glb").write_bytes(b"glTF-binary")
    (out / "cap-1" / "avatar.vrm").write_bytes(b"glTF-vrm")
    (tmp_path / "secret.txt").write_text("not for the page")
    recs = tmp_path / "recs"
    for name in ("rec-a", "rec-b"):
        (recs / name).mkdir(parents=True)
        (recs / name / "capture.json").write_text(json.dumps({"capture_id": name, "subject": "x"}))
    vendor = tmp_path / "node_modules"
    (vendor / "three" / "build").mkdir(parents=True)
    (vendor / "three" / "build" / "three.module.js").write_text("export const REVISION = 'fake';")
    (vendor / "left-pad").mkdir()
    (vendor / "left-pad" / "index.js").write_text("module.exports = 1")
    qa = [{"check": "face_size", "ok": False, "value": 137.0, "limit": 300.0, "advice": "face small — step onto the mark"},
          {"check": "yaw", "ok": True, "value": -5.3, "limit": 15.0, "advice": ""}, "not a dict"]
    rows = [row("cap-2", "failed", subject="Grace", stage="landmark_detector", reason="no face found in c2.jpg",
                recording=str(recs / "rec-b"), overrides={"gender": "female"}),
            row("cap-1", qa=qa, warnings=["c1 serial differs"],
                avatar={"files": {"glb": str(out / "cap-1" / "avatar.glb"), "vrm": str(out / "cap-1" / "avatar.vrm"),
                                  "json": str(tmp_path / "elsewhere.json")}, "height_m": 1.7, "ipd_mm": 62.0}),
            row("cap-3", "processing", subject="Alan")]
    store = tmp_path / "store"
    (store / "cap-1").mkdir(parents=True)
    (store / "cap-1" / "landmarks_preview.jpg").write_bytes(b"\xff\xd8 a landmark preview \xff\xd9")
    (store / "cap-3").mkdir()                        # processing: no preview yet
    (store / "landmarks_preview.jpg").write_bytes(b"\xff\xd8 not any capture's")
    source = FakeSource(out, rows, store=store)
    app = S.ConsoleApp(source, recordings_dir=recs, vendor_dir=vendor)
    srv = S.console_server(app, port=0).start()
    try:
        yield {"base": srv.url.rstrip("/"), "source": source, "out": out, "recs": recs, "tmp": tmp_path, "port": srv.port,
               "store": store, "server": srv, "app": app}
    finally:
        srv.stop()


def call(base, path, body=None, headers=None, raw=None, method=None):
    data = raw if raw is not None else (json.dumps(body).encode() if body is not None else None)
    h = {"Content-Type": "application/json"} if data is not None else {}
    h.update(headers or {})
    req = urllib.request.Request(base + path, data=data, headers=h, method=method)
    try:
        with urllib.request.urlopen(req, timeout=10) as res:
            return res.status, res.headers, res.read()
    except urllib.error.HTTPError as exc:
        return exc.code, exc.headers, exc.read()


def js(resp):
    return json.loads(resp[2])


# ---------------------------------------------------------------------------------- status, nodes
def test_status_lists_captures_with_state_advice_and_file_urls(site):
    status, headers, _ = resp = call(site["base"], "/api/status")
    assert status == 200 and headers["Cache-Control"] == "no-store"
    d = js(resp)
    assert d["source"] == "station" and d["station"]["running"]
    by = {c["capture_id"]: c for c in d["captures"]}
    assert [c["capture_id"] for c in d["captures"]] == ["cap-2", "cap-1", "cap-3"]   # the coordinator's order
    failed = by["cap-2"]
    assert (failed["state"], failed["stage"], failed["reason"]) == ("failed", "landmark_detector", "no face found in c2.jpg")
    ok = by["cap-1"]
    assert ok["qa"] == [{"check": "face_size", "ok": False, "value": 137.0, "limit": 300.0, "advice": "face small — step onto the mark"},
                        {"check": "yaw", "ok": True, "value": -5.3, "limit": 15.0, "advice": ""}]
    assert ok["advice"] == ["face small — step onto the mark"]
    assert ok["warnings"] == ["c1 serial differs"] and ok["height_m"] == 1.7
    # files inside OUT get a URL the page can load; a file elsewhere does not
    assert ok["urls"] == {"glb": "/out/cap-1/avatar.glb", "vrm": "/out/cap-1/avatar.vrm"}
    assert set(ok["files"]) == {"glb", "vrm", "json"}
    assert by["cap-3"]["urls"] == {} and by["cap-3"]["advice"] == []
    # the exported capture shows the code a visitor types in the VR room; the others have none yet
    assert ok["room_code"] == web.room_code("cap-1") and len(ok["room_code"]) == 6
    assert failed["room_code"] is None and by["cap-3"]["room_code"] is None


def test_status_limit_must_be_a_number(site):
    resp = call(site["base"], "/api/status?limit=lots")
    assert resp[0] == 400 and "limit" in js(resp)["error"]
    assert len(js(call(site["base"], "/api/status?limit=1"))["captures"]) == 1


def test_nodes_and_config(site):
    assert js(call(site["base"], "/api/nodes"))["nodes"][0]["name"] == "coordinator"
    cfg = js(call(site["base"], "/api/config"))
    assert [r["name"] for r in cfg["recordings"]] == ["rec-a", "rec-b"]
    assert cfg["vendor"] is False            # the fake vendor folder has three but not three-vrm


def test_qa_entries_and_capture_view_are_defensive():
    assert S.qa_entries(None) == [] and S.qa_entries([1, None]) == []
    assert S.qa_entries([{"check": "x", "ok": False}]) == [{"check": "x", "ok": False, "value": None, "limit": None, "advice": ""}]
    v = S.capture_view({"capture_id": "c", "qa": [{"check": "blur", "ok": False}]}, None)
    assert v["advice"] == ["blur outside its limit"] and v["urls"] == {}


# ---------------------------------------------------------------------------------- capture, retake
def test_capture_sends_a_capture_request_with_the_overrides(site):
    resp = call(site["base"], "/api/capture", {"subject": "  Ada Lovelace ", "gender": "female", "body_preset": "suit_f",
                                               "generic_face": True, "helmet": False, "recording": "rec-a"})
    assert resp[0] == 200, resp
    assert js(resp)["capture_id"] == "new-1"
    (req,) = site["source"].requests
    assert req == {"cmd": "capture", "subject": "Ada Lovelace", "notes": "",
                   "overrides": {"gender": "female", "body_preset": "suit_f", "generic_face": True, "helmet": False},
                   "recording": str((site["recs"] / "rec-a").resolve())}


def test_capture_defaults_send_no_overrides(site):
    assert call(site["base"], "/api/capture", {"subject": "Ada", "gender": "", "generic_face": False, "helmet": True})[0] == 200
    assert site["source"].requests[-1] == {"cmd": "capture", "subject": "Ada", "overrides": {}, "notes": ""}


@pytest.mark.parametrize("body, words", [
    ({}, "subject"),
    ({"subject": "   "}, "subject"),
    ({"subject": "a\nb"}, "printable"),
    ({"subject": "x" * 500}, "at most"),
    ({"subject": "Ada", "gender": "other"}, "female, male"),
    ({"subject": "Ada", "helmet": "yes"}, "helmet: true or false"),
    ({"subject": "Ada", "recording": "/etc"}, "not one the console offers"),
    ({"subject": "Ada", "colour": "red"}, "unknown field"),
    (["Ada"], "JSON object"),
])
def test_bad_capture_requests_are_refused_naming_the_field(site, body, words):
    resp = call(site["base"], "/api/capture", body)
    assert resp[0] == 400 and words in js(resp)["error"], js(resp)
    assert site["source"].requests == []


def test_capture_body_must_be_json_from_this_origin(site):
    base, port = site["base"], site["port"]
    assert call(base, "/api/capture", raw=b"{not json")[0] == 400
    # a cross-site HTML form posts form-encoded data: refused before anything runs
    r = call(base, "/api/capture", raw=b"subject=Ada", headers={"Content-Type": "application/x-www-form-urlencoded"})
    assert r[0] == 415
    r = call(base, "/api/capture", {"subject": "Ada"}, headers={"Origin": "http://evil.example"})
    assert r[0] == 403 and "evil.example" in js(r)["error"]
    assert call(base, "/api/capture", {"subject": "Ada"}, headers={"Origin": f"http://127.0.0.1:{port}"})[0] == 200
    r = call(base, "/api/capture", raw=b"x" * (S.MAX_BODY_BYTES + 1))
    assert r[0] == 413
    assert call(base, "/api/nope", {"a": 1})[0] == 404
    assert len(site["source"].requests) == 1


def test_a_refused_post_does_not_poison_the_connection(site):
    import http.client

    conn = http.client.HTTPConnection("127.0.0.1", site["port"], timeout=10)
    try:
        conn.request("POST", "/api/capture", body=b"subject=Ada" * 100, headers={"Content-Type": "text/plain"})
        res = conn.getresponse()
        assert res.status == 415 and res.getheader("Connection") == "close"
        res.read()
        conn.request("GET", "/api/status")     # http.client reconnects; the next request is answered cleanly
        assert conn.getresponse().status == 200
    finally:
        conn.close()


def test_host_header_must_name_the_loopback_console(site):
    for host in ("rebound.example:80", f"rebound.example:{site['port']}", "rebound.example", f"10.0.0.2:{site['port']}"):
        r = call(site["base"], "/api/status", headers={"Host": host})
        assert r[0] == 421 and "DNS rebinding" in js(r)["error"], host
    r = call(site["base"], "/api/capture", {"subject": "Ada"}, headers={"Host": "rebound.example"})
    assert r[0] == 421 and site["source"].requests == []
    assert call(site["base"], "/api/status", headers={"Host": f"localhost:{site['port']}"})[0] == 200


def test_retake_asks_for_a_new_capture_of_the_same_subject(site):
    resp = call(site["base"], "/api/retake", {"capture_id": "cap-2"})
    assert resp[0] == 200 and js(resp)["retake_of"] == "cap-2" and js(resp)["capture_id"] == "new-1"
    (req,) = site["source"].requests
    assert req == {"cmd": "capture", "subject": "Grace", "overrides": {"gender": "female"}, "notes": "retake of cap-2",
                   "recording": str(site["recs"] / "rec-b")}


def test_retake_refuses_unknown_and_unfinished_captures(site):
    r = call(site["base"], "/api/retake", {"capture_id": "nope"})
    assert r[0] == 404 and "nope" in js(r)["error"]
    r = call(site["base"], "/api/retake", {"capture_id": "cap-3"})
    assert r[0] == 400 and "still processing" in js(r)["error"]
    assert call(site["base"], "/api/retake", {})[0] == 400
    assert site["source"].requests == []


def test_no_station_means_503_naming_the_launch_command(site):
    site["source"].running = False
    r = call(site["base"], "/api/capture", {"subject": "Ada"})
    assert r[0] == 503 and "avatarbooth launch" in js(r)["error"]
    assert call(site["base"], "/api/nodes")[0] == 503
    assert js(call(site["base"], "/api/status"))["source"] == "catalogue"


# ---------------------------------------------------------------------------------- avatars, files
def test_avatars_reads_the_index(site):
    assert js(call(site["base"], "/api/avatars"))["avatars"] == []   # before the first export
    (site["out"] / "index.json").write_text(json.dumps({"version": 1, "avatars": [
        {"capture_id": "cap-1", "subject": "Ada", "glb": "cap-1/avatar.glb", "vrm": "cap-1/avatar.vrm", "json": "cap-1/avatar.json"}]}))
    (a,) = js(call(site["base"], "/api/avatars"))["avatars"]
    assert a["urls"] == {"glb": "/out/cap-1/avatar.glb", "vrm": "/out/cap-1/avatar.vrm", "json": "/out/cap-1/avatar.json"}
    assert a["room_code"] == web.room_code("cap-1")
    (site["out"] / "index.json").write_text("{broken")
    r = call(site["base"], "/api/avatars")
    assert r[0] == 500 and "index.json" in js(r)["error"]


def test_page_static_vendor_and_out_files(site):
    base = site["base"]
    status, headers, body = call(base, "/")
    assert status == 200 and headers["Content-Type"].startswith("text/html")
    assert b'type="importmap"' in body and b"/vendor/@pixiv/three-vrm/" in body and b"https://" not in body
    for name in ("console.js", "console.css", "preview.js"):
        status, headers, body = call(base, f"/static/{name}")
        assert status == 200 and len(body) > 500
    assert call(base, "/static/console.js")[1]["Content-Type"].startswith("text/javascript")
    status, headers, body = call(base, "/vendor/three/build/three.module.js")
    assert status == 200 and b"fake" in body and headers["Content-Type"].startswith("text/javascript")
    assert call(base, "/vendor/left-pad/index.js")[0] == 404           # only the packages the page needs
    status, headers, body = call(base, "/out/cap-1/avatar.vrm")
    assert status == 200 and body == b"glTF-vrm" and headers["Content-Type"] == "model/gltf-binary"
    assert call(base, "/out/cap-1/avatar.vrm", method="HEAD")[0] == 200
    assert call(base, "/out/cap-1/avatar.vrm")[1]["Cache-Control"] == "no-cache"
    assert call(base, "/vendor/three/build/three.module.js")[1]["Cache-Control"] == "max-age=3600"


#: requests trying to leave each file route's folder (the server decodes %xx once; nothing decodes twice)
TRAVERSALS = {
    "/out/": ["../secret.txt", "%2e%2e/secret.txt", "%2E%2E%2Fsecret.txt", "cap-1/../../secret.txt", ".%2e/secret.txt",
              "/secret.txt", "{tmp}/secret.txt", "..%5csecret.txt", "cap-1", "%252e%252e/secret.txt", "cap-1/avatar.vrm%00",
              "C:/secret.txt", "", ".hidden"],
    "/static/": ["../server.py", "%2e%2e/server.py", "..%2fserver.py", "/etc/passwd", "{repo}/avatarbooth/console/server.py"],
    "/vendor/": ["three/../../secret.txt", "three/%2e%2e/%2e%2e/secret.txt", "three/../left-pad/index.js", "../secret.txt",
                 "left-pad/index.js"],
    "/api/preview/": ["..", "%2e%2e", "../secret.txt", "..%2f..%2fsecret.txt", "cap-1%2f..", "..%2fcap-1", "%00", "cap-1/x",
                      ".", "", "{tmp}", "%2fetc%2fpasswd", "cap-1%5c..", "-", "x" * 200],
}


def test_path_traversal_is_refused_on_every_file_route(site, repo_root):
    (site["tmp"] / "node_modules" / "secret.txt").write_text("not for the page")
    for route, rels in TRAVERSALS.items():
        for rel in rels:
            path = route + rel.format(tmp=site["tmp"], repo=repo_root)
            status, headers, body = raw(site, "GET", path)
            assert status == 404 and headers["Content-Type"] == "application/json", path
            assert b"not for the page" not in body and b"\xff\xd8" not in body and "error" in json.loads(body), path


def test_bad_capture_ids_are_refused_naming_the_rule(site):
    for cid in ("..", ".x", "a%20b", "%3Cscript%3E", "x" * 129):
        r = call(site["base"], f"/api/preview/{cid}")
        assert r[0] == 404 and "cannot name anything" in js(r)["error"], cid
    r = call(site["base"], "/api/retake", {"capture_id": "../../etc"})
    assert r[0] == 404 and site["source"].requests == []


def test_oversized_bodies_are_refused_before_reaching_the_station(site):
    h = {"Content-Type": "application/json"}
    r = raw(site, "POST", "/api/capture", b"{" + b" " * S.MAX_BODY_BYTES + b"}", h)
    assert r[0] == 413 and r[1]["Connection"] == "close"
    r = raw(site, "POST", "/api/capture", iter([b'{"subject": "' + b"a" * 40000, b"a" * 40000 + b'"}']), h)   # chunked
    assert r[0] == 413
    assert raw(site, "POST", "/api/capture", b"{}", {**h, "Content-Length": "99999999"})[0] == 413
    assert site["source"].requests == []


def test_cross_origin_requests_are_refused(site):
    port = site["port"]
    for origin in ("http://evil.example", f"http://evil.example:{port}", "null", f"http://127.0.0.1:{port + 1}",
                   f"https://localhost.evil.example:{port}"):
        for path, body in (("/api/capture", {"subject": "Ada"}), ("/api/retake", {"capture_id": "cap-2"})):
            r = call(site["base"], path, body, headers={"Origin": origin})
            assert r[0] == 403 and "may not change anything" in js(r)["error"], (path, origin)
    r = call(site["base"], "/api/capture", {"subject": "Ada"}, headers={"Sec-Fetch-Site": "cross-site"})
    assert r[0] == 403
    # the console has no WebSocket: a cross-origin handshake is refused by the guard before any route
    status, body = ws_handshake(site, "/api/status", headers={"Origin": "http://evil.example"})
    assert " 403 " in status and "evil.example" in json.loads(body)["error"]
    assert site["source"].requests == []


def test_non_json_bodies_are_refused(site):
    for ctype in ("application/x-www-form-urlencoded", "multipart/form-data; boundary=x", "text/plain", ""):
        r = raw(site, "POST", "/api/capture", b'{"subject": "Ada"}', {"Content-Type": ctype} if ctype else {})
        assert r[0] == 415 and "application/json" in json.loads(r[2])["error"], ctype
    assert site["source"].requests == []


# ---------------------------------------------------------------------------------- binding, token
def test_non_loopback_host_is_refused_unless_allowed(tmp_path, capsys):
    assert S.is_loopback("127.0.0.1") and S.is_loopback("localhost") and S.is_loopback("::1") and S.is_loopback("127.3.2.1")
    assert not S.is_loopback("0.0.0.0") and not S.is_loopback("192.168.1.5") and not S.is_loopback("booth.local")
    app = S.ConsoleApp(FakeSource(tmp_path), vendor_dir=tmp_path)
    with pytest.raises(web.WebError, match="--allow-remote"):
        S.console_server(app, host="0.0.0.0", port=0)
    from avatarbooth.cli import main

    assert main(["console", "--host", "0.0.0.0", "--port", "0", "--run", str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert "not a loopback address" in err and "token" in err and "--allow-remote" in err
    srv = S.console_server(app, host="0.0.0.0", port=0, allow_remote=True)   # allowed when asked for, with a token
    try:
        assert srv.token and srv.login_url.endswith(f"?token={srv.token}")
    finally:
        srv.sock.close()


@pytest.fixture
def remote_site(site):
    srv = S.console_server(site["app"], host="127.0.0.1", port=0, allow_remote=True).start()
    try:
        yield {**site, "server": srv, "port": srv.port, "base": srv.url.rstrip("/")}
    finally:
        srv.stop()


def test_allow_remote_needs_the_station_token(remote_site):
    site, srv = remote_site, remote_site["server"]
    own = {"Content-Type": "application/json", "Origin": f"http://127.0.0.1:{srv.port}"}
    for path in ("/", "/api/status", "/out/cap-1/avatar.vrm", "/api/preview/cap-1", "/static/console.js"):
        r = raw(site, "GET", path)
        assert r[0] == 401 and "token" in json.loads(r[2])["error"], path
    for bad in ({"X-Station-Token": "guess"}, {"Authorization": "Bearer " + "x" * len(srv.token)},
                {"Cookie": f"{web.token_cookie_name(srv.port)}={srv.token[:-1]}"}):
        r = raw(site, "GET", "/api/status", headers=bad)
        assert r[0] == 401 and srv.token not in r[2].decode(), bad
    assert raw(site, "GET", "/?token=guess")[0] == 401
    assert raw(site, "POST", "/api/capture", b'{"subject": "Ada"}', own)[0] == 401
    assert raw(site, "POST", f"/api/capture?token={srv.token}", b'{"subject": "Ada"}', own)[0] == 401
    assert site["source"].requests == []
    # the printed address: 303 to the page without the token, which is now a cookie
    status, headers, _ = raw(site, "GET", f"/?token={srv.token}")
    assert status == 303 and headers["Location"] == "/" and srv.token not in headers["Location"]
    jar = {"Cookie": headers["Set-Cookie"].split(";")[0]}
    status, headers, body = raw(site, "GET", "/", headers=jar)
    assert status == 200 and b'type="importmap"' in body
    assert json.loads(raw(site, "GET", "/api/status", headers=jar)[2])["captures"][0]["capture_id"] == "cap-2"
    assert raw(site, "POST", "/api/capture", b'{"subject": "Ada"}', {**own, **jar})[0] == 200
    # the token does not let another origin in
    r = raw(site, "POST", "/api/capture", b'{"subject": "Ada"}', {**own, **jar, "Origin": "http://evil.example"})
    assert r[0] == 403
    assert raw(site, "GET", "/api/nodes", headers={"X-Station-Token": srv.token})[0] == 200
    assert len(site["source"].requests) == 1


def test_cli_prints_the_token_once_and_never_logs_it(tmp_path):
    """`avatarbooth console --allow-remote` as a process: the token is in its one start line only,
    requests carrying it leave no trace on its output, SIGTERM stops it with status 0."""
    import selectors
    import signal
    import subprocess
    import sys

    from .runtime_helpers import env

    proc = subprocess.Popen([sys.executable, "-m", "avatarbooth.cli", "console", "--allow-remote", "--host", "127.0.0.1",
                             "--port", "0", "--run", str(tmp_path), "--json"], env=env(), text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    try:
        sel = selectors.DefaultSelector()
        sel.register(proc.stdout, selectors.EVENT_READ)
        assert sel.select(30), "the console printed nothing within 30 s"
        started = json.loads(proc.stdout.readline())
        token = started["login_url"].rsplit("?token=", 1)[1]
        assert started["token_required"] and token not in started["url"] and len(token) >= 32
        srv = started["port"]
        assert raw(srv, "GET", "/api/status")[0] == 401
        assert raw(srv, "GET", "/api/status?token=" + token)[0] == 303
        assert raw(srv, "GET", "/api/config", headers={"X-Station-Token": token})[0] == 200
        assert raw(srv, "GET", "/api/status?token=wrong")[0] == 401
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=15)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate(timeout=5)
    assert proc.returncode == 0, err
    assert token not in out and token not in err and "wrong" not in err


def test_cli_refuses_a_missing_recordings_folder(tmp_path, capsys):
    from avatarbooth.cli import main

    assert main(["console", "--recordings", str(tmp_path / "none"), "--port", "0"]) == 1
    assert "no such folder" in capsys.readouterr().err


# ---------------------------------------------------------------------------------- StationSource
class FakeClient:
    def __init__(self, rows, avatars):
        self.rows, self.avatars, self.calls = rows, avatars, []
        self.state = {"station": "s"}

    def request(self, which, req, timeout_s=5.0):
        self.calls.append(req)
        if req.get("ids"):
            return {"captures": [{**r, "avatar": self.avatars.get(r["capture_id"])} for r in self.rows if r["capture_id"] in req["ids"]]}
        return {"captures": [dict(r) for r in self.rows]}


def test_station_source_fetches_each_exported_avatar_once(tmp_path, monkeypatch):
    rows = [row("a"), row("b", "failed"), row("c", "processing")]
    client = FakeClient(rows, {"a": {"files": {"vrm": "/x/a.vrm"}, "height_m": 1.8}})
    src = S.StationSource(run_dir=tmp_path, out=tmp_path)
    monkeypatch.setattr(src, "client", lambda: client)
    got, source = src.captures()
    assert source == "station" and got[0]["avatar"]["height_m"] == 1.8 and got[1]["avatar"] is None
    assert client.calls[1] == {"cmd": "status", "ids": ["a"]}
    src.captures()
    assert len(client.calls) == 3                    # the second poll reuses the cached avatar


def test_station_source_falls_back_to_the_catalogue(tmp_path):
    from avatarbooth.store import Catalogue

    cat = Catalogue(tmp_path / "store" / "catalogue.sqlite")
    cat.add_capture("old-1", "Ada")
    cat.update("old-1", state="failed", stage="exporter", reason="disk full", qa=[{"check": "yaw", "ok": True}])
    cat.add_capture("old-2", "Alan")
    cat.update("old-2", state="exported")
    cat.add_avatar("old-2", "Alan", {"vrm": str(tmp_path / "out" / "old-2" / "avatar.vrm")}, 61.0, 1.75)
    cat.close()
    run = tmp_path / "run"
    run.mkdir()
    (run / "station.json").write_text(json.dumps({"station": "gone", "launcher_pid": 0, "endpoints": {},
                                                  "store": str(tmp_path / "store"), "out": str(tmp_path / "out")}))
    src = S.StationSource(run_dir=run)
    assert not src.info()["running"] and src.out_root() == tmp_path / "out"
    rows, source = src.captures()
    assert source == "catalogue"
    by = {r["capture_id"]: S.capture_view(r, src.out_root()) for r in rows}
    assert by["old-1"]["reason"] == "disk full" and by["old-1"]["qa"][0]["check"] == "yaw"
    assert by["old-2"]["urls"] == {"vrm": "/out/old-2/avatar.vrm"} and by["old-2"]["height_m"] == 1.75
    with pytest.raises(S.ConsoleError) as exc:
        src.request_capture({"cmd": "capture", "subject": "x"})
    assert exc.value.status == 503
    assert S.StationSource(run_dir=tmp_path / "nothing").captures() == ([], "none")


def test_body_presets_come_from_the_launch_file(tmp_path, repo_root):
    assert S.body_presets_of(repo_root / "launch" / "replay.yaml") == ["suit_f", "suit_m"]
    assert S.body_presets_of(tmp_path / "missing.yaml") == [] and S.body_presets_of(None) == []


# ---------------------------------------------------------------------------------- landmark preview
def test_landmark_preview_is_listed_once_it_exists_and_served_from_the_store(site):
    base = site["base"]
    by = {c["capture_id"]: c for c in js(call(base, "/api/status"))["captures"]}
    url = by["cap-1"]["preview_url"]
    assert url.startswith("/api/preview/cap-1?v=")
    assert by["cap-3"]["preview_url"] is None and by["cap-2"]["preview_url"] is None
    status, headers, body = call(base, url)
    assert status == 200 and headers["Content-Type"] == "image/jpeg" and body.startswith(b"\xff\xd8 a landmark")
    assert headers["Cache-Control"] == "no-cache"
    # the moment the landmark detector writes it, the next status names it
    (site["store"] / "cap-3" / "landmarks_preview.jpg").write_bytes(b"\xff\xd8 new")
    by = {c["capture_id"]: c for c in js(call(base, "/api/status"))["captures"]}
    assert by["cap-3"]["preview_url"].startswith("/api/preview/cap-3?v=")
    assert call(base, by["cap-3"]["preview_url"])[2] == b"\xff\xd8 new"
    # unknown captures and paths out of the capture's folder are 404 with a JSON reason
    status, _, body = call(base, "/api/preview/cap-2")
    assert status == 404 and "no landmark preview" in json.loads(body)["error"]
    for bad in ("/api/preview/", "/api/preview/..", "/api/preview/%2e%2e", "/api/preview/../secret.txt",
                "/api/preview/cap-1%2f..", "/api/preview/..%2fcap-1", "/api/preview/%00", "/api/preview/cap-1/x"):
        assert call(base, bad)[0] == 404, bad


def test_preview_file_refuses_ids_that_leave_the_store(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "landmarks_preview.jpg").write_bytes(b"x")
    (tmp_path / "landmarks_preview.jpg").write_bytes(b"y")
    assert S.preview_file(tmp_path, "a") == (tmp_path / "a" / "landmarks_preview.jpg").resolve()
    for cid in ("", ".", "..", "a/..", "../a", "a\\..", "%2e%2e", "a\x00", None):
        assert S.preview_file(tmp_path, cid) is None, cid
    assert S.preview_file(None, "a") is None and S.preview_url(None, "a") is None
    assert S.capture_view({"capture_id": "a"}, None)["preview_url"] is None
    assert S.capture_view({"capture_id": "a"}, None, tmp_path)["preview_url"].startswith("/api/preview/a?v=")
