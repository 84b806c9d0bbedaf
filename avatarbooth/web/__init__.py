"""The station's web plumbing, shared by the operator console and the VR room (Starlette + uvicorn).

A server is a plain Starlette app plus one call::

    from starlette.applications import Starlette
    from starlette.routing import Route
    from avatarbooth.web import EXCEPTION_HANDLERS, JSON, WebError, check_id, serve, serve_from

    async def avatar(request):
        cid = check_id(request.path_params["capture_id"])          # 404 unless a valid id
        return serve_from(out_root, [cid, "avatar.vrm"])             # 404 unless a file inside out_root

    app = Starlette(routes=[Route("/avatar/{capture_id}", avatar)], exception_handlers=EXCEPTION_HANDLERS)
    server = serve(app, "127.0.0.1", 0, allow_remote=False)         # bound now; .port, .url, .token
    print(server.login_url)                                          # once; holds the token if any
    server.serve_forever()        # or server.start() ... server.stop() in a test

What each piece does:

- :func:`serve` / :class:`WebServer` (``serve.py``): binds loopback unless ``allow_remote`` (then
  a per-station token is made unless one is given), wraps the app in the :class:`Guard`, runs
  uvicorn without access log, in the foreground (SIGINT/SIGTERM stop it) or in a thread.
- :class:`Guard` (``guard.py``): Host check against DNS rebinding (421), Origin check on
  POST/PUT/PATCH/DELETE and WebSocket handshakes (403), the token when set (401; header
  ``X-Station-Token``/``Authorization: Bearer``, cookie ``avatarbooth_token_<port>`` set by the
  303 answering a page load with ``?token=``, or ``?token=`` on a GET or WebSocket handshake),
  JSON-only bodies (415), body size limit (413). Read its docstring for the exact rules.
- :func:`check_id`, :func:`safe_path`, :func:`serve_from` (``files.py``): files only from a
  given root, named by ids and segments that cannot express ``..`` or an absolute path.
- :class:`WebError`, :class:`JSON`, :data:`EXCEPTION_HANDLERS` (``responses.py``): every error
  is ``{"error": "..."}`` with its status; API answers are ``no-store``.
- :func:`room_code` (``room_code.py``): the 6-character code of a capture that the console shows
  and the room accepts; :func:`parse_room_code` normalises what a visitor typed.
"""
from .files import CONTENT_TYPES, check_id, file_response, safe_path, segments, serve_from, serve_vendor, valid_id
from .guard import Guard, HostRule, is_loopback, new_token, token_cookie_name
from .responses import EXCEPTION_HANDLERS, JSON, WebError, error_json
from .room_code import parse_room_code, room_code
from .serve import WebServer, serve

__all__ = ["CONTENT_TYPES", "EXCEPTION_HANDLERS", "Guard", "HostRule", "JSON", "WebError", "WebServer", "check_id",
           "error_json", "file_response", "is_loopback", "new_token", "parse_room_code", "room_code", "safe_path", "serve_vendor",
           "segments", "serve", "serve_from", "token_cookie_name", "valid_id"]
