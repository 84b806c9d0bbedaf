"""The Room node: serves the VR room and pushes every AvatarReady to the open pages (paper §6.2:
"upon completion of processing, the avatars were automatically loaded into the application").

Params: ``out`` (the avatar folder the exporter writes; default "out"), ``host`` (127.0.0.1),
``port`` (8770; 0 picks one), ``allow_remote`` (false; true needs the printed token in the URL).
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from avatarbooth.runtime.node import Node, StageFailure


def entry_from_ready(msg, out: Path, capture_id: str, make: bool = True) -> dict:
    """The room's avatar entry for one AvatarReady: its files must lie inside ``out`` (the folder
    the room serves); subject and IPD come from the message, the export time from avatar.json;
    ``make``: make the room's copy now (else it is only promised, see server.avatar_entry)."""
    from .server import avatar_entry

    files = dict(msg.files or {})
    vrm = files.get("vrm")
    if not vrm:
        raise StageFailure(f"capture {capture_id}: AvatarReady names no .vrm; the room shows VRM avatars")
    try:
        rel = Path(vrm).resolve().relative_to(out.resolve())
    except ValueError:
        raise StageFailure(f"capture {capture_id}: {vrm} is outside the room's folder {out}; give the room "
                           f"node the exporter's out_dir") from None
    exported_at = ""
    if files.get("json"):
        try:
            exported_at = json.loads(Path(files["json"]).read_text()).get("exported_at", "")
        except (OSError, ValueError):
            exported_at = ""
    row = {"capture_id": capture_id, "subject": msg.subject, "ipd_mm": msg.ipd_mm, "height_m": msg.height_m,
           "vrm": rel.as_posix(), "exported_at": exported_at or f"{time.time():.3f}"}
    return avatar_entry(row, announced_ms=time.time() * 1e3, out=out, make=make)


class Room(Node):
    name = "room"
    inputs = ["AvatarReady"]
    outputs: list[str] = []
    join = False

    def setup(self):
        from .server import RoomServer

        self.out = Path(self.params.get("out") or self.params.get("out_dir") or "out")
        host, port = str(self.params.get("host", "127.0.0.1")), int(self.params.get("port", 8770))
        remote = bool(self.params.get("allow_remote", False))
        try:
            server = RoomServer(self.out, host=host, port=port, allow_remote=remote)
        except OSError as exc:
            # another room (or program) holds the port: the station keeps running, on a free port
            server = RoomServer(self.out, host=host, port=0, allow_remote=remote)
            self.log(f"room: port {port} is busy ({exc.strerror or exc}); serving on {server.port} instead "
                     f"(set the room node's port param)", level="warning")
        self.server = server.start()
        self.log(f"room at {self.server.web.url}", url=self.server.web.url)
        if self.server.token:   # remote: the address with the token, printed once for the operator
            print(f"room: open {self.server.url} on the headset", file=sys.stderr, flush=True)

    def process(self, inputs, ctx):
        # pushed at once, the room's copy promised: it is made when a page asks for it (the
        # server's GET), so an avatar nobody views in the room costs the station nothing here
        entry = entry_from_ready(inputs["AvatarReady"], self.out, ctx.capture_id, make=False)
        self.server.room.announce(entry)
        ctx.log("avatar pushed to the room", code=entry["code"], pages=len(self.server.room.peers))
        return []

    def teardown(self):
        server = getattr(self, "server", None)
        if server is not None:
            server.stop()
