"""`avatarbooth room`: the VR room on an avatar folder, on its own (the station runs the Room node)."""
from __future__ import annotations

import json
import sys


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "room", help="the VR room: every avatar of OUT in a WebXR page; visitors pick theirs, speak and move",
        description="Serve the VR room (paper §6.2) for the avatars of OUT/index.json; new exports appear in "
                    "the open pages. Loopback only unless --allow-remote (then open the printed URL with its token).")
    p.add_argument("--out", metavar="DIR", help="the avatar folder (the exporter's OUT); required unless --bench")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8770, help="port (default 8770; 0 picks a free one)")
    p.add_argument("--allow-remote", action="store_true",
                   help="allow a non-loopback --host (a headset on the LAN); every page then needs the token")
    p.add_argument("--bench", action="store_true",
                   help="print frame time with 8 avatars (headless Chromium), relay latency with 4 participants "
                        "at 30 Hz and AvatarReady→standing time, on 8 demo avatars exported to a temporary folder")
    p.add_argument("--json", action="store_true", help="print one JSON object {url, ...} once listening")
    p.set_defaults(func=cmd_room)


def cmd_room(args) -> int:
    from pathlib import Path

    from avatarbooth.web.serve import open_for_command

    from .server import RoomServer

    if args.bench:
        from .bench import run_bench

        return run_bench(as_json=args.json)
    if not args.out:
        sys.stderr.write("room: give --out DIR, the exporter's avatar folder (e.g. demo/avatars)\n")
        return 1
    if not Path(args.out).is_dir():
        sys.stderr.write(f"room: --out {args.out}: no such folder; give the exporter's avatar folder\n")
        return 1
    server, code = open_for_command("room", lambda: RoomServer(Path(args.out), host=args.host, port=args.port,
                                                               allow_remote=args.allow_remote), args.host, args.port)
    if server is None:
        return code
    n = len(server.room.avatars)
    if args.json:
        print(json.dumps({"url": server.url, "host": server.host, "port": server.port, "avatars": n}), flush=True)
    else:
        print(f"room at {server.url} ({n} avatar(s) in {args.out}); Ctrl-C stops it", flush=True)
    try:
        server.serve()
    except KeyboardInterrupt:
        pass
    return 0
