"""The station's message contracts (DESIGN.md "Messages and transport — the rules").

One typed, versioned ``msgspec.Struct`` per message (``avatarbooth.messages.schemas``), the
envelope the runtime adds, and the wire codec (``avatarbooth.messages.codec``): msgpack header
and body, arrays (dtype + shape) and byte blobs as extra zero-copy ZeroMQ frames, strict
decoding that raises :class:`MessageError` naming the problem.

    from avatarbooth.messages import FaceShape, StereoPair, encode, decode
"""
from .schemas import (  # noqa: F401
    REGISTRY, SCHEMAS, TERMINAL_STATES, ArraySpec, AvatarReady, Blob, BlobSpec, BodyShape,
    CaptureRequest, CaptureStatus, DepthFrame, Envelope, FaceLandmarks, FaceShape, FaceTexture,
    Heartbeat, Log, Message, MessageError, Pupils, StageError, StereoPair, TraceEntry, Trigger, array,
    describe_schema, validate_overrides,
)
from .codec import MIGRATIONS, decode, decode_envelope, encode, make_envelope, migration, payload_bytes, roundtrip  # noqa: F401
from . import migrations  # noqa: F401  (registers the upgrades of older bodies)


def schema_class(name: str) -> type[Message]:
    """The class of a schema name; MessageError naming the known ones otherwise."""
    try:
        return REGISTRY[name]
    except KeyError:
        raise MessageError(f"unknown message schema {name!r}; known: {', '.join(sorted(REGISTRY))}") from None
