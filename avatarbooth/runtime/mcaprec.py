"""Recording messages to MCAP and reading them back (DESIGN.md "Recording format": messages.mcap).

One MCAP channel per schema (topic = schema name), message encoding ``msgpack``, schema encoding
``jsonschema`` holding the field list and version (so a viewer and a later version can tell what
was recorded). Each MCAP message is one msgpack map ``{"envelope": {...}, "body": {...},
"frames": [bin, ...]}``: the envelope and body as maps (readable in Foxglove), the extra frames
(JPEGs, arrays) included as binary. ``to_frames`` rebuilds the exact wire frames for replay.
"""
from __future__ import annotations

import json
import os
import time
from pathlib import Path

import msgspec

from avatarbooth.messages import REGISTRY, describe_schema

_dec = msgspec.msgpack.Decoder()
_enc = msgspec.msgpack.Encoder()


def _b(f) -> bytes:
    if isinstance(f, bytes):
        return f
    buf = getattr(f, "buffer", None)
    return bytes(buf if buf is not None else f)


class McapRecorder:
    """Append wire messages (lists of frames) to an MCAP file."""

    def __init__(self, path: str | os.PathLike):
        from mcap.writer import Writer

        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = self.path.with_name(f".{self.path.name}.tmp{os.getpid()}")
        self._fh = open(self._tmp, "wb")
        self.writer = Writer(self._fh)
        self.writer.start(profile="", library="avatarbooth")
        self.channels: dict[str, int] = {}
        self.count = 0
        self.bytes = 0

    def _channel(self, schema: str) -> int:
        ch = self.channels.get(schema)
        if ch is None:
            cls = REGISTRY.get(schema)
            desc = describe_schema(cls) if cls else {"schema": schema, "version": 0, "fields": {}}
            sid = self.writer.register_schema(name=f"avatarbooth.{schema}", encoding="jsonschema",
                                              data=json.dumps({"title": schema, "type": "object",
                                                               "avatarbooth_version": desc["version"],
                                                               "description": json.dumps(desc["fields"])}).encode())
            ch = self.channels[schema] = self.writer.register_channel(topic=schema, message_encoding="msgpack", schema_id=sid,
                                                                      metadata={"version": str(desc["version"])})
        return ch

    def write(self, frames, log_time: float | None = None) -> None:
        env = _dec.decode(_b(frames[0]))
        body = _dec.decode(_b(frames[1]))
        data = _enc.encode({"envelope": env, "body": body, "frames": [_b(f) for f in frames[2:]]})
        t = int((log_time or time.time()) * 1e9)
        pub = int(float(env.get("created_at", 0) or 0) * 1e9) or t
        self.writer.add_message(channel_id=self._channel(str(env.get("schema"))), log_time=t, data=data,
                                publish_time=pub, sequence=self.count)
        self.count += 1
        self.bytes += len(data)

    def close(self) -> Path:
        self.writer.finish()
        self._fh.close()
        os.replace(self._tmp, self.path)
        return self.path


def read_recording(path: str | os.PathLike, topics=None):
    """Yield (log_time_s, envelope dict, frames list) of every recorded message in time order."""
    from mcap.reader import make_reader

    with open(path, "rb") as fh:
        reader = make_reader(fh)
        for schema, channel, message in reader.iter_messages(topics=list(topics) if topics else None, log_time_order=True):
            rec = _dec.decode(message.data)
            yield message.log_time / 1e9, rec["envelope"], to_frames(rec)


def to_frames(rec: dict) -> list[bytes]:
    """Rebuild wire frames [envelope, body, *extra] from one recorded message."""
    return [_enc.encode(rec["envelope"]), _enc.encode(rec["body"]), *rec.get("frames", [])]
