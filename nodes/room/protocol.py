"""The room's wire rules as pure functions: the pose + viseme frame and the rate limits (the
room codes visitors type are avatarbooth.web.room_code, the ones the console shows).

A participant's page sends one binary *frame* per tick (≥ 30 Hz), little-endian, FRAME_BYTES long:

=======  =====================  ==================================================================
offset   field                  meaning
=======  =====================  ==================================================================
0        u8 kind                FRAME_KIND (1)
1        u8 flags               bit 0 head pose valid, bit 1 left hand, bit 2 right hand, bit 3 XR
2        u16 seq                the sender's frame counter (wraps)
4        f64 sent_ms            the sender's clock (ms since the epoch) — relay latency, staleness
12       7 × f32 head           position (m, x y z) and rotation (quaternion x y z w) of the head
40       7 × f32 left hand      in the avatar's own frame: origin between its feet, +Y up, +Z
68       7 × f32 right hand     forward (VRM), so a receiver applies them without knowing the room
96       15 × u8 visemes        weight × 255 of the rig's visemes in VISEMES order (Oculus names)
111      u8 pad                 0
=======  =====================  ==================================================================

The server never trusts a frame's target: it relays ``[u8 n][n bytes capture_id][frame]`` with
the capture the *sender* claimed, so a page can drive only its own avatar.
"""
from __future__ import annotations

import struct
import time

from avatarbooth.gltf.names import VISEMES

FRAME_KIND = 1
FRAME_BYTES = 112
FRAME_HEADER = struct.Struct("<BBHd")
POSE_FLOATS = 7
#: offsets of the three poses and of the viseme bytes (see the table above)
HEAD_AT, LEFT_AT, RIGHT_AT, VISEMES_AT = 12, 40, 68, 96
FLAG_HEAD, FLAG_LEFT, FLAG_RIGHT, FLAG_XR = 1, 2, 4, 8
#: frames per second a page may send (sustained) and in one burst; text messages likewise
FRAME_RATE_HZ, FRAME_BURST = 75.0, 60
TEXT_RATE_HZ, TEXT_BURST = 10.0, 20
MAX_TEXT_BYTES = 2048


class FrameError(ValueError):
    """A frame the relay refuses; the message names what was wrong."""


def check_frame(data: bytes) -> None:
    """Raise FrameError unless ``data`` is one well-formed pose + viseme frame."""
    if len(data) != FRAME_BYTES:
        raise FrameError(f"a frame is {FRAME_BYTES} bytes, this one {len(data)}")
    if data[0] != FRAME_KIND:
        raise FrameError(f"frame kind {data[0]} is not {FRAME_KIND}")


def relay_frame(capture_id: str, frame: bytes) -> bytes:
    """The bytes other pages receive: the sender's claimed capture, then its frame."""
    cid = capture_id.encode("utf-8")
    if len(cid) > 255:
        raise FrameError("capture id over 255 bytes")
    return bytes([len(cid)]) + cid + bytes(frame)


def parse_relayed(data: bytes) -> tuple[str, dict]:
    """Inverse of :func:`relay_frame` + decoding (tests, the benchmark): (capture_id, fields)."""
    n = data[0]
    cid = data[1:1 + n].decode("utf-8")
    return cid, decode_frame(data[1 + n:])


def encode_frame(*, seq: int = 0, sent_ms: float | None = None, head=None, left=None, right=None,
                 visemes: dict | None = None, xr: bool = False) -> bytes:
    """A frame from poses (each (7,) position + quaternion, or None) and {viseme: weight 0..1}."""
    flags = (FLAG_HEAD if head is not None else 0) | (FLAG_LEFT if left is not None else 0) | \
            (FLAG_RIGHT if right is not None else 0) | (FLAG_XR if xr else 0)
    ident = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)
    body = FRAME_HEADER.pack(FRAME_KIND, flags, seq & 0xFFFF, time.time() * 1e3 if sent_ms is None else sent_ms)
    for pose in (head, left, right):
        body += struct.pack("<7f", *(ident if pose is None else pose))
    vis = visemes or {}
    body += bytes(max(0, min(255, round(float(vis.get(n, 0.0)) * 255))) for n in VISEMES)
    return body + b"\0"


def decode_frame(data: bytes) -> dict:
    """{kind, flags, seq, sent_ms, head, left, right, visemes} of one frame."""
    check_frame(data)
    kind, flags, seq, sent_ms = FRAME_HEADER.unpack_from(data, 0)
    poses = [struct.unpack_from("<7f", data, at) for at in (HEAD_AT, LEFT_AT, RIGHT_AT)]
    return {"kind": kind, "flags": flags, "seq": seq, "sent_ms": sent_ms, "head": poses[0], "left": poses[1],
            "right": poses[2], "visemes": {n: data[VISEMES_AT + i] / 255 for i, n in enumerate(VISEMES)}}


class TokenBucket:
    """A rate limit: ``rate`` events per second sustained, ``burst`` at once (times in seconds)."""

    def __init__(self, rate: float, burst: int, now: float | None = None):
        self.rate, self.burst = float(rate), float(burst)
        self.tokens = float(burst)
        self.t = time.monotonic() if now is None else now

    def take(self, now: float | None = None) -> bool:
        """Spend one token; False when the sender is over its rate."""
        now = time.monotonic() if now is None else now
        self.tokens = min(self.burst, self.tokens + (now - self.t) * self.rate)
        self.t = now
        if self.tokens < 1.0:
            return False
        self.tokens -= 1.0
        return True
