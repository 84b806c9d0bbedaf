"""The ASGI guard in front of every station web server: who may ask, and what.

Checks, in this order, on every HTTP request and WebSocket handshake (a refusal is JSON
``{"error"}``; a refused WebSocket gets the same answer as an HTTP denial response):

1. **Host** (421): the ``Host`` header must name the address the server is bound to, with its
   port (see :class:`HostRule`). A page of ``evil.example`` whose DNS is re-pointed at 127.0.0.1
   (DNS rebinding) sends ``Host: evil.example`` and is refused.
2. **Origin** (403): on POST/PUT/PATCH/DELETE and on every WebSocket handshake, an ``Origin``
   header must name this server (same scheme-less host rule and port) or one of
   ``extra_origins``; ``Origin: null`` and ``Sec-Fetch-Site: cross-site`` are refused. A request
   with no ``Origin`` comes from a non-browser client (browsers send it on every such request),
   which a hostile page cannot drive, so it passes this check.
3. **Token** (401), only when a ``token`` is set (``serve(..., allow_remote=True)`` always sets
   one): it is taken from, in this order, the header ``X-Station-Token: T`` or
   ``Authorization: Bearer T``; the cookie ``avatarbooth_token_<port>``; or the query parameter
   ``?token=T`` — the latter only on a GET/HEAD or WebSocket handshake. A GET/HEAD that
   brings a right token in its query is answered ``303`` to the same URL without it, setting the
   cookie (``HttpOnly; SameSite=Strict; Path=/``), so the page and its scripts then
   authenticate by cookie and the token leaves the address bar and history. Tokens are compared
   in constant time and never appear in an answer or a log line.
4. **Content type** (415), when ``json_only``: a POST/PUT/PATCH body must be
   ``application/json`` (an HTML form cannot send that cross-site without a CORS preflight,
   which is never granted).
5. **Body size** (413): a ``Content-Length`` over ``max_body_bytes`` is refused before reading;
   a chunked body is read up to the limit and refused when it passes it. The application gets
   the whole buffered body.

Every answer also carries ``X-Content-Type-Options: nosniff``, ``Referrer-Policy: no-referrer``
(a token in a URL never leaks to another site) and ``X-Frame-Options: DENY``. Refused requests
with a body are answered ``Connection: close`` (the unread body must not be taken for the next
request).
"""
from __future__ import annotations

import hmac
import ipaddress
import secrets
import urllib.parse
from dataclasses import dataclass, field

from .responses import error_json

STATE_CHANGING = frozenset({"POST", "PUT", "PATCH", "DELETE"})
WITH_BODY = frozenset({"POST", "PUT", "PATCH"})
TOKEN_HEADER = "x-station-token"
TOKEN_QUERY = "token"
SECURITY_HEADERS = [(b"x-content-type-options", b"nosniff"), (b"referrer-policy", b"no-referrer"),
                    (b"x-frame-options", b"DENY")]


def new_token() -> str:
    """A fresh per-station token: 32 URL-safe characters (192 random bits)."""
    return secrets.token_urlsafe(24)


def token_cookie_name(port: int) -> str:
    """The cookie holding the token; named by port because cookies are shared across ports."""
    return f"avatarbooth_token_{int(port)}"


def is_loopback(host: str) -> bool:
    """True for ``localhost`` and any loopback address (127.0.0.0/8, ::1)."""
    if host.strip().lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip().strip("[]")).is_loopback
    except ValueError:
        return False


def _ip(text: str):
    try:
        return ipaddress.ip_address(text.strip("[]"))
    except ValueError:
        return None


def split_host(value: str) -> tuple[str, int | None] | None:
    """``("name", port)`` of a ``Host`` header or an Origin's authority (``None`` port when
    absent); IPv6 literals lose their brackets; None when it cannot be parsed."""
    value = value.strip().lower()
    if not value or any(c in value for c in "/@\\ \t"):
        return None
    if value.startswith("["):
        end = value.find("]")
        if end < 0:
            return None
        name, rest = value[1:end], value[end + 1:]
        if _ip(name) is None:
            return None
    else:
        name, sep, port = value.partition(":")
        rest = ":" + port if sep else ""
    if not rest:
        return name, None
    if not rest.startswith(":") or not rest[1:].isdigit() or len(rest) > 6:
        return None
    return name, int(rest[1:])


@dataclass(frozen=True)
class HostRule:
    """Which ``Host`` header values a server bound to ``(host, port)`` answers.

    Bound to a loopback address: ``localhost``, ``127.0.0.1``, ``[::1]`` and the bound address.
    Bound to another address (``allow_remote``): that address, the loopback names and ``names``
    (e.g. the machine's host name). Bound to a wildcard (``0.0.0.0``, ``::``): any IP literal
    as well — a rebinding page always sends its own domain name, never an IP literal. The port
    must be the bound one (omitted only when it is 80)."""

    host: str
    port: int
    names: frozenset = field(default_factory=frozenset)

    def accepted_names(self) -> set[str]:
        return {self.host.strip("[]").lower(), "localhost", "127.0.0.1", "::1", *(n.lower() for n in self.names)}

    def allows(self, value: str) -> bool:
        parsed = split_host(value)
        if parsed is None:
            return False
        name, port = parsed
        if (port if port is not None else 80) != self.port:
            return False
        if name in self.accepted_names():
            return True
        bound = _ip(self.host)
        return bound is not None and bound.is_unspecified and _ip(name) is not None

    def example(self) -> str:
        host = self.host.strip("[]")
        if _ip(host) is not None and _ip(host).is_unspecified:
            host = "127.0.0.1"
        return f"[{host}]:{self.port}" if ":" in host else f"{host}:{self.port}"


class Guard:
    """ASGI middleware applying the checks of this module's docstring to ``app``."""

    def __init__(self, app, *, host: str, port: int, token: str | None = None, max_body_bytes: int = 64 * 1024,
                 json_only: bool = True, names=(), extra_origins=()):
        self.app = app
        self.rule = HostRule(host, int(port), frozenset(names))
        self.token = token
        self.max_body_bytes = int(max_body_bytes)
        self.json_only = json_only
        self.extra_origins = frozenset(o.rstrip("/").lower() for o in extra_origins)
        self.cookie = token_cookie_name(port)

    # -- checks: each returns None when the request passes, else (status, message)
    def check_host(self, headers: dict) -> tuple[int, str] | None:
        host = headers.get("host", "")
        if self.rule.allows(host):
            return None
        return 421, (f"Host {host!r} is not this server's address; open http://{self.rule.example()}/ "
                     f"(other names are refused against DNS rebinding)")

    def check_origin(self, headers: dict) -> tuple[int, str] | None:
        if headers.get("sec-fetch-site", "") == "cross-site":
            return 403, "a page of another site may not change anything here"
        origin = headers.get("origin")
        if origin is None:
            return None
        parts = urllib.parse.urlsplit(origin)
        ok = (origin.rstrip("/").lower() in self.extra_origins
              or (parts.scheme in ("http", "https") and self.rule.allows(parts.netloc)))
        return None if ok else (403, f"a page from {origin} may not change anything here; use this server's own page")

    def presented_token(self, scope, headers: dict, query: dict) -> tuple[str | None, str]:
        """(token, where it came from: header, cookie, query or '')."""
        if TOKEN_HEADER in headers:
            return headers[TOKEN_HEADER], "header"
        auth = headers.get("authorization", "")
        if auth[:7].lower() == "bearer ":
            return auth[7:].strip(), "header"
        for part in headers.get("cookie", "").split(";"):
            name, _, value = part.strip().partition("=")
            if name == self.cookie:
                return value, "cookie"
        method = scope.get("method", "GET")
        if TOKEN_QUERY in query and (scope["type"] == "websocket" or method in ("GET", "HEAD")):
            return query[TOKEN_QUERY][0], "query"
        return None, ""

    def check_token(self, scope, headers: dict, query: dict) -> tuple[tuple[int, str] | None, str]:
        if self.token is None:
            return None, ""
        given, where = self.presented_token(scope, headers, query)
        if given is None:
            return (401, "this station needs its token: open the address the server printed when it "
                         "started (it ends in ?token=...), or send the X-Station-Token header"), ""
        if not hmac.compare_digest(given.encode(), self.token.encode()):
            return (401, f"the token from the {where} is not this station's; use the one printed at its start"), ""
        return None, where

    def check_body_headers(self, method: str, headers: dict) -> tuple[int, str] | None:
        if self.json_only and method in WITH_BODY:
            ctype = headers.get("content-type", "").split(";")[0].strip().lower()
            if ctype != "application/json":
                return 415, "send the request body as application/json"
        length = headers.get("content-length")
        if length is not None:
            if not length.strip().isdigit():
                return 400, "bad Content-Length"
            if int(length) > self.max_body_bytes:
                return 413, f"request body over {self.max_body_bytes} bytes"
        return None

    # -- ASGI
    async def __call__(self, scope, receive, send):
        if scope["type"] not in ("http", "websocket"):
            return await self.app(scope, receive, send)
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", [])}
        query = urllib.parse.parse_qs(scope.get("query_string", b"").decode("latin-1"))
        method = scope.get("method", "GET") if scope["type"] == "http" else "WEBSOCKET"
        refusal = self.check_host(headers)
        if refusal is None and (method in STATE_CHANGING or method == "WEBSOCKET"):
            refusal = self.check_origin(headers)
        where = ""
        if refusal is None:
            refusal, where = self.check_token(scope, headers, query)
        if refusal is None and scope["type"] == "http":
            refusal = self.check_body_headers(method, headers)
        if refusal is not None:
            return await self.refuse(scope, send, *refusal, close=method in WITH_BODY)
        if scope["type"] == "websocket":
            return await self.app(scope, receive, send)
        if where == "query":
            return await self.login_redirect(scope, send, query)
        if method in WITH_BODY or "transfer-encoding" in headers:
            body = await self.read_body(receive)
            if body is None:
                return await self.refuse(scope, send, 413, f"request body over {self.max_body_bytes} bytes", close=True)
            receive = self.replay(body, receive)
        return await self.app(scope, receive, self.with_headers(send))

    async def read_body(self, receive) -> bytes | None:
        """The whole request body, or None once it passes ``max_body_bytes``."""
        chunks, size = [], 0
        while True:
            message = await receive()
            if message["type"] == "http.disconnect":
                break
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > self.max_body_bytes:
                return None
            chunks.append(chunk)
            if not message.get("more_body", False):
                break
        return b"".join(chunks)

    @staticmethod
    def replay(body: bytes, receive):
        sent = False

        async def again():
            nonlocal sent
            if not sent:
                sent = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()   # the disconnect, once the client goes
        return again

    @staticmethod
    def with_headers(send):
        async def wrapped(message):
            if message["type"] == "http.response.start":
                have = {k.lower() for k, _ in message.get("headers", [])}
                message = {**message, "headers": [*message.get("headers", []),
                                                  *(h for h in SECURITY_HEADERS if h[0] not in have)]}
            await send(message)
        return wrapped

    async def refuse(self, scope, send, status: int, message: str, close: bool = False):
        response = error_json(status, message, {"connection": "close"} if close else None)
        if scope["type"] == "websocket":
            if "websocket.http.response" in scope.get("extensions", {}):
                return await response(scope, None, send)   # Starlette sends it as the denial extension
            return await send({"type": "websocket.close", "code": 1008})
        return await response(scope, None, self.with_headers(send))

    async def login_redirect(self, scope, send, query: dict):
        rest = urllib.parse.urlencode([(k, v) for k, vs in query.items() if k != TOKEN_QUERY for v in vs])
        target = urllib.parse.quote(scope.get("root_path", "") + scope["path"]) + (f"?{rest}" if rest else "")
        cookie = f"{self.cookie}={self.token}; HttpOnly; SameSite=Strict; Path=/"
        await send({"type": "http.response.start", "status": 303,
                    "headers": [(b"location", target.encode("latin-1")), (b"set-cookie", cookie.encode("latin-1")),
                                (b"cache-control", b"no-store"), (b"content-length", b"0"), *SECURITY_HEADERS]})
        await send({"type": "http.response.body", "body": b""})
