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
    """Yield (log_time_s, envelope dict, frames list) of every recorded message in time order.

    A file that is not an MCAP recording of this format raises RecordingError naming the file and
    the message number (the envelope and body inside are checked by the codec when replayed).
    """
    from mcap.reader import make_reader

    from avatarbooth.recording import RecordingError

    with open(path, "rb") as fh:
        try:
            reader = make_reader(fh)
            messages = reader.iter_messages(topics=list(topics) if topics else None, log_time_order=True)
        except Exception as exc:  # noqa: BLE001 - the mcap library's errors (McapError, struct.error, ...) for a bad file
            raise RecordingError(f"{path}: not a readable MCAP recording ({type(exc).__name__}: {str(exc)[:200]})") from None
        i = 0
        while True:
            try:
                item = next(messages, None)
            except Exception as exc:  # noqa: BLE001 - as above: a corrupt record, chunk or index
                raise RecordingError(f"{path}: message {i} cannot be read ({type(exc).__name__}: {str(exc)[:200]}); "
                                     f"the recording is corrupt — record it again") from None
            if item is None:
                return
            message = item[2]
            yield message.log_time / 1e9, *_record(message.data, f"{path}: message {i}")
            i += 1


def _record(data: bytes, where: str) -> tuple[dict, list[bytes]]:
    """One MCAP message's data -> (envelope dict, wire frames); RecordingError naming the field."""
    from avatarbooth.recording import RecordingError

    try:
        rec = _dec.decode(data)
    except msgspec.DecodeError as exc:
        raise RecordingError(f"{where}: not msgpack ({exc})") from None
    if not isinstance(rec, dict):
        raise RecordingError(f"{where}: expected a map of envelope, body and frames")
    for key, kind in (("envelope", dict), ("body", dict), ("frames", list)):
        if not isinstance(rec.get(key, [] if key == "frames" else None), kind):
            raise RecordingError(f"{where}: {key} must be a {'map' if kind is dict else 'list'}")
    if not all(isinstance(f, bytes) for f in rec.get("frames", [])):
        raise RecordingError(f"{where}: frames must be binary")
    return rec["envelope"], to_frames(rec)


def to_frames(rec: dict) -> list[bytes]:
    """Rebuild wire frames [envelope, body, *extra] from one recorded message."""
    return [_enc.encode(rec["envelope"]), _enc.encode(rec["body"]), *rec.get("frames", [])]
