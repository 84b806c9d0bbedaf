"""The room's web server (Starlette + uvicorn): the page, ``GET /api/room``, the avatar files, and
a WebSocket that relays each participant's pose + viseme frames to every other page (paper §6.2).

=====================  ===========================================================================
``GET /``              the page (``static/room.html``); ``/static/*`` its scripts and the idle clip
``GET /api/room``      ``{avatars: [{capture_id, subject, ipd_mm, code}], participants: [{id,
                       capture_id, frames_per_s}]}`` — the lobby's and the console's view
``GET /out/<path>``    files of the avatar folder (the page loads each ``avatar.vrm``)
``GET /vendor/...``    three.js, three-vrm, three-vrm-animation, headaudio, iwer from tools/js
``WS /ws``             text: JSON control (hello, avatars, claim, participants); binary: frames
=====================  ===========================================================================

The avatar list comes from OUT/index.json (polled, so ``avatarbooth room --out DIR`` sees exports
by any process) and from :meth:`Room.announce` (the Room node calls it on every AvatarReady, so a
new avatar is pushed without waiting for the poll). Each page has its own bounded send queue: a
page that stops reading loses frames, never slows the others; a page that sends malformed,
oversized or too many messages is disconnected with a close reason naming the rule.
"""
from __future__ import annotations

import asyncio
import collections
import contextlib
import itertools
import json
import time
import urllib.parse
from pathlib import Path

from starlette.applications import Starlette
from starlette.responses import Response
from starlette.routing import Route, WebSocketRoute
from starlette.websockets import WebSocket, WebSocketDisconnect

from avatarbooth.gltf.names import VISEMES
from avatarbooth.web import EXCEPTION_HANDLERS, JSON, file_response, parse_room_code, room_code, safe_path, serve, serve_from, serve_vendor
from avatarbooth.web.files import content_type

from . import protocol as P
from .lod import LOD_NAME, copy_path, recent_copy, room_copy

STATIC_DIR = Path(__file__).resolve().parent / "static"
#: npm packages the page may load under /vendor/
VENDOR_PACKAGES = ("three", "@pixiv/three-vrm", "@pixiv/three-vrm-animation", "@met4citizen/headaudio", "iwer")
SEND_QUEUE = 64
INDEX_POLL_S = 0.25


def avatar_entry(row: dict, announced_ms: float | None = None, out: Path | None = None, make: bool = True) -> dict | None:
    """The page's view of one index row (OUT/index.json): id, subject, IPD, height, short code,
    the URL under /out/ of the room's copy of its .vrm when ``out`` is given (made here, see
    lod.py; with ``make`` False only promised: ``GET`` of it waits until it is made), else of the
    .vrm itself; None for a row without a capture id or a .vrm."""
    cid = row.get("capture_id")
    vrm = row.get("vrm")
    if not isinstance(cid, str) or not cid or not isinstance(vrm, str) or not vrm:
        return None
    served = vrm
    if out is not None:
        served = room_copy(out, vrm) if make else copy_path(vrm)
    num = lambda x: float(x) if isinstance(x, (int, float)) else None  # noqa: E731
    entry = {"capture_id": cid, "subject": str(row.get("subject") or ""), "ipd_mm": num(row.get("ipd_mm")),
             "height_m": num(row.get("height_m")), "code": room_code(cid),
             "exported_at": str(row.get("exported_at") or ""),
             "url": "/out/" + urllib.parse.quote(served) + "?v=" + urllib.parse.quote(str(row.get("exported_at") or "")),
             "announced_ms": announced_ms if announced_ms is not None else time.time() * 1e3}
    if served != vrm:
        entry["room_copy"], entry["source"] = served, vrm
    return entry


def read_entries(out: Path, make: bool = False) -> list[dict]:
    """Every avatar of OUT/index.json as :func:`avatar_entry` rows ([] before the first export;
    an unreadable index is [] too — the exporter rewrites it atomically, so that is rare); their
    room copies promised (made when a page asks for one), or made now with ``make``."""
    from avatarbooth.avatars import read_index

    try:
        index = read_index(out)
    except (FileNotFoundError, ValueError):
        return []
    return [e for e in (avatar_entry(r, out=out, make=make) for r in index["avatars"] if isinstance(r, dict)) if e]


class Peer:
    """One open page: its socket, claim, rate limits, received-frame times and send queue."""

    def __init__(self, pid: str, ws: WebSocket):
        self.id = pid
        self.ws = ws
        self.capture_id: str | None = None
        self.frames = P.TokenBucket(P.FRAME_RATE_HZ, P.FRAME_BURST)
        self.texts = P.TokenBucket(P.TEXT_RATE_HZ, P.TEXT_BURST)
        self.recent: collections.deque = collections.deque(maxlen=256)
        self.queue: asyncio.Queue = asyncio.Queue(SEND_QUEUE)
        self.dropped = 0

    def frames_per_s(self, now: float) -> float:
        while self.recent and now - self.recent[0] > 1.0:
            self.recent.popleft()
        return float(len(self.recent))

    def offer(self, item) -> None:
        """Queue ``item`` for this page; when the queue is full the oldest item goes (frames are
        states: the newest is the one that matters)."""
        if self.queue.full():
            try:
                self.queue.get_nowait()
                self.dropped += 1
            except asyncio.QueueEmpty:
                pass
        self.queue.put_nowait(item)


class Room:
    """The room's state in the server's event loop: avatars, peers, claims."""

    def __init__(self, out: Path, *, poll_s: float = INDEX_POLL_S):
        self.out = Path(out)
        self.poll_s = poll_s
        self.avatars: dict[str, dict] = {}
        self.peers: dict[str, Peer] = {}
        self.ids = itertools.count(1)
        self.loop: asyncio.AbstractEventLoop | None = None
        self._index_mtime = None
        self.refresh_index()

    # -- avatars
    def index_changed(self) -> list[dict] | None:
        """The entries of OUT/index.json (their room copies promised) when it changed since the
        last call, else None. Safe off the event loop (it only reads the folder)."""
        try:
            mtime = (self.out / "index.json").stat().st_mtime_ns
        except OSError:
            mtime = None
        if mtime == self._index_mtime:
            return None
        self._index_mtime = mtime
        return read_entries(self.out)

    def refresh_index(self, entries: list[dict] | None = None) -> bool:
        """Take the index's entries (read now unless given); True when the avatar set changed."""
        entries = self.index_changed() if entries is None else entries
        if entries is None:
            return False
        changed = False
        for e in entries:
            old = self.avatars.get(e["capture_id"])
            if old is None or old["exported_at"] != e["exported_at"]:
                self.avatars[e["capture_id"]] = e
                changed = True
        return changed

    def add_avatar(self, entry: dict) -> None:
        old = self.avatars.get(entry["capture_id"])
        if old is not None and old["exported_at"] == entry["exported_at"]:
            return
        self.avatars[entry["capture_id"]] = entry
        self.broadcast_text(self.avatars_message())

    def announce(self, entry: dict) -> None:
        """Add or refresh an avatar from any thread (the Room node's ``process``)."""
        if self.loop is None:
            self.avatars[entry["capture_id"]] = entry
            return
        self.loop.call_soon_threadsafe(self.add_avatar, entry)

    def avatars_message(self) -> dict:
        return {"type": "avatars", "avatars": list(self.avatars.values())}

    def participants(self) -> list[dict]:
        now = time.monotonic()
        return [{"id": p.id, "capture_id": p.capture_id, "frames_per_s": p.frames_per_s(now)}
                for p in self.peers.values() if p.capture_id]

    def view(self) -> dict:
        """``GET /api/room``."""
        return {"avatars": [{"capture_id": a["capture_id"], "subject": a["subject"], "ipd_mm": a["ipd_mm"],
                             "code": a["code"]} for a in self.avatars.values()],
                "participants": self.participants()}

    # -- fan-out
    def broadcast_text(self, msg: dict, except_id: str | None = None) -> None:
        text = json.dumps(msg)
        for p in list(self.peers.values()):
            if p.id != except_id:
                p.offer(text)

    def relay(self, sender: Peer, frame: bytes) -> None:
        data = P.relay_frame(sender.capture_id, frame)
        for p in list(self.peers.values()):
            if p is not sender:
                p.offer(data)

    # -- claims
    def claim(self, peer: Peer, msg: dict) -> dict:
        """A page picks its avatar by ``capture_id`` or ``code``; one page per avatar."""
        cid = msg.get("capture_id")
        if not cid and msg.get("code"):
            code = parse_room_code(msg["code"])
            if code is None:
                return {"type": "error", "error": f"{str(msg['code'])[:20]!r} is not a room code: six letters and "
                                                  f"digits, as the console shows them"}
            held = [a["capture_id"] for a in self.avatars.values() if a["code"] == code]
            if not held:
                return {"type": "error", "error": f"no avatar has the code {code}; check the code the console shows"}
            if len(held) > 1:   # two captures may share a code: let the visitor pick from the list
                return {"type": "error", "error": f"the code {code} belongs to {', '.join(held)}; pick yours in the list"}
            cid = held[0]
        if not isinstance(cid, str) or cid not in self.avatars:
            return {"type": "error", "error": f"no avatar {cid!r} in this room"}
        holder = next((p for p in self.peers.values() if p.capture_id == cid and p is not peer), None)
        if holder is not None:
            return {"type": "error", "error": f"avatar {cid} is already taken by participant {holder.id}"}
        peer.capture_id = cid
        return {"type": "claimed", "capture_id": cid, "id": peer.id}

    def release(self, peer: Peer) -> None:
        if self.peers.pop(peer.id, None) is not None and peer.capture_id:
            self.broadcast_text({"type": "participants", "participants": self.participants()})

    async def poll_index(self) -> None:
        while True:
            await asyncio.sleep(self.poll_s)
            try:
                # read off the loop: the relay keeps its pace meanwhile
                if self.refresh_index(await asyncio.to_thread(self.index_changed) or []):
                    self.broadcast_text(self.avatars_message())
            except Exception as exc:  # noqa: BLE001 — a bad index must not stop the room
                print(f"room: cannot read {self.out / 'index.json'}: {exc}", flush=True)


class Refusal(Exception):
    """A page broke a rule: close its socket with ``code`` and ``reason``."""

    def __init__(self, code: int, reason: str):
        super().__init__(reason)
        self.code = code


async def _sender(peer: Peer) -> None:
    while True:
        item = await peer.queue.get()
        if isinstance(item, str):
            await peer.ws.send_text(item)
        else:
            await peer.ws.send_bytes(item)


def _handle(room: Room, peer: Peer, message: dict) -> None:
    """One received WebSocket message: a binary frame (relayed) or a JSON control message."""
    if message.get("bytes") is not None:
        data = message["bytes"]
        if len(data) > P.FRAME_BYTES:
            raise Refusal(1009, f"frame of {len(data)} bytes; frames are {P.FRAME_BYTES} bytes")
        if not peer.frames.take():
            raise Refusal(1008, f"more than {P.FRAME_RATE_HZ:.0f} frames/s")
        try:
            P.check_frame(data)
        except P.FrameError as exc:
            raise Refusal(1003, str(exc)) from None
        if peer.capture_id is None:
            raise Refusal(1008, "claim an avatar before sending frames")
        peer.recent.append(time.monotonic())
        room.relay(peer, data)
        return
    text = message.get("text") or ""
    if len(text.encode("utf-8")) > P.MAX_TEXT_BYTES:
        raise Refusal(1009, f"control message over {P.MAX_TEXT_BYTES} bytes")
    if not peer.texts.take():
        raise Refusal(1008, f"more than {P.TEXT_RATE_HZ:.0f} control messages/s")
    try:
        msg = json.loads(text)
    except ValueError:
        raise Refusal(1003, "control messages are JSON objects") from None
    if not isinstance(msg, dict):
        raise Refusal(1003, "control messages are JSON objects")
    kind = msg.get("type")
    if kind == "claim":
        reply = room.claim(peer, msg)
        peer.offer(json.dumps(reply))
        if reply["type"] == "claimed":
            room.broadcast_text({"type": "participants", "participants": room.participants()})
    elif kind == "release":
        peer.capture_id = None
        room.broadcast_text({"type": "participants", "participants": room.participants()})
    elif kind == "ping":
        peer.offer(json.dumps({"type": "pong", "t": msg.get("t"), "server_ms": time.time() * 1e3}))
    else:
        raise Refusal(1003, f"unknown control message type {kind!r}; use claim, release or ping")


async def room_socket(ws: WebSocket) -> None:
    room: Room = ws.app.state.room
    await ws.accept()
    peer = Peer(f"p{next(room.ids)}", ws)
    room.peers[peer.id] = peer
    peer.offer(json.dumps({**room.avatars_message(), "type": "hello", "id": peer.id, "visemes": VISEMES,
                           "participants": room.participants()}))
    sender = asyncio.create_task(_sender(peer))
    try:
        while True:
            message = await ws.receive()
            if message["type"] == "websocket.disconnect":
                break
            _handle(room, peer, message)
    except Refusal as exc:
        sender.cancel()
        try:
            await ws.close(code=exc.code, reason=str(exc)[:120])
        except Exception:  # noqa: BLE001 — the page may be gone already
            pass
    except (WebSocketDisconnect, RuntimeError):
        pass
    finally:
        sender.cancel()
        room.release(peer)


def make_app(out: Path, *, vendor_dir: Path | None = None, poll_s: float = INDEX_POLL_S) -> Starlette:
    """The room's Starlette app (unguarded: :class:`RoomServer` serves it behind avatarbooth.web's
    Guard); ``app.state.room`` is the :class:`Room`."""
    if vendor_dir is None:
        from avatarbooth.gltf.validate import js_tools_dir

        vendor_dir = js_tools_dir() / "node_modules"
    vendor_dir = Path(vendor_dir)
    room = Room(out, poll_s=poll_s)

    async def page(request):
        return file_response(STATIC_DIR / "room.html")

    async def api_room(request):
        return JSON(room.view())

    async def static(request):
        rel = request.path_params["path"]
        res = serve_from(STATIC_DIR, rel, what="page file")
        if rel.endswith(".vrma"):
            res.media_type = "model/gltf-binary"
            res.headers["content-type"] = "model/gltf-binary"
        return res

    async def vendor(request):
        return serve_vendor(vendor_dir, request.path_params["path"], VENDOR_PACKAGES, "the room")

    async def out_file(request):
        rel = request.path_params["path"]
        source = next((a["source"] for a in room.avatars.values() if a.get("room_copy") == rel), None)
        if source is not None:   # a room copy promised to the pages: made (or being made) now
            made = await asyncio.to_thread(room_copy, room.out, source)
            if made != rel:      # it could not be made: the full file
                return serve_from(room.out, source, what="avatar file")
        path = safe_path(room.out, rel)
        data = recent_copy(path) if path is not None and path.name == LOD_NAME else None
        if data is not None:    # a room copy this process just made: from memory, in one write
            return Response(data, media_type=content_type(path), headers={"cache-control": "no-cache"})
        return serve_from(room.out, rel, what="avatar file")

    @contextlib.asynccontextmanager
    async def lifespan(app):
        room.loop = asyncio.get_running_loop()
        poller = asyncio.create_task(room.poll_index())
        try:
            yield
        finally:
            poller.cancel()

    app = Starlette(routes=[
        Route("/", page), Route("/api/room", api_room),
        Route("/static/{path:path}", static), Route("/vendor/{path:path}", vendor), Route("/out/{path:path}", out_file),
        WebSocketRoute("/ws", room_socket),
    ], lifespan=lifespan, exception_handlers=EXCEPTION_HANDLERS)
    app.state.room = room
    return app


class RoomServer:
    """The room on uvicorn behind avatarbooth.web's Guard (Host, Origin, the token when remote), in
    this thread (``serve``) or a daemon thread (``start``, what the Room node does). Port 0 picks a
    free port; a non-loopback ``host`` needs ``allow_remote`` (WebError 400 otherwise)."""

    def __init__(self, out, *, host: str = "127.0.0.1", port: int = 8770, allow_remote: bool = False):
        self.app = make_app(Path(out))
        self.room: Room = self.app.state.room
        self.web = serve(self.app, host, port, allow_remote=allow_remote, what="the room")
        self.host, self.port, self.token = self.web.host, self.web.port, self.web.token

    @property
    def url(self) -> str:
        """The address to open (with ``?token=`` when remote: print it once, never log it)."""
        return self.web.login_url

    def serve(self) -> None:
        self.web.serve_forever()

    def start(self) -> "RoomServer":
        self.web.start()
        return self

    def stop(self) -> None:
        self.web.stop()
