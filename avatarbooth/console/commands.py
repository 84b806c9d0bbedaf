"""`avatarbooth console`: the operator console in the browser (DESIGN.md, "Next")."""
from __future__ import annotations

import json
import sys


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "console", help="the operator console: a web page to capture, watch the queue and QA advice, retake and preview avatars",
        description="Serve the operator console (one page and a JSON API) for a running station. It binds "
                    "127.0.0.1 by default; open the printed address in a browser on this machine. With "
                    "--allow-remote it needs the station token, printed once in that address.")
    p.add_argument("--run", metavar="DIR", help="run directory of the station (default: the running one)")
    p.add_argument("--out", metavar="DIR", help="avatar output folder (default: the station's)")
    p.add_argument("--store", metavar="DIR", help="capture store whose catalogue is shown when no station runs (default: the station's)")
    p.add_argument("--recordings", metavar="DIR", help="capture folders the form offers to replay (a replay station needs one per capture)")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8765, help="port (default 8765; 0 picks a free one)")
    p.add_argument("--allow-remote", action="store_true",
                   help="allow a non-loopback --host; every request then needs the station token printed at start "
                        "(open the printed address once: the page keeps it in a cookie)")
    p.add_argument("--json", action="store_true", help="print one JSON object {url, login_url, ...} once listening")
    p.set_defaults(func=cmd_console)


def cmd_console(args) -> int:
    from pathlib import Path

    from avatarbooth.web.serve import open_for_command

    from .server import ConsoleApp, StationSource, console_server

    if args.recordings and not Path(args.recordings).is_dir():
        sys.stderr.write(f"console: --recordings {args.recordings}: no such folder\n")
        return 1
    app = ConsoleApp(StationSource(run_dir=args.run, store=args.store, out=args.out), recordings_dir=args.recordings)
    server, code = open_for_command("console", lambda: console_server(app, host=args.host, port=args.port,
                                                                       allow_remote=args.allow_remote),
                                    args.host, args.port)
    if server is None:
        return code
    info = app.source.info()
    # the only place the token is shown: once, to the operator who started the console
    rep = {"url": server.url, "login_url": server.login_url, "host": server.host, "port": server.port,
           "token_required": server.token is not None, "station": info, "out": str(app.source.out_root() or ""),
           "recordings": len(app.recordings())}
    if args.json:
        print(json.dumps(rep), flush=True)
    else:
        where = f"station {info['name'] or '?'}" if info["running"] else "no station running yet (the page waits for one)"
        print(f"console at {server.login_url} ({where}); Ctrl-C stops it", flush=True)
        if server.token:
            print("open that address once in each browser (it holds the station token; keep it private)", flush=True)
    server.serve_forever()   # until Ctrl-C or SIGTERM
    return 0
