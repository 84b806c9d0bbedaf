"""The operator console's web server: one static page and a JSON API over a running station,
a Starlette app served by uvicorn behind the station's guard (``avatarbooth.web``).

=====================  ===========================================================================
``GET /``              the page (``static/index.html``); ``/static/*`` its script and style
``GET /api/status``    ``{station, source, captures: [capture_view ...]}`` — from the running
                       coordinator, else from the store's catalogue (``source: "catalogue"``);
                       an exported capture's view holds its ``room_code`` for the VR room
``GET /api/nodes``     ``{nodes: [...]}`` — every process of the station with its health
``GET /api/config``    ``{recordings, body_presets, station}`` — what the capture form offers
``POST /api/capture``  ``{subject, gender?, body_preset?, generic_face?, helmet?, recording?}`` ->
                       a CaptureRequest through the coordinator (like ``avatarbooth capture``)
``POST /api/retake``   ``{capture_id}`` -> a new capture of the same subject, overrides and
                       recording (a new snapshot; ``avatarbooth reprocess`` re-runs stored data)
``GET /api/avatars``   ``OUT/index.json`` (``{avatars: []}`` before the first export), each avatar
                       with its ``urls`` and ``room_code``
``GET /api/preview/ID`` ``STORE/ID/landmarks_preview.jpg``: the best camera's face crop with its 68
                       landmarks, written by the landmark detector before it publishes (a capture's
                       ``preview_url`` in /api/status names it once it exists; 404 before)
``GET /out/<path>``    files of the avatar folder (the page's 3-D preview loads ``avatar.vrm``)
``GET /vendor/...``    three.js and @pixiv/three-vrm from ``tools/js/node_modules`` (no CDN)
=====================  ===========================================================================

The station is looked up on every request (``StationClient.find``), so the console may start
before the station and survives its restarts; the handlers that ask it run in Starlette's thread
pool. Errors are JSON ``{error}`` with a status code: 400 for a bad request, 404 for an unknown
capture or path, 503 when no station runs; the guard adds 421 (a Host that is not this console:
DNS rebinding), 403 (a POST from another origin), 401 (no or a wrong station token, only with
``--allow-remote``), 415 (a body that is not ``application/json``) and 413 (a body over 64 KiB).

The page shows visitors' faces and starts captures, so the console binds loopback by default;
``--allow-remote`` binds another address and then requires the station token, printed once at
start in the address to open (``?token=...``; the page then keeps it in a cookie). Files are
served only from the static, vendor, avatar and store folders, named by validated ids and path
segments (``avatarbooth.web.files``): ``..`` or an absolute path cannot be expressed.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

from starlette.applications import Starlette
from starlette.concurrency import run_in_threadpool
from starlette.requests import Request
from starlette.routing import Route

from avatarbooth.web import EXCEPTION_HANDLERS, JSON, WebServer, check_id, file_response, room_code, serve, serve_from, serve_vendor
from avatarbooth.web.guard import is_loopback

from .station import StationSource, catalogue_rows
from .views import (ConsoleError, PREVIEW_FILE, body_presets_of, capture_request, capture_view, out_url, preview_file,
                    preview_url, qa_entries, retake_request)

__all__ = ["ConsoleApp", "ConsoleError", "MAX_BODY_BYTES", "PREVIEW_FILE", "StationSource", "body_presets_of",
           "capture_request", "capture_view", "catalogue_rows", "console_server", "is_loopback", "make_app", "out_url",
           "preview_file", "preview_url", "qa_entries", "retake_request"]

STATIC_DIR = Path(__file__).resolve().parent / "static"
MAX_BODY_BYTES = 64 * 1024
#: npm packages the page may load, by URL prefix under /vendor/
VENDOR_PACKAGES = ("three", "@pixiv/three-vrm")
API_ROUTES = "/api/status, /api/nodes, /api/config, /api/avatars, /api/preview/<capture_id>, POST /api/capture, POST /api/retake"


class ConsoleApp:
    """What the console serves: the station source, the avatar folder, the offered recordings."""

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
    def status(self, limit: str = "50") -> dict:
        try:
            n = max(1, min(500, int(limit)))
        except ValueError:
            raise ConsoleError(400, "limit: a whole number of captures") from None
        rows, source = self.source.captures(n)
        out, store = self.source.out_root(), self.store_root()
        return {"station": self.source.info(), "source": source, "captures": [capture_view(r, out, store) for r in rows],
                "time": time.time()}

    def store_root(self) -> Path | None:
        fn = getattr(self.source, "store_root", None)
        return fn() if fn is not None else None

    def preview(self, capture_id: str) -> Path:
        """The landmark preview of ``capture_id`` (raises 404 naming why there is none)."""
        check_id(capture_id)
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
                a["urls"] = {k: u for k, u in ((k, out_url(str(out / str(a[k])), out)) for k in ("glb", "vrm", "json")
                                               if a.get(k)) if u}
                a["room_code"] = room_code(str(a["capture_id"])) if a.get("capture_id") else None
        return {**index, "out": str(out)}

    # -- files
    def vendor_file(self, rel: str):
        return serve_vendor(self.vendor_dir, rel, VENDOR_PACKAGES, "the console")

    def out_file(self, rel: str):
        out = self.source.out_root()
        if out is None:
            raise ConsoleError(404, "no avatar folder known: start the console with --out DIR or --run DIR")
        return serve_from(out, rel, what="avatar file")   # no-cache: a reprocess rewrites avatars in place


def make_app(console: ConsoleApp) -> Starlette:
    """The Starlette app of the console's routes (see the module docstring); serve it with
    :func:`console_server`, which puts the guard in front of it."""

    def api(method):
        def endpoint(request: Request):   # sync: Starlette runs it in its thread pool (it may ask the station)
            return JSON(method(request))
        return endpoint

    def post(method):
        async def endpoint(request: Request):
            raw = await request.body()    # the guard checked its type and size
            try:
                body = json.loads(raw or b"{}")
            except ValueError:
                raise ConsoleError(400, "the request body is not valid JSON") from None
            return JSON(await run_in_threadpool(method, body))
        return endpoint

    def unknown_api(request: Request):
        raise ConsoleError(404, f"no API {request.method} {request.url.path}; use {API_ROUTES}")

    def page(request: Request):
        return file_response(console.static_dir / "index.html")

    routes = [
        Route("/", page), Route("/index.html", page),
        Route("/static/{rel:path}", lambda r: serve_from(console.static_dir, r.path_params["rel"])),
        Route("/vendor/{rel:path}", lambda r: console.vendor_file(r.path_params["rel"])),
        Route("/out/{rel:path}", lambda r: console.out_file(r.path_params["rel"])),
        Route("/api/status", api(lambda r: console.status(r.query_params.get("limit", "50")))),
        Route("/api/nodes", api(lambda r: console.nodes())),
        Route("/api/config", api(lambda r: console.config())),
        Route("/api/avatars", api(lambda r: console.avatars())),
        Route("/api/preview/{capture_id}", lambda r: file_response(console.preview(r.path_params["capture_id"]))),
        Route("/api/capture", post(console.capture), methods=["POST"]),
        Route("/api/retake", post(console.retake), methods=["POST"]),
        Route("/api/{rest:path}", unknown_api, methods=["GET", "POST", "PUT", "PATCH", "DELETE"]),
    ]
    return Starlette(routes=routes, exception_handlers=EXCEPTION_HANDLERS)


def console_server(console: ConsoleApp, host: str = "127.0.0.1", port: int = 8765, allow_remote: bool = False,
                   token: str | None = None) -> WebServer:
    """The console bound to (host, port), guarded, not yet serving (``serve_forever`` or
    ``start``/``stop``); port 0 picks a free one. A non-loopback host raises ConsoleError(400)
    unless ``allow_remote``, which makes a station token (``.token``, ``.login_url``)."""
    return serve(make_app(console), host, port, allow_remote=allow_remote, token=token, max_body_bytes=MAX_BODY_BYTES,
                 what="The console")
