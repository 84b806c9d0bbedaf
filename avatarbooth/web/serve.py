"""Running a Starlette app behind the :class:`~avatarbooth.web.guard.Guard` on uvicorn.

:func:`serve` binds the socket at once (so a busy port fails there, and port 0 tells its number
before serving), wraps the app in the guard for the bound address and returns a
:class:`WebServer` to run in the foreground (``serve_forever``: SIGINT and SIGTERM stop it
cleanly) or in a thread (``start``/``stop``, for tests). Uvicorn's access log is off: a URL may
carry the token, and a 500 ms poll would flood the terminal.
"""
from __future__ import annotations

import signal
import socket
import threading
import time

import uvicorn

from .guard import Guard, is_loopback, new_token
from .responses import WebError


def remote_refusal(host: str, what: str = "the server") -> str:
    return (f"--host {host} is not a loopback address. {what} shows visitors' faces and avatars, so anyone "
            f"who can reach it could see them; keep it on 127.0.0.1 (reach it through an SSH tunnel) or pass "
            f"--allow-remote, which requires the station token printed at start")


class WebServer:
    """``app`` guarded and bound to ``(host, port)``; see :func:`serve`."""

    def __init__(self, app, host: str = "127.0.0.1", port: int = 0, *, allow_remote: bool = False,
                 token: str | None = None, max_body_bytes: int = 64 * 1024, json_only: bool = True,
                 names=(), extra_origins=(), what: str = "the server"):
        host = host.strip().strip("[]")
        if not allow_remote and not is_loopback(host):
            raise WebError(400, remote_refusal(host, what))
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        self.sock = socket.socket(family, socket.SOCK_STREAM)
        try:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self.sock.bind((host, port))
            self.sock.listen(128)
        except OSError:
            self.sock.close()
            raise
        self.host, self.port = host, self.sock.getsockname()[1]
        self.token = token if token is not None else (new_token() if allow_remote else None)
        if allow_remote:
            names = (*names, socket.gethostname(), socket.gethostname() + ".local")
        self.app = Guard(app, host=host, port=self.port, token=self.token, max_body_bytes=max_body_bytes,
                         json_only=json_only, names=names, extra_origins=extra_origins)
        config = uvicorn.Config(self.app, log_config=None, access_log=False, log_level="warning", lifespan="auto",
                                ws="websockets-sansio", timeout_graceful_shutdown=2, server_header=False)
        self.server = uvicorn.Server(config)
        self.thread: threading.Thread | None = None

    @property
    def url(self) -> str:
        """``http://host:port/`` (a wildcard bind is shown as 127.0.0.1); never holds the token."""
        host = "127.0.0.1" if self.host in ("0.0.0.0", "::") else self.host
        return f"http://[{host}]:{self.port}/" if ":" in host else f"http://{host}:{self.port}/"

    @property
    def login_url(self) -> str:
        """The URL to open in a browser: ``url`` plus ``?token=...`` when a token is needed. Print it
        once to the operator's terminal; never log it."""
        return self.url + (f"?token={self.token}" if self.token else "")

    def serve_forever(self) -> None:
        """Serve in this thread until SIGINT/SIGTERM (main thread) or :meth:`stop`."""
        main = threading.current_thread() is threading.main_thread()

        def on_term(signum, frame):   # after uvicorn's clean shutdown it re-raises the signal here
            raise KeyboardInterrupt

        previous = signal.signal(signal.SIGTERM, on_term) if main else None
        try:
            self.server.run(sockets=[self.sock])
        except KeyboardInterrupt:
            pass
        finally:
            if main:
                signal.signal(signal.SIGTERM, previous)
            self.sock.close()

    def start(self, timeout_s: float = 10.0) -> "WebServer":
        """Serve in a daemon thread; returns once uvicorn listens (tests)."""
        self.thread = threading.Thread(target=self.serve_forever, name=f"web:{self.port}", daemon=True)
        self.thread.start()
        t_end = time.monotonic() + timeout_s
        while not self.server.started:
            if not self.thread.is_alive() or time.monotonic() > t_end:
                raise RuntimeError(f"the web server on port {self.port} did not start within {timeout_s:.0f} s")
            time.sleep(0.01)
        return self

    def stop(self, timeout_s: float = 5.0) -> None:
        self.server.should_exit = True
        if self.thread is not None:
            self.thread.join(timeout=timeout_s)
        self.sock.close()


def serve(app, host: str = "127.0.0.1", port: int = 0, **kw) -> WebServer:
    """``WebServer(app, host, port, **kw)``: bound, guarded, not yet serving. Keywords:
    ``allow_remote`` (False: a non-loopback host raises WebError(400)), ``token`` (default: a new
    one when ``allow_remote``, else none), ``max_body_bytes`` (64 KiB), ``json_only`` (True),
    ``names`` (more accepted Host names; with ``allow_remote`` the machine's host name and
    ``<host name>.local`` are added, and a wildcard bind accepts any IP literal), ``extra_origins`` (more accepted Origins, exact
    ``scheme://host:port``), ``what`` (how refusals name the server)."""
    return WebServer(app, host, port, **kw)


def open_for_command(prog: str, start, host: str, port: int):
    """``start()`` -> a bound server, for a command (``avatarbooth console``, ``room``): (server, 0),
    or (None, 1) after one line on stderr naming the problem (a port out of range, a refused host,
    a busy port) and what to do."""
    import sys

    if not 0 <= port <= 65535:
        sys.stderr.write(f"{prog}: --port {port}: use 0-65535 (0 picks a free port)\n")
        return None, 1
    try:
        return start(), 0
    except WebError as exc:
        sys.stderr.write(f"{prog}: {exc}\n")
    except OSError as exc:
        sys.stderr.write(f"{prog}: cannot listen on {host}:{port} ({exc.strerror or exc}); "
                         f"choose another --port (0 picks a free one)\n")
    return None, 1
