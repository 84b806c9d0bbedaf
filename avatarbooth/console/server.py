"""The operator console's HTTP server: one static page and a JSON API over a running station.

Routes (all on one ``ThreadingHTTPServer``, bound to 127.0.0.1 unless told otherwise):

=====================  ===========================================================================
``GET /``              the page (``static/index.html``); ``/static/*`` its script and style
``GET /api/status``    ``{station, source, captures: [capture_view ...]}`` — from the running
                       coordinator, else from the store's catalogue (``source: "catalogue"``)
``GET /api/nodes``     ``{nodes: [...]}`` — every process of the station with its health
``GET /api/config``    ``{recordings, body_presets, station}`` — what the capture form offers
``POST /api/capture``  ``{subject, gender?, body_preset?, generic_face?, helmet?, recording?}`` ->
                       a CaptureRequest through the coordinator (like ``avatarbooth capture``)
``POST /api/retake``   ``{capture_id}`` -> a new capture of the same subject, overrides and
                       recording (a new snapshot; ``avatarbooth reprocess`` re-runs stored data)
``GET /api/avatars``   ``OUT/index.json`` (``{avatars: []}`` before the first export)
``GET /api/preview/ID`` ``STORE/ID/landmarks_preview.jpg``: the best camera's face crop with its 68
                       landmarks, written by the landmark detector before it publishes (a capture's
                       ``preview_url`` in /api/status names it once it exists; 404 before)
``GET /out/<path>``    files of the avatar folder (the page's 3-D preview loads ``avatar.vrm``)
``GET /vendor/...``    three.js and @pixiv/three-vrm from ``tools/js/node_modules`` (no CDN)
=====================  ===========================================================================

The station is looked up on every request (``StationClient.find``), so the console may start
before the station and survives its restarts. Errors are JSON ``{error}`` with a status code: 400
for a bad request, 404 for an unknown capture or path, 503 when no station runs.

There is no login: the page shows visitors' faces and starts captures. The server therefore
binds loopback by default, answers only requests whose ``Host`` names the loopback address it
is bound to (against DNS rebinding), and takes POSTs only as ``application/json`` from its own
origin (a cross-site form cannot post JSON without a CORS preflight, which it never grants).
"""
from __future__ import annotations

import http.server
import ipaddress
import json
import mimetypes
import os
import shutil
import socket
import sqlite3
import threading
import time
import urllib.parse
from pathlib import Path

STATIC_DIR = Path(__file__).resolve().parent / "static"
MAX_BODY_BYTES = 64 * 1024
MAX_SUBJECT_CHARS = 120
GENDERS = ("female", "male")
#: npm packages the page may load, by URL prefix under /vendor/
VENDOR_PACKAGES = ("three", "@pixiv/three-vrm")
CONTENT_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
                 ".mjs": "text/javascript; charset=utf-8", ".css": "text/css; charset=utf-8",
                 ".json": "application/json", ".glb": "model/gltf-binary", ".vrm": "model/gltf-binary",
                 ".png": "image/png", ".jpg": "image/jpeg", ".svg": "image/svg+xml", ".map": "application/json"}


class ConsoleError(Exception):
    """A request the console refuses: ``status`` is the HTTP code, the message says what to do."""

    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status = status


# ------------------------------------------------------------------------------------------ pure
def is_loopback(host: str) -> bool:
    """True for ``localhost`` and any loopback address (127.0.0.0/8, ::1)."""
    if host.strip().lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def allowed_host_headers(host: str, port: int) -> set[str]:
    """The ``Host`` header values a loopback-bound console answers (DNS-rebinding guard)."""
    names = {host, "localhost", "127.0.0.1", "[::1]"}
    return {f"{n}:{port}" for n in names} | ({n for n in names} if port == 80 else set())


def qa_entries(qa) -> list[dict]:
    """The QA advice of a capture as ``[{check, ok, value, limit, advice}]`` (DESIGN.md, QA);
    entries that are not objects are dropped, missing keys get neutral values."""
    out = []
    for q in qa or []:
        if not isinstance(q, dict):
            continue
        out.append({"check": str(q.get("check", "")), "ok": bool(q.get("ok", True)), "value": q.get("value"),
                    "limit": q.get("limit"), "advice": str(q.get("advice") or "")})
    return out


def out_url(path: str, out_root: Path | None) -> str | None:
    """``/out/<relative path>`` of a file inside the avatar folder, else None."""
    if not path or out_root is None:
        return None
    try:
        rel = Path(path).resolve().relative_to(out_root.resolve())
    except (ValueError, OSError):
        return None
    return "/out/" + urllib.parse.quote(rel.as_posix())


#: the landmark detector's preview image in a capture's store folder (nodes/landmark_detector.py)
PREVIEW_FILE = "landmarks_preview.jpg"


def preview_file(store_root: Path | None, capture_id: str) -> Path | None:
    """``STORE/<capture_id>/landmarks_preview.jpg`` when it exists (inside the store), else None;
    an id that cannot name a store folder (``/``, ``\\``, ``..``, NUL) is None too."""
    if store_root is None or not isinstance(capture_id, str) or not capture_id or capture_id in (".", ".."):
        return None
    if any(ch in capture_id for ch in "/\\\x00"):
        return None
    return safe_file(Path(store_root), f"{urllib.parse.quote(capture_id)}/{PREVIEW_FILE}")


def preview_url(store_root: Path | None, capture_id: str) -> str | None:
    """``/api/preview/<id>?v=<mtime>`` of a capture's landmark preview once it exists (the version
    changes when a reprocess rewrites it), else None."""
    path = preview_file(store_root, capture_id)
    if path is None:
        return None
    try:
        version = path.stat().st_mtime_ns
    except OSError:
        return None
    return f"/api/preview/{urllib.parse.quote(capture_id, safe='')}?v={version}"


def capture_view(row: dict, out_root: Path | None, store_root: Path | None = None) -> dict:
    """One catalogue row (the coordinator's status) as the page shows it: state, stage, reason,
    the QA advice list, the failing checks' advice, warnings, subject, files and their URLs, and
    the landmark preview's URL (None until the landmark detector wrote it into ``store_root``)."""
    avatar = row.get("avatar") or {}
    files = dict(avatar.get("files") or row.get("files") or {})
    qa = qa_entries(row.get("qa"))
    return {
        "capture_id": str(row.get("capture_id", "")),
        "subject": str(row.get("subject", "")),
        "state": str(row.get("state", "")),
        "stage": str(row.get("stage") or ""),
        "reason": str(row.get("reason") or ""),
        "qa": qa,
        "advice": [q["advice"] or f"{q['check']} outside its limit" for q in qa if not q["ok"]],
        "warnings": [str(w) for w in row.get("warnings") or []],
        "overrides": row.get("overrides") or {},
        "recording": str(row.get("recording") or ""),
        "runs": row.get("runs", 1),
        "requested_at": row.get("requested_at"),
        "updated_at": row.get("updated_at"),
        "finished_at": row.get("finished_at"),
        "files": files,
        "urls": {k: u for k, u in ((k, out_url(v, out_root)) for k, v in files.items()) if u},
        "height_m": avatar.get("height_m"),
        "ipd_mm": avatar.get("ipd_mm"),
        "preview_url": preview_url(store_root, str(row.get("capture_id", ""))),
    }


def capture_request(body: dict, recordings: list[Path]) -> dict:
    """The coordinator's ``capture`` request for a console form ``body``; raises ConsoleError(400)
    naming the bad field. ``recording`` must be one of ``recordings`` (the folders the console
    offers), so the page cannot make the station read an arbitrary path."""
    if not isinstance(body, dict):
        raise ConsoleError(400, "the request body must be a JSON object like {\"subject\": \"Ada\"}")
    unknown = sorted(set(body) - {"subject", "gender", "body_preset", "generic_face", "helmet", "recording", "notes"})
    if unknown:
        raise ConsoleError(400, f"unknown field(s) {', '.join(unknown)}; use subject, gender, body_preset, "
                                f"generic_face, helmet, recording, notes")
    subject = body.get("subject")
    if not isinstance(subject, str) or not subject.strip():
        raise ConsoleError(400, "subject: enter the visitor's name")
    subject = subject.strip()
    if len(subject) > MAX_SUBJECT_CHARS or any(ord(ch) < 32 for ch in subject):
        raise ConsoleError(400, f"subject: a name of at most {MAX_SUBJECT_CHARS} printable characters")
    overrides: dict = {}
    gender = body.get("gender") or ""
    if gender:
        if gender not in GENDERS:
            raise ConsoleError(400, f"gender: {gender!r} is not one of female, male (or leave it empty for automatic)")
        overrides["gender"] = gender
    preset = body.get("body_preset") or ""
    if preset:
        if not isinstance(preset, str) or len(preset) > 64:
            raise ConsoleError(400, "body_preset: the name of a preset of the launch file")
        overrides["body_preset"] = preset.strip()
    for key in ("generic_face", "helmet"):
        if key in body and body[key] is not None:
            if not isinstance(body[key], bool):
                raise ConsoleError(400, f"{key}: true or false")
    if body.get("generic_face"):
        overrides["generic_face"] = True
    if body.get("helmet") is False:
        overrides["helmet"] = False
    req = {"cmd": "capture", "subject": subject, "overrides": overrides, "notes": str(body.get("notes") or "")[:500]}
    rec = body.get("recording") or ""
    if rec:
        if not isinstance(rec, str):
            raise ConsoleError(400, "recording: the name of one of the offered recordings")
        by_name = {p.name: p for p in recordings}
        by_path = {str(p): p for p in recordings}
        chosen = by_name.get(rec) or by_path.get(rec)
        if chosen is None:
            raise ConsoleError(400, f"recording {rec!r} is not one the console offers "
                                    f"({', '.join(sorted(by_name)) or 'none: start the console with --recordings DIR'})")
        req["recording"] = str(chosen)
    return req


def retake_request(row: dict, note: str = "") -> dict:
    """A new capture of the subject of catalogue ``row``: same overrides and recording (DESIGN.md
    QA: a failed or badly advised capture is taken again)."""
    req = {"cmd": "capture", "subject": row["subject"], "overrides": row.get("overrides") or {},
           "notes": note or f"retake of {row['capture_id']}"}
    if row.get("recording"):
        req["recording"] = row["recording"]
    return req


def body_presets_of(launch_file: str | os.PathLike | None) -> list[str]:
    """Names of the body presets in the launch file's body_fitter params (the form offers them)."""
    if not launch_file:
        return []
    try:
        import yaml

        doc = yaml.safe_load(Path(launch_file).read_text()) or {}
    except Exception:  # noqa: BLE001 — an unreadable launch file only loses the suggestions
        return []
    for node in doc.get("nodes") or []:
        if isinstance(node, dict) and node.get("name") == "body_fitter":
            presets = (node.get("params") or {}).get("body_presets") or {}
            return sorted(str(k) for k in presets) if isinstance(presets, dict) else []
    return []


def safe_file(root: Path, rel: str) -> Path | None:
    """``root/rel`` when it is a regular file inside ``root`` (no ``..``, no absolute paths), else None."""
    rel = urllib.parse.unquote(rel)
    if not rel or "\x00" in rel:
        return None
    try:
        root_r = root.resolve()
        path = (root_r / rel.lstrip("/")).resolve()
        path.relative_to(root_r)
    except (ValueError, OSError):
        return None
    return path if path.is_file() else None


def catalogue_rows(path: Path, limit: int = 50) -> list[dict]:
    """The newest ``limit`` captures of a stopped station's catalogue, each with its ``avatar`` row,
    shaped like the coordinator's status rows; read-only (the console never writes the catalogue)."""
    from avatarbooth.store import JSON_COLUMNS

    def decode(r) -> dict:
        d = dict(r)
        for k in JSON_COLUMNS:
            if isinstance(d.get(k), str):
                try:
                    d[k] = json.loads(d[k])
                except ValueError:
                    pass
        return d

    db = sqlite3.connect(f"file:{Path(path).resolve()}?mode=ro", uri=True, timeout=2.0)
    db.row_factory = sqlite3.Row
    try:
        rows = [decode(r) for r in db.execute("SELECT * FROM captures ORDER BY requested_at DESC LIMIT ?", (int(limit),))]
        ids = [r["capture_id"] for r in rows]
        avatars = {}
        if ids:
            marks = ",".join("?" * len(ids))
            avatars = {a["capture_id"]: a for a in
                       (decode(r) for r in db.execute(f"SELECT * FROM avatars WHERE capture_id IN ({marks})", ids))}
    finally:
        db.close()
    for r in rows:
        r["avatar"] = avatars.get(r["capture_id"])
    return rows


# ------------------------------------------------------------------------------------------ station
class StationSource:
    """The console's view of a station: the running coordinator and bus when there is one, else the
    catalogue of the last known station (``--run DIR``'s station.json, or ``--store DIR``)."""

    def __init__(self, run_dir=None, store=None, out=None, timeout_s: float = 3.0):
        self.run_dir = Path(run_dir) if run_dir else None
        self.store = Path(store) if store else None
        self.out_override = Path(out) if out else None
        self.timeout_s = timeout_s
        self._avatars: dict = {}   # (capture_id, run_id) -> avatar row of an exported run
        self._lock = threading.Lock()

    # -- finding the station
    def client(self):
        from avatarbooth.runtime.client import StationClient

        return StationClient.find(self.run_dir)

    def state_file(self) -> dict:
        """station.json of the running station, else the newest one (alive or not) of ``--run DIR``
        or the default run root."""
        from avatarbooth.runtime.protocol import default_run_dir

        try:
            return self.client().state
        except RuntimeError:
            pass
        if self.run_dir is not None:
            files = [self.run_dir / "station.json"]
        else:
            root = default_run_dir()

            def mtime(f):
                try:
                    return f.stat().st_mtime
                except OSError:
                    return 0.0

            files = sorted(root.glob("*/station.json"), key=mtime, reverse=True) if root.is_dir() else []
        for f in files:
            try:
                return json.loads(f.read_text())
            except (OSError, ValueError):
                continue
        return {}

    def out_root(self) -> Path | None:
        if self.out_override is not None:
            return self.out_override
        out = self.state_file().get("out")
        return Path(out) if out else None

    def store_root(self) -> Path | None:
        if self.store is not None:
            return self.store
        st = self.state_file().get("store")
        return Path(st) if st else None

    def info(self) -> dict:
        try:
            state = self.client().state
            running, error = True, ""
        except RuntimeError as exc:
            state = self.state_file()
            running, error = False, str(exc)
        return {"running": running, "name": state.get("station", ""), "launch_file": state.get("launch_file", ""),
                "error": error}

    # -- requests
    def coordinator(self, req: dict) -> dict:
        from avatarbooth.runtime.client import StationNotRunning

        try:
            client = self.client()
        except StationNotRunning as exc:
            raise ConsoleError(503, str(exc)) from None
        try:
            rep = client.request("coordinator", req, timeout_s=self.timeout_s)
        except TimeoutError as exc:
            raise ConsoleError(503, f"{exc}; is the coordinator overloaded or stopped? (`avatarbooth nodes`)") from None
        if "error" in rep:
            raise ConsoleError(404 if "no capture" in str(rep["error"]) else 400, str(rep["error"]))
        return rep

    def captures(self, limit: int = 50) -> tuple[list[dict], str]:
        """(catalogue rows, source): "station" when the coordinator answered, else "catalogue"."""
        try:
            rows = self.coordinator({"cmd": "status", "limit": int(limit)})["captures"]
        except ConsoleError as exc:
            if exc.status != 503:
                raise
        else:
            return self.with_avatars(rows), "station"
        store = self.store_root()
        path = store / "catalogue.sqlite" if store else None
        if path is None or not path.is_file():
            return [], "none"
        try:
            return catalogue_rows(path, int(limit)), "catalogue"
        except sqlite3.Error as exc:
            raise ConsoleError(503, f"no station runs and its catalogue {path} cannot be read ({exc})") from None

    def with_avatars(self, rows: list[dict]) -> list[dict]:
        """The coordinator's list rows lack the avatar (files, height, IPD) that a single-capture
        status has: fetch it once per exported run with one ``ids`` request, then cache it."""
        cache = self._avatars
        with self._lock:
            need = [r["capture_id"] for r in rows if r.get("state") == "exported" and not r.get("avatar")
                    and (r["capture_id"], r.get("run_id")) not in cache]
        full = []
        if need:
            try:
                full = self.coordinator({"cmd": "status", "ids": need})["captures"]
            except ConsoleError:
                full = []
        with self._lock:
            for f in full:
                if f.get("avatar"):
                    cache[(f["capture_id"], f.get("run_id"))] = f["avatar"]
            for r in rows:
                if not r.get("avatar"):
                    r["avatar"] = cache.get((r["capture_id"], r.get("run_id")))
            while len(cache) > 2000:
                cache.pop(next(iter(cache)))
        return rows

    def capture_row(self, capture_id: str) -> dict:
        rows = self.coordinator({"cmd": "status", "capture_id": capture_id})["captures"]
        if not rows:
            raise ConsoleError(404, f"no capture {capture_id!r} in the catalogue")
        return rows[0]

    def nodes(self) -> list[dict]:
        """Every process with its state and health (what ``avatarbooth nodes`` prints)."""
        from avatarbooth.runtime.client import StationNotRunning

        try:
            client = self.client()
        except StationNotRunning as exc:
            raise ConsoleError(503, str(exc)) from None
        try:
            workers = client.request("ctl", {"cmd": "workers"}, timeout_s=self.timeout_s).get("workers", [])
        except TimeoutError:
            workers = []
        by_pid = {w.get("pid"): w for w in workers}
        nodes = []
        for p in client.processes():
            w = by_pid.get(p.get("pid"), {})
            state = p.get("state", "")
            if state == "ready" and w.get("state") == "busy":
                state = "busy"
            if p.get("name") != "bus" and state in ("ready", "busy") and not w:
                state = "unregistered"
            nodes.append({"name": p.get("name", ""), "replica": p.get("replica", 0), "pid": p.get("pid"), "state": state,
                          "restarts": p.get("restarts", 0), "impl": p.get("node", ""),
                          **{k: w[k] for k in ("processed", "failed", "in_flight", "last_seen_s") if k in w}})
        return nodes

    def request_capture(self, req: dict) -> dict:
        return self.coordinator(req)


# ------------------------------------------------------------------------------------------ app
class ConsoleApp:
    """What the handler serves: the station source, the avatar folder, the offered recordings."""

    def __init__(self, source, recordings_dir=None, static_dir: Path = STATIC_DIR, vendor_dir: Path | None = None):
        self.source = source
        self.recordings_dir = Path(recordings_dir) if recordings_dir else None
        self.static_dir = Path(static_dir)
        if vendor_dir is None:
            from avatarbooth.gltf.validate import js_tools_dir

            vendor_dir = js_tools_dir() / "node_modules"
        self.vendor_dir = Path(vendor_dir)

    def recordings(self) -> list[Path]:
        if self.recordings_dir is None or not self.recordings_dir.is_dir():
            return []
        from avatarbooth.recording import list_captures

        return [Path(p).resolve() for p in list_captures(self.recordings_dir)]

    # -- API
    def status(self, query: dict) -> dict:
        try:
            limit = max(1, min(500, int(query.get("limit", ["50"])[0])))
        except ValueError:
            raise ConsoleError(400, "limit: a whole number of captures") from None
        rows, source = self.source.captures(limit)
        out, store = self.source.out_root(), self.store_root()
        return {"station": self.source.info(), "source": source, "captures": [capture_view(r, out, store) for r in rows],
                "time": time.time()}

    def store_root(self) -> Path | None:
        fn = getattr(self.source, "store_root", None)
        return fn() if fn is not None else None

    def preview(self, capture_id: str) -> Path:
        """The landmark preview of ``capture_id`` (raises 404 naming why there is none)."""
        store = self.store_root()
        if store is None:
            raise ConsoleError(404, "no capture store known: start the console with --store DIR or --run DIR")
        path = preview_file(store, capture_id)
        if path is None:
            raise ConsoleError(404, f"no landmark preview for capture {capture_id!r} (yet): it appears once the "
                                    f"landmark detector has checked its photos")
        return path

    def nodes(self) -> dict:
        return {"nodes": self.source.nodes()}

    def config(self) -> dict:
        info = self.source.info()
        return {"station": info, "body_presets": body_presets_of(info.get("launch_file")),
                "recordings": [{"name": p.name, "path": str(p)} for p in self.recordings()],
                "vendor": all((self.vendor_dir / pkg).is_dir() for pkg in VENDOR_PACKAGES)}

    def capture(self, body) -> dict:
        return self.source.request_capture(capture_request(body, self.recordings()))

    def retake(self, body) -> dict:
        if not isinstance(body, dict) or not isinstance(body.get("capture_id"), str) or not body["capture_id"]:
            raise ConsoleError(400, "retake needs {\"capture_id\": \"...\"} of a capture in the queue")
        row = self.source.capture_row(body["capture_id"])
        if row.get("state") not in ("exported", "failed"):
            raise ConsoleError(400, f"capture {row['capture_id']} is still {row.get('state')}; wait for it to finish")
        rep = self.source.request_capture(retake_request(row))
        return {**rep, "retake_of": row["capture_id"]}

    def avatars(self) -> dict:
        out = self.source.out_root()
        if out is None:
            return {"avatars": [], "out": None}
        from avatarbooth.avatars import read_index

        try:
            index = read_index(out)
        except FileNotFoundError:
            return {"avatars": [], "out": str(out)}
        except ValueError as exc:
            raise ConsoleError(500, str(exc)) from None
        for a in index["avatars"]:
            if isinstance(a, dict):
                a["urls"] = {k: "/out/" + urllib.parse.quote(str(a[k])) for k in ("glb", "vrm", "json") if a.get(k)}
        return {**index, "out": str(out)}

    # -- files
    def static_path(self, path: str) -> Path | None:
        if path in ("/", "/index.html"):
            return self.static_dir / "index.html"
        if path.startswith("/static/"):
            return safe_file(self.static_dir, path[len("/static/"):])
        if path.startswith("/vendor/"):
            rel = path[len("/vendor/"):]
            if not any(rel.startswith(pkg + "/") for pkg in VENDOR_PACKAGES):
                return None
            return safe_file(self.vendor_dir, rel)
        if path.startswith("/out/"):
            out = self.source.out_root()
            return safe_file(out, path[len("/out/"):]) if out is not None else None
        return None


def make_handler(app: ConsoleApp, allowed_hosts: set[str] | None):
    """The request handler class bound to ``app``; ``allowed_hosts`` None = any Host header."""

    class Handler(http.server.BaseHTTPRequestHandler):
        server_version = "avatarbooth-console"
        protocol_version = "HTTP/1.1"

        def log_message(self, fmt, *args):  # quiet: a 500 ms poll would flood the terminal
            pass

        # -- responses
        def send_json(self, obj, status: int = 200):
            data = json.dumps(obj, default=str).encode()
            self.send_response(status)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(data)))
            self.send_header("Cache-Control", "no-store")
            if status >= 400 and self.command == "POST":
                # a refused POST's body may still be unread: end the keep-alive connection
                self.send_header("Connection", "close")
                self.close_connection = True
            self.end_headers()
            if self.command != "HEAD":
                self.wfile.write(data)

        def send_file(self, path: Path):
            ctype = CONTENT_TYPES.get(path.suffix.lower()) or mimetypes.guess_type(path.name)[0] or "application/octet-stream"
            size = path.stat().st_size
            self.send_response(200)
            self.send_header("Content-Type", ctype)
            self.send_header("Content-Length", str(size))
            # avatars are rewritten in place by a reprocess; vendor files never change
            self.send_header("Cache-Control", "max-age=3600" if "/vendor/" in self.path else "no-cache")
            self.send_header("X-Content-Type-Options", "nosniff")
            self.end_headers()
            if self.command != "HEAD":
                with open(path, "rb") as fh:
                    shutil.copyfileobj(fh, self.wfile)

        def host_ok(self) -> bool:
            if allowed_hosts is None:
                return True
            host = (self.headers.get("Host") or "").strip().lower()
            if host in allowed_hosts:
                return True
            self.send_json({"error": f"Host {host!r} is not this console's loopback address; open "
                                     f"http://{sorted(allowed_hosts)[0]}/"}, 421)
            return False

        # -- methods
        def do_HEAD(self):
            self.do_GET()

        def do_GET(self):
            if not self.host_ok():
                return
            url = urllib.parse.urlsplit(self.path)
            query = urllib.parse.parse_qs(url.query)
            routes = {"/api/status": lambda: app.status(query), "/api/nodes": app.nodes,
                      "/api/config": app.config, "/api/avatars": app.avatars}
            try:
                if url.path in routes:
                    return self.send_json(routes[url.path]())
                if url.path.startswith("/api/preview/"):
                    return self.send_file(app.preview(urllib.parse.unquote(url.path[len("/api/preview/"):])))
                if url.path.startswith("/api/"):
                    raise ConsoleError(404, f"no API {url.path}; use /api/status, /api/nodes, /api/config, /api/avatars, "
                                            f"/api/preview/<capture_id>")
                path = app.static_path(url.path)
                if path is None or not path.is_file():
                    raise ConsoleError(404, f"{url.path}: not found")
                return self.send_file(path)
            except ConsoleError as exc:
                return self.send_json({"error": str(exc)}, exc.status)
            except (BrokenPipeError, ConnectionResetError):
                return None
            except Exception as exc:  # noqa: BLE001 — one bad request must not stop the console
                return self.send_json({"error": f"{type(exc).__name__}: {exc}"}, 500)

        def do_POST(self):
            if not self.host_ok():
                return
            url = urllib.parse.urlsplit(self.path)
            routes = {"/api/capture": app.capture, "/api/retake": app.retake}
            try:
                if url.path not in routes:
                    raise ConsoleError(404, f"no API POST {url.path}; use /api/capture or /api/retake")
                ctype = (self.headers.get("Content-Type") or "").split(";")[0].strip().lower()
                if ctype != "application/json":
                    raise ConsoleError(415, "send the request as application/json")
                origin = self.headers.get("Origin")
                if origin and allowed_hosts is not None and urllib.parse.urlsplit(origin).netloc.lower() not in allowed_hosts:
                    raise ConsoleError(403, f"a page from {origin} may not start captures on this console")
                try:
                    length = int(self.headers.get("Content-Length") or 0)
                except ValueError:
                    raise ConsoleError(400, "bad Content-Length") from None
                if length > MAX_BODY_BYTES:
                    raise ConsoleError(413, f"request body over {MAX_BODY_BYTES} bytes")
                raw = self.rfile.read(length) if length else b""
                try:
                    body = json.loads(raw or b"{}")
                except ValueError:
                    raise ConsoleError(400, "the request body is not valid JSON") from None
                return self.send_json(routes[url.path](body))
            except ConsoleError as exc:
                return self.send_json({"error": str(exc)}, exc.status)
            except (BrokenPipeError, ConnectionResetError):
                return None
            except Exception as exc:  # noqa: BLE001
                return self.send_json({"error": f"{type(exc).__name__}: {exc}"}, 500)

    return Handler


class ConsoleServer:
    """A ``ThreadingHTTPServer`` for ``app`` on (host, port); port 0 picks a free one.

    ``allow_remote`` False (the default) refuses a non-loopback host and checks Host headers."""

    def __init__(self, app: ConsoleApp, host: str = "127.0.0.1", port: int = 8765, allow_remote: bool = False):
        if not allow_remote and not is_loopback(host):
            raise ConsoleError(400, f"--host {host} is not a loopback address. The console has no login, shows "
                                    f"visitors' faces and avatars and starts captures, so anyone who can reach it "
                                    f"could do the same; keep it on 127.0.0.1 (reach it through an SSH tunnel) or "
                                    f"pass --allow-remote on a network you trust")
        self.app = app
        server_cls = http.server.ThreadingHTTPServer
        if ":" in host:   # an IPv6 literal such as ::1
            server_cls = type("ThreadingHTTPServer6", (server_cls,), {"address_family": socket.AF_INET6})
        self.httpd = server_cls((host.strip("[]"), port), None)  # the handler is set below, once the port is known
        self.httpd.daemon_threads = True
        self.port = self.httpd.server_address[1]
        self.host = host.strip("[]")
        allowed = None if allow_remote else allowed_host_headers(f"[{self.host}]" if ":" in self.host else self.host, self.port)
        self.httpd.RequestHandlerClass = make_handler(app, allowed)
        self.thread: threading.Thread | None = None

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/"

    def serve_forever(self):
        self.httpd.serve_forever(poll_interval=0.2)

    def start(self) -> "ConsoleServer":
        """Serve in a daemon thread (tests)."""
        self.thread = threading.Thread(target=self.serve_forever, name="console", daemon=True)
        self.thread.start()
        return self

    def stop(self):
        self.httpd.shutdown()
        self.httpd.server_close()
        if self.thread is not None:
            self.thread.join(timeout=5)
