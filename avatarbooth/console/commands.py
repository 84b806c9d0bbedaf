"""`avatarbooth console`: the operator console in the browser (DESIGN.md, "Next")."""
from __future__ import annotations

import json
import sys


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "console", help="the operator console: a web page to capture, watch the queue and QA advice, retake and preview avatars",
        description="Serve the operator console (one page and a JSON API) for a running station. It binds "
                    "127.0.0.1 by default; open the printed address in a browser on this machine.")
    p.add_argument("--run", metavar="DIR", help="run directory of the station (default: the running one)")
    p.add_argument("--out", metavar="DIR", help="avatar output folder (default: the station's)")
    p.add_argument("--store", metavar="DIR", help="capture store whose catalogue is shown when no station runs (default: the station's)")
    p.add_argument("--recordings", metavar="DIR", help="capture folders the form offers to replay (a replay station needs one per capture)")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8765, help="port (default 8765; 0 picks a free one)")
    p.add_argument("--allow-remote", action="store_true",
                   help="allow a non-loopback --host (no login: anyone who reaches it sees visitors and starts captures)")
    p.add_argument("--json", action="store_true", help="print one JSON object {url, ...} once listening")
    p.set_defaults(func=cmd_console)


def cmd_console(args) -> int:
    from pathlib import Path

    from .server import ConsoleApp, ConsoleError, ConsoleServer, StationSource

    if args.recordings and not Path(args.recordings).is_dir():
        sys.stderr.write(f"console: --recordings {args.recordings}: no such folder\n")
        return 1
    if not 0 <= args.port <= 65535:
        sys.stderr.write(f"console: --port {args.port}: use 0-65535 (0 picks a free port)\n")
        return 1
    app = ConsoleApp(StationSource(run_dir=args.run, store=args.store, out=args.out), recordings_dir=args.recordings)
    try:
        server = ConsoleServer(app, host=args.host, port=args.port, allow_remote=args.allow_remote)
    except ConsoleError as exc:
        sys.stderr.write(f"console: {exc}\n")
        return 1
    except OSError as exc:
        sys.stderr.write(f"console: cannot listen on {args.host}:{args.port} ({exc.strerror or exc}); "
                         f"choose another --port (0 picks a free one)\n")
        return 1
    info = app.source.info()
    rep = {"url": server.url, "host": server.host, "port": server.port, "station": info,
           "out": str(app.source.out_root() or ""), "recordings": len(app.recordings())}
    if args.json:
        print(json.dumps(rep), flush=True)
    else:
        where = f"station {info['name'] or '?'}" if info["running"] else "no station running yet (the page waits for one)"
        print(f"console at {server.url} ({where}); Ctrl-C stops it", flush=True)
    import signal

    def on_term(signum, frame):   # SIGTERM stops the console like Ctrl-C
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, on_term)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.httpd.server_close()
    return 0
