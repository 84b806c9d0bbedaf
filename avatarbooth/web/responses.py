"""JSON answers and refusals shared by the station's web servers (the console, the VR room).

Every error is ``{"error": "<what is wrong and what to do>"}`` with its HTTP status; handlers raise
:class:`WebError` and the handlers of :data:`EXCEPTION_HANDLERS` turn it (and Starlette's own 404,
405 and unexpected exceptions) into that shape, so no route can answer an HTML error page.
"""
from __future__ import annotations

import json

from starlette.exceptions import HTTPException
from starlette.requests import Request
from starlette.responses import JSONResponse


class WebError(Exception):
    """A request the server refuses: ``status`` is the HTTP code, the message says what to do."""

    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status = status


class JSON(JSONResponse):
    """A JSON response that is never cached and encodes what ``json`` cannot as ``str`` (paths)."""

    def __init__(self, content, status_code: int = 200, headers: dict | None = None):
        super().__init__(content, status_code, {"cache-control": "no-store", **(headers or {})})

    def render(self, content) -> bytes:
        return json.dumps(content, default=str, ensure_ascii=False).encode("utf-8")


def error_json(status: int, message: str, headers: dict | None = None) -> JSON:
    """``{"error": message}`` with ``status``."""
    return JSON({"error": message}, status, headers)


async def _web_error(request: Request, exc: WebError) -> JSON:
    return error_json(exc.status, str(exc))


async def _http_error(request: Request, exc: HTTPException) -> JSON:
    words = {404: f"{request.url.path}: not found", 405: f"{request.method} is not allowed on {request.url.path}"}
    return error_json(exc.status_code, words.get(exc.status_code, str(exc.detail)), dict(exc.headers or {}))


async def _unexpected(request: Request, exc: Exception) -> JSON:
    # one bad request must not stop the server; the message names the exception for the operator
    return error_json(500, f"{type(exc).__name__}: {exc}")


#: pass as ``Starlette(exception_handlers=EXCEPTION_HANDLERS)``
EXCEPTION_HANDLERS = {WebError: _web_error, HTTPException: _http_error, Exception: _unexpected}
