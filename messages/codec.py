"""Wire codec: a message is ZeroMQ frames ``[envelope, body, *extra]`` (DESIGN.md Messages rules 1-3).

- ``envelope``: msgpack of :class:`Envelope` (capture_id, producer, schema, version, created_at,
  trace, overrides, number of extra frames).
- ``body``: msgpack map of the schema's fields; an array or blob field is replaced by a reference
  ``{"$frame": i, "dtype": ..., "shape": [...]}`` / ``{"$frame": i, "nbytes": n}``.
- ``extra``: the raw bytes of each array (C order) and blob, sent without copying.

Decoding is strict: unknown schema, version mismatch, missing or extra frames, wrong dtype or
shape, wrong field types each raise :class:`MessageError` naming the problem.
"""
from __future__ import annotations

import math
import time
import uuid

import msgspec
import numpy as np

from .schemas import REGISTRY, ArraySpec, BlobSpec, Envelope, Message, MessageError

_ENV_ENCODER = msgspec.msgpack.Encoder()
_ENV_DECODER = msgspec.msgpack.Decoder(Envelope)
_RAW_DECODER = msgspec.msgpack.Decoder()

#: frames of a message are ``bytes``, ``memoryview`` or ``zmq.Frame``-like objects with ``.buffer``
FRAME_REF = "$frame"

#: (schema, version) -> function(body dict) -> body dict of version + 1; lets an old recording be read
MIGRATIONS: dict[tuple[str, int], object] = {}


def migration(schema: str, from_version: int):
    """Register a body upgrade ``from_version`` -> ``from_version + 1`` of ``schema``::

        @migration("FaceShape", 1)
        def _(body): body.setdefault("new_field", 0.0); return body
    """

    def deco(fn):
        MIGRATIONS[(schema, from_version)] = fn
        return fn

    return deco


def _enc_hook(obj):
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()          # a small array nested inside a dict (e.g. a QA value)
    raise NotImplementedError(f"cannot encode a {type(obj).__name__} in a message body; use numbers, strings, lists, dicts or an array field")


_BODY_ENCODER = msgspec.msgpack.Encoder(enc_hook=_enc_hook)


def _buf(frame) -> memoryview:
    if isinstance(frame, memoryview):
        return frame
    if isinstance(frame, (bytes, bytearray)):
        return memoryview(frame)
    buffer = getattr(frame, "buffer", None)   # zmq.Frame
    if buffer is not None:
        return buffer
    return memoryview(frame)


def make_envelope(msg: Message, capture_id: str, producer: str = "", run_id: str = "", trace=None,
                  overrides=None) -> Envelope:
    """A fresh envelope for ``msg``."""
    return Envelope(capture_id=capture_id, schema=msg.schema, version=msg.version, producer=producer,
                    run_id=run_id, created_at=time.time(), trace=list(trace or []),
                    overrides=dict(overrides or {}), msg_id=uuid.uuid4().hex)


def encode(msg: Message, envelope: Envelope) -> list:
    """Message + envelope -> list of frames (bytes / memoryview); arrays and blobs are not copied."""
    if not isinstance(msg, Message):
        raise MessageError(f"can only send avatarbooth.messages schemas, got {type(msg).__name__}")
    extra: list = []
    body = {}
    # the field names in order from the class (msgspec.structs.fields() would rebuild them from
    # the annotations on every call: two thirds of a small message's encode)
    for name in type(msg).__struct_fields__:
        value = getattr(msg, name)
        spec = msg.frame_fields.get(name)
        if isinstance(spec, ArraySpec):
            arr = np.ascontiguousarray(value)
            body[name] = {FRAME_REF: len(extra), "dtype": arr.dtype.str, "shape": list(arr.shape)}
            extra.append(memoryview(arr).cast("B") if arr.size else b"")
        elif isinstance(spec, BlobSpec):
            body[name] = {FRAME_REF: len(extra), "nbytes": len(value)}
            extra.append(value)
        else:
            body[name] = value
    envelope.schema = msg.schema
    envelope.version = msg.version
    envelope.frames = len(extra)
    try:
        body_bytes = _BODY_ENCODER.encode(body)
    except (TypeError, NotImplementedError) as exc:
        raise MessageError(f"{msg.schema}: {exc}") from None
    return [_ENV_ENCODER.encode(envelope), body_bytes, *extra]


def decode_envelope(frame) -> Envelope:
    """The envelope frame alone (cheap; used for routing)."""
    try:
        return _ENV_DECODER.decode(_buf(frame))
    except msgspec.DecodeError as exc:
        raise MessageError(f"bad envelope: not an avatarbooth message header ({exc}); the sender must use avatarbooth.messages.encode") from None
    except msgspec.ValidationError as exc:
        raise MessageError(f"bad envelope: {exc}") from None


#: with ``array_views``, arrays of at least this many bytes are views of their frame (smaller ones,
#: landmarks and matrices, are copied: cheap, and writable as a node may expect)
ARRAY_VIEW_MIN_BYTES = 1 << 16


def decode(frames, materialize: bool = True, blob_views: bool = False, array_views: bool = False):
    """Frames -> (Envelope, Message). Strict; raises MessageError naming the problem.

    With ``materialize=False`` the arrays and blobs are validated (dtype, shape, size) but not
    copied out of the frames, and the returned message is None — what the bus does.
    Arrays come back as writable numpy arrays, blobs as ``bytes`` — or, with ``blob_views=True``
    (a receiver that only reads them, e.g. the landmark detector's JPEG decoder), as read-only
    ``memoryview`` s of the received frames: the photo is not copied out of the frame. With
    ``array_views=True`` (a receiver that only reads its input arrays) the large arrays
    (:data:`ARRAY_VIEW_MIN_BYTES`) are read-only numpy views of the received frames: the 7 MP
    face crop (21 MB) is not copied into each of its three consumers.
    """
    frames = list(frames)
    if len(frames) < 2:
        raise MessageError(f"truncated message: {len(frames)} frame(s), need at least an envelope and a body")
    env = decode_envelope(frames[0])
    cls = REGISTRY.get(env.schema)
    if cls is None:
        raise MessageError(f"unknown schema {env.schema!r} from {env.producer or 'an unknown producer'}; known: {', '.join(sorted(REGISTRY))}")
    steps = []
    v = env.version
    while v < cls.version and (env.schema, v) in MIGRATIONS:
        steps.append(MIGRATIONS[(env.schema, v)])
        v += 1
    if v != cls.version:
        raise MessageError(f"{env.schema} version mismatch: received v{env.version} from {env.producer or '?'}, this node speaks v{cls.version}; run the same avatarbooth version on every node")
    extra = frames[2:]
    if len(extra) != env.frames:
        raise MessageError(f"truncated {env.schema} message: envelope declares {env.frames} extra frame(s), received {len(extra)}")
    try:
        raw = _RAW_DECODER.decode(_buf(frames[1]))
    except msgspec.DecodeError as exc:
        raise MessageError(f"{env.schema}: body is not msgpack ({exc})") from None
    if not isinstance(raw, dict):
        raise MessageError(f"{env.schema}: body must be a map of fields, got {type(raw).__name__}")
    for step in steps:   # an older version with registered upgrades (e.g. from a recording)
        raw = step(raw)
    used = set()
    views: dict[str, memoryview] = {}
    for name, spec in cls.frame_fields.items():
        ref = raw.get(name)
        if ref is None:
            continue  # msgspec reports the missing field below
        if not isinstance(ref, dict) or not isinstance(ref.get(FRAME_REF), int):
            raise MessageError(f"{env.schema}.{name}: expected a frame reference, got {type(ref).__name__}")
        idx = ref[FRAME_REF]
        if not 0 <= idx < len(extra) or idx in used:
            raise MessageError(f"{env.schema}.{name}: refers to frame {idx}, but the message has {len(extra)} extra frame(s)")
        used.add(idx)
        buf = _buf(extra[idx])
        if isinstance(spec, ArraySpec):
            dtype, shape = _array_header(ref)
            if dtype is None or shape is None:
                raise MessageError(f"{env.schema}.{name}: bad dtype/shape {ref.get('dtype')!r:.40} {ref.get('shape')!r:.80}; "
                                   f"expected a dtype string and a list of non-negative integers")
            if dtype.newbyteorder("=") != spec.dtype.newbyteorder("=") or dtype.byteorder not in ("=", "|", "<" if np.little_endian else ">"):
                raise MessageError(f"{env.schema}.{name}: expected {spec.describe()}, got dtype {dtype.str}")
            if not spec.check_shape(shape):
                raise MessageError(f"{env.schema}.{name}: expected {spec.describe()}, got shape {shape}")
            n = math.prod(shape) * dtype.itemsize   # exact: no int64 wrap-around
            if buf.nbytes != n:
                raise MessageError(f"truncated {env.schema}.{name}: {spec.describe()} {shape} needs {n} bytes, frame has {buf.nbytes}")
            if not materialize:
                raw[name] = np.empty((0,) * len(shape), spec.dtype)
            elif array_views and n >= ARRAY_VIEW_MIN_BYTES:
                raw[name] = np.frombuffer(buf.toreadonly(), dtype=spec.dtype).reshape(shape)
            else:
                raw[name] = np.frombuffer(buf, dtype=spec.dtype).reshape(shape).copy()
        else:
            if ref.get("nbytes") is not None and ref["nbytes"] != buf.nbytes:
                raise MessageError(f"truncated {env.schema}.{name}: declared {ref['nbytes']} bytes, frame has {buf.nbytes}")
            if blob_views and materialize:
                views[name] = buf.toreadonly()
                raw[name] = b""   # the view is set after validation: __post_init__ would copy it into bytes
            else:
                raw[name] = bytes(buf) if materialize else b""
    if not materialize:
        _check_fields(cls, raw, env)
        return env, None
    try:
        msg = msgspec.convert(raw, cls, dec_hook=_dec_hook)
    except msgspec.ValidationError as exc:
        raise MessageError(f"{env.schema}: {exc}") from None
    except MessageError:
        raise
    for name, view in views.items():
        setattr(msg, name, view)
    return env, msg


#: largest array dimension accepted off the wire (a 2^31 dimension is a corrupt header, not an image)
MAX_DIM = 1 << 31


def _array_header(ref: dict):
    """(np.dtype | None, shape tuple | None) of a frame reference; None where it is not well formed."""
    text, shape = ref.get("dtype"), ref.get("shape")
    try:
        dtype = np.dtype(text) if isinstance(text, str) and 0 < len(text) <= 8 else None
    except (TypeError, ValueError, SyntaxError):
        dtype = None
    if not isinstance(shape, list) or len(shape) > 8 or not all(
            isinstance(d, int) and not isinstance(d, bool) and 0 <= d < MAX_DIM for d in shape):
        shape = None
    return dtype, (tuple(shape) if shape is not None else None)


def _check_fields(cls, raw, env):
    """Validate body types without building arrays (arrays were checked above)."""
    probe = dict(raw)
    for name, spec in cls.frame_fields.items():
        if name in probe:
            probe[name] = np.zeros(tuple(1 if d is None else d for d in spec.shape), spec.dtype) if isinstance(spec, ArraySpec) else b""
    try:
        msgspec.convert(probe, cls, dec_hook=_dec_hook)
    except msgspec.ValidationError as exc:
        raise MessageError(f"{env.schema}: {exc}") from None


def _dec_hook(typ, obj):
    if typ is np.ndarray and isinstance(obj, np.ndarray):
        return obj
    raise TypeError(f"expected an array frame, got {type(obj).__name__}")


def roundtrip(msg: Message, capture_id: str = "test") -> Message:
    """encode then decode (what a message looks like after one hop); for tests."""
    env = make_envelope(msg, capture_id)
    frames = [bytes(f) for f in encode(msg, env)]
    return decode(frames)[1]


def payload_bytes(frames) -> int:
    """Total size of a message's frames in bytes (for byte-bounded queues)."""
    return sum(_buf(f).nbytes for f in frames)
