"""The room's request guards, one pure-ASGI middleware (written to be swapped for a shared one).

- Loopback by default: the server refuses to bind a non-loopback address without
  ``--allow-remote``, and answers only ``Host`` headers naming its loopback address (a DNS-
  rebinding page cannot talk to it).
- ``--allow-remote``: every page, API, avatar file and WebSocket needs the room's token
  (``?token=``; printed at start); the page's own script and the vendored libraries are public.
- WebSockets: a browser's ``Origin`` must be this server (a page elsewhere cannot join the room).
"""
from __future__ import annotations

import hmac
import json
import urllib.parse

from avatarbooth.console.server import allowed_host_headers, is_loopback

#: paths any client may fetch without the token (code, not people's faces)
PUBLIC_PREFIXES = ("/static/", "/vendor/")


class GuardError(Exception):
    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status = status


def check_bind(host: str, allow_remote: bool) -> None:
    """Refuse a non-loopback bind address unless ``allow_remote``."""
    if not allow_remote and not is_loopback(host):
        raise GuardError(400, f"--host {host} is not a loopback address; the room shows visitors' faces, so keep "
                              f"it on 127.0.0.1 or pass --allow-remote (then every page needs the printed token)")


def header(scope, name: bytes) -> str:
    for k, v in scope.get("headers") or []:
        if k == name:
            return v.decode("latin-1")
    return ""


def token_of(scope) -> str:
    q = urllib.parse.parse_qs(scope.get("query_string", b"").decode("latin-1"))
    return (q.get("token") or [""])[0]


class RoomGuard:
    """ASGI middleware: Host check (loopback), token (remote), Origin check (WebSockets)."""

    def __init__(self, app, *, host: str, port: int, token: str | None):
        self.app = app
        self.token = token
        self.port = port
        h = f"[{host}]" if ":" in host else host
        self.allowed_hosts = None if token else allowed_host_headers(h, port)

    def check(self, scope) -> None:
        host = header(scope, b"host").strip().lower()
        if self.allowed_hosts is not None and host not in self.allowed_hosts:
            raise GuardError(421, f"Host {host!r} is not this room's loopback address; open "
                                  f"http://{sorted(self.allowed_hosts)[0]}/")
        path = scope.get("path", "")
        if self.token and not path.startswith(PUBLIC_PREFIXES):
            if not hmac.compare_digest(token_of(scope).encode(), self.token.encode()):
                raise GuardError(403, "this room needs its token: open the address the room printed at start "
                                      "(…/?token=…)")
        if scope["type"] == "websocket":
            origin = header(scope, b"origin")
            if origin:
                netloc = urllib.parse.urlsplit(origin).netloc.lower()
                ok = netloc in self.allowed_hosts if self.allowed_hosts is not None else netloc == host
                if not ok:
                    raise GuardError(403, f"a page from {origin} may not join this room")

    async def __call__(self, scope, receive, send):
        if scope["type"] not in ("http", "websocket"):
            return await self.app(scope, receive, send)
        try:
            self.check(scope)
        except GuardError as exc:
            if scope["type"] == "websocket":
                # refuse the handshake (HTTP 403 through the websocket.http.response extension when
                # the server has it, else a plain close before accept)
                await receive()
                await send({"type": "websocket.close", "code": 1008, "reason": str(exc)[:120]})
                return
            body = json.dumps({"error": str(exc)}).encode()
            await send({"type": "http.response.start", "status": exc.status,
                        "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]})
            await send({"type": "http.response.body", "body": body})
            return
        return await self.app(scope, receive, send)
