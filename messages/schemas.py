"""Typed, versioned message schemas of the station (DESIGN.md "Dataflow", "Messages and transport").

Every schema is a ``msgspec.Struct`` subclass of :class:`Message` with two class variables,
``schema`` (the name on the wire) and ``version`` (bumped on any incompatible field change).
Fields are keyword-only. Array fields are declared with :func:`array` (dtype and shape; ``None``
for a free dimension); they are numpy arrays in Python and travel as extra ZeroMQ frames. Byte
blobs are declared with :data:`Blob` and also travel as extra frames. Everything else is plain
msgpack in the message body.

Constructing a message coerces array fields to their declared dtype (``np.asarray``) and checks
their shapes, so a stage finds a wrong shape where it builds the message, not three nodes later.
Decoding off the wire is stricter: the dtype must match exactly (see ``messages.codec``).
"""
from __future__ import annotations

import math
import time
import typing
from typing import Annotated, ClassVar, Literal

import msgspec
import numpy as np


class MessageError(ValueError):
    """A message does not match its schema; the text names the schema, the field and the problem."""


class ArraySpec:
    """Declared dtype and shape of an array field; ``None`` in ``shape`` is a free dimension."""

    __slots__ = ("dtype", "shape")

    def __init__(self, dtype: str, shape: tuple):
        self.dtype = np.dtype(dtype)
        self.shape = tuple(shape)

    def describe(self) -> str:
        dims = ", ".join("N" if d is None else str(d) for d in self.shape)
        return f"{self.dtype.name} ({dims})"

    def check_shape(self, shape: tuple) -> bool:
        return len(shape) == len(self.shape) and all(d is None or d == s for d, s in zip(self.shape, shape))

    def to_dict(self) -> dict:
        return {"dtype": self.dtype.name, "shape": [d for d in self.shape]}


class BlobSpec:
    """Marker of a bytes field that travels as an extra frame."""

    def to_dict(self) -> dict:
        return {"bytes": True}


def array(dtype: str, *shape):
    """Type of an array field: ``array("float32", 2, 68, 2)``; ``None`` for a free dimension."""
    return Annotated[np.ndarray, ArraySpec(dtype, shape)]


#: type of a byte-blob field (JPEG, PNG): ``bytes`` in Python, an extra frame on the wire
Blob = Annotated[bytes, BlobSpec()]

#: registry schema name -> class, filled by Message.__init_subclass__
REGISTRY: dict[str, type["Message"]] = {}


class _LazyFrameFields:
    """Descriptor computing {field: ArraySpec|BlobSpec} once the Struct class is complete."""

    def __get__(self, obj, cls):
        cache = cls.__dict__.get("_frame_fields_cache")
        if cache is None:
            hints = typing.get_type_hints(cls, include_extras=True)
            cache = {}
            for f in msgspec.structs.fields(cls):
                for meta in getattr(hints.get(f.name), "__metadata__", ()):
                    if isinstance(meta, (ArraySpec, BlobSpec)):
                        cache[f.name] = meta
            type.__setattr__(cls, "_frame_fields_cache", cache)
        return cache


class Message(msgspec.Struct, kw_only=True):
    """Base of every schema. Subclasses set ``schema`` and ``version`` class variables."""

    schema: ClassVar[str] = ""
    version: ClassVar[int] = 1
    #: name -> ArraySpec | BlobSpec of the fields that travel as extra frames (computed)
    frame_fields: ClassVar = None

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        if not cls.__dict__.get("schema"):
            cls.schema = cls.__name__
        cls.frame_fields = _LazyFrameFields()
        if cls.schema in REGISTRY and REGISTRY[cls.schema] is not cls:
            raise TypeError(f"two message classes use the schema name {cls.schema!r}")
        REGISTRY[cls.schema] = cls

    def __post_init__(self):
        for name, spec in self.frame_fields.items():
            value = getattr(self, name)
            if isinstance(spec, ArraySpec):
                try:
                    arr = np.asarray(value, dtype=spec.dtype)
                except (TypeError, ValueError) as exc:
                    raise MessageError(f"{self.schema}.{name}: expected {spec.describe()} array ({exc})") from None
                if not spec.check_shape(arr.shape):
                    raise MessageError(
                        f"{self.schema}.{name}: expected shape {spec.describe()}, got {arr.dtype.name} {tuple(arr.shape)}")
                if arr is not value:
                    setattr(self, name, arr)
            else:
                if isinstance(value, (bytearray, memoryview)):
                    setattr(self, name, bytes(value))
                elif not isinstance(value, bytes):
                    raise MessageError(f"{self.schema}.{name}: expected bytes, got {type(value).__name__}")

    def to_builtins(self) -> dict:
        """A JSON-friendly dict: arrays as nested lists, blobs replaced by their length (for echo)."""
        out = {}
        for f in msgspec.structs.fields(self):
            v = getattr(self, f.name)
            spec = self.frame_fields.get(f.name)
            if isinstance(spec, BlobSpec):
                out[f.name] = {"bytes": len(v)}
            elif isinstance(spec, ArraySpec):
                a = np.asarray(v)
                out[f.name] = a.tolist() if a.size <= 1024 else {"dtype": a.dtype.name, "shape": list(a.shape)}
            else:
                out[f.name] = msgspec.to_builtins(v, enc_hook=_builtin_hook)
        return out


def _builtin_hook(obj):
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise NotImplementedError(f"cannot encode {type(obj).__name__}")


def describe_schema(cls: type[Message]) -> dict:
    """{schema, version, fields: {name: type text}} of one schema (for `avatarbooth messages`)."""
    hints = typing.get_type_hints(cls, include_extras=True)
    fields = {}
    for f in msgspec.structs.fields(cls):
        spec = cls.frame_fields.get(f.name)
        if isinstance(spec, ArraySpec):
            fields[f.name] = f"array {spec.describe()} (frame)"
        elif isinstance(spec, BlobSpec):
            fields[f.name] = "bytes (frame)"
        else:
            t = hints[f.name]
            text = t.__name__ if isinstance(t, type) else str(t)
            fields[f.name] = text.replace("typing.", "")
        if f.default is msgspec.NODEFAULT and f.default_factory is msgspec.NODEFAULT:
            fields[f.name] += ", required"
    return {"schema": cls.schema, "version": cls.version, "fields": fields, "doc": (cls.__doc__ or "").strip().split("\n")[0]}


# --------------------------------------------------------------------------------------------
# The envelope (DESIGN.md Messages rule 2) — added by the runtime, never by a stage


class TraceEntry(msgspec.Struct, kw_only=True, array_like=True):
    """One stage's visit: the node, its replica, when it received its inputs and how long it took.

    The three times before ``started_at`` split the wait between the producer and the work
    (``avatarbooth bench``'s per-stage breakdown): ``input_at`` the newest input's envelope
    ``created_at`` (its producer finished), ``ready_at`` the bus held every input (a join
    complete), ``sent_at`` the bus sent the work item to this replica. 0 where not known (a
    trace made in one process, or by an older station; trailing fields, so old traces decode).
    """

    stage: str
    replica: int = 0
    started_at: float = 0.0   # epoch seconds when process() began
    ms: float = 0.0           # wall time of process(), milliseconds
    input_at: float = 0.0     # epoch seconds: the newest input was made (its envelope's created_at)
    ready_at: float = 0.0     # epoch seconds: the bus held all inputs, the item queued
    sent_at: float = 0.0      # epoch seconds: the bus sent the item to this replica


class Envelope(msgspec.Struct, kw_only=True):
    """Header frame of every message on the wire.

    capture_id: the capture it belongs to; run_id: one processing run of it (a reprocess gets a
    new run_id, so idempotency is per (run_id, stage)); producer: the node that made it; schema
    and version: of the body; created_at: epoch seconds; trace: the stage timings so far;
    overrides: the operator's manual overrides travelling with the capture; frames: the number
    of extra frames after the body (so a truncated message is detected).
    """

    capture_id: str
    schema: str
    version: int
    producer: str = ""
    run_id: str = ""
    created_at: float = 0.0
    trace: list[TraceEntry] = []
    overrides: dict = {}
    frames: int = 0
    msg_id: str = ""


# --------------------------------------------------------------------------------------------
# Overrides (paper §7)

OVERRIDE_KEYS = {"gender": ("female", "male"), "body_preset": str, "generic_face": bool, "helmet": bool,
                 "hair": str}


def validate_overrides(overrides) -> dict:
    """Check a manual-overrides dict ({gender?, body_preset?, generic_face?}); returns a clean copy."""
    if overrides is None:
        return {}
    if not isinstance(overrides, dict):
        raise MessageError(f"overrides must be an object like {{\"gender\": \"female\"}}, got {type(overrides).__name__}")
    out = {}
    for key, value in overrides.items():
        if key not in OVERRIDE_KEYS:
            raise MessageError(f"unknown override {key!r}; allowed: gender (female|male), body_preset (name), generic_face (true|false), helmet (true|false), "
                               "hair (a style name or none)")
        allowed = OVERRIDE_KEYS[key]
        if isinstance(allowed, tuple):
            if value not in allowed:
                raise MessageError(f"override {key}={value!r} must be one of {', '.join(allowed)}")
        elif allowed is bool:
            if not isinstance(value, bool):
                raise MessageError(f"override {key} must be true or false, got {value!r}")
        elif not isinstance(value, str) or not value:
            raise MessageError(f"override {key} must be a non-empty name, got {value!r}")
        out[key] = value
    return out


# --------------------------------------------------------------------------------------------
# Schemas of the dataflow table (DESIGN.md "Dataflow")

CaptureState = Literal["requested", "captured", "processing", "exported", "failed"]
TERMINAL_STATES = ("exported", "failed")


class CaptureRequest(Message, kw_only=True):
    """Operator asks for a capture of `subject` (or the replay of `recording`, a capture folder)."""

    version: ClassVar[int] = 1
    subject: str
    capture_id: str = ""
    recording: str = ""
    overrides: dict = {}
    notes: str = ""


class Trigger(Message, kw_only=True):
    """Coordinator -> dslr_trigger and depth_grabber together: take (or replay) one capture."""

    version: ClassVar[int] = 1
    subject: str
    recording: str = ""        # a capture folder to replay instead of the devices
    requested_at: float = 0.0  # epoch seconds
    store_dir: str = ""        # where the devices write the raw capture (recording format)
    notes: str = ""


class StereoPair(Message, kw_only=True):
    """The two DSLR JPEGs exactly as the cameras wrote them (paper §3)."""

    version: ClassVar[int] = 1
    c1_jpeg: Blob
    c2_jpeg: Blob
    calibration: dict
    serials: dict = {}
    captured_at: str = ""
    trigger_skew_ms: dict = {}


class DepthFrame(Message, kw_only=True):
    """One depth map of the whole body and the background plate, uint16 millimetres (paper §3)."""

    version: ClassVar[int] = 1
    depth: array("uint16", None, None)
    background: array("uint16", None, None)
    depth_camera: dict
    serial: str = ""

    def __post_init__(self):
        super().__post_init__()
        if self.depth.shape != self.background.shape:
            raise MessageError(f"DepthFrame: depth {self.depth.shape} and background {self.background.shape} differ in shape")


class Pupils(msgspec.Struct, kw_only=True):
    """Both pupils found by the iris model in both photos and triangulated (paper §5.2, IPD).

    points_2d: per camera (c1, c2), the subject's right then left pupil, pixels of the oriented
    photo; points_3d: (2, 3) station frame, metres; reprojection_px: per pupil, the
    triangulation's reprojection error; ipd_mm: the distance between points_3d.
    """

    points_2d: dict[str, list[list[float]]]
    points_3d: list[list[float]]
    reprojection_px: list[float] = []
    ipd_mm: float


class FaceLandmarks(Message, kw_only=True):
    """Stereo landmarks of the face, QA, and the best camera's face crop (paper §5.1).

    backend: the detector that found the points ("dlib" | "mediapipe"), which the face fit uses
    to choose its error model; pupils: the triangulated pupils, None when the iris model found
    none; view_angles_deg: per camera, the angle between its view and the face direction (Fig. 8);
    head_pose_deg: {yaw, pitch, roll}; faces: per camera the detected faces [{box, score}];
    crop: the best camera's face, its box at ``crop_offset`` in that photo, ``crop_scale`` crop
    px per photo px (:meth:`photo_to_crop`).

    Version 2 made backend, pupils, view angles and head pose typed fields; version 1 carried them
    inside ``faces`` and ``timings_ms`` (upgraded on decode, so v1 recordings replay).
    """

    version: ClassVar[int] = 2
    points_2d: array("float32", 2, 68, 2)
    landmarks_3d: array("float64", 68, 3)
    reprojection_px: array("float32", 68)
    best_camera: Literal["c1", "c2"]
    backend: str
    pupils: Pupils | None = None
    view_angles_deg: dict[str, float] = {}
    head_pose_deg: dict[str, float] = {}
    qa: list[dict] = []
    crop: array("uint8", None, None, 3)
    crop_offset: list[int]
    crop_points: array("float32", 68, 2)
    #: (sx, sy) crop px per photo px: the crop is the photo's box at ``crop_offset`` resampled to
    #: the face texture's resolution (1, 1: full resolution, as every v1 recording)
    crop_scale: list[float] = msgspec.field(default_factory=lambda: [1.0, 1.0])
    calibration: dict
    faces: dict = {}
    timings_ms: dict = {}


    def photo_to_crop(self, points) -> np.ndarray:
        """(n, 2) pixels of the best photo -> (n, 2) pixels of :attr:`crop` (pixel centres mapped)."""
        sx, sy = (list(self.crop_scale) + [1.0, 1.0])[:2]
        d = np.asarray(points, np.float64).reshape(-1, 2) - np.asarray(self.crop_offset, np.float64)[:2]
        return (d + 0.5) * np.array([sx, sy]) - 0.5


class FaceShape(Message, kw_only=True):
    """Fitted face identity weights, head pose and IPD (paper §5.2)."""

    version: ClassVar[int] = 1
    weights: dict[str, float]
    rotation: array("float64", 3, 3)
    translation: array("float64", 3)
    ipd_mm: float
    ipd_mm_landmarks: float = math.nan
    ipd_mm_eyeballs: float = math.nan
    rms_mm: float = math.nan
    iterations: int = 0
    timings_ms: dict = {}
    #: which estimate ``ipd_mm`` is ("pupils" | "eyeballs" | "landmarks" | "landmarks_rig"), and the
    #: triangulated-pupil estimate (NaN when the landmark stage found no pupils). Added with
    #: defaults, so older FaceShape bodies still decode: a compatible change, version stays 1.
    ipd_method: str = ""
    ipd_mm_pupils: float = math.nan
    #: one standard deviation of ipd_mm (mm) from the stereo geometry: the pupils' pixel noise
    #: through the triangulation; NaN when unknown. Compatible addition with a default.
    ipd_uncertainty_mm: float = math.nan
    #: advice of the fit (e.g. a residual too large for a trustworthy shape), as
    #: ``{check, ok, value, limit, advice}``; advice only — a poor fit never fails the capture
    #: (DESIGN, QA). Compatible addition with a default: version stays 1.
    qa: list[dict] = []
    #: (68, 2) metres, or empty: each landmark's frontal (x, y) residual in the rig frame that the
    #: weights could not fit; the exporter spreads it over the face (shape beyond the 15 identity
    #: shapes). Compatible addition with a default: version stays 1.
    landmark_offsets: list[list[float]] = []


class FaceTexture(Message, kw_only=True):
    """The subject's face texture in the rig's layout, 1024² sRGB (paper §5.1): as ``image``,
    (size, size, 3) uint8 BGR pixels — what the texture builder sends, so the exporter encodes the
    glb's image once and nothing decodes a PNG in between — or as ``png`` bytes (older senders,
    tools). Exactly one of them is set; ``image`` was added with a default (a compatible change:
    a PNG-only body still decodes), so the version stays 1."""

    version: ClassVar[int] = 1
    png: Blob = b""
    image: array("uint8", None, None, 3) = msgspec.field(default_factory=lambda: np.zeros((0, 0, 3), np.uint8))
    camera: str = ""
    size: int = 1024
    skin_tone: list[float] = []
    #: the hair the photo shows (nodes/texture_builder/hair.py): class bald | short | medium |
    #: long | volume ("" = not measured), sRGB 0–255 colours of the hair, eyebrows and irises
    #: ([] = not found), for the bare head's hair. Compatible additions with defaults: version
    #: stays 1.
    hair_class: str = ""
    hair_rgb: list[float] = []
    eyebrow_rgb: list[float] = []
    iris_rgb: list[float] = []
    timings_ms: dict = {}


class BodyShape(Message, kw_only=True):
    """Height, body weights and gender of the subject (paper §5.3)."""

    version: ClassVar[int] = 1
    height_m: float
    #: one standard deviation of height_m (m) from the depth geometry (nodes/body_fitter/
    #: uncertainty.py); NaN when unknown (a preset). Compatible addition with a default.
    height_uncertainty_m: float = math.nan
    height_method: str = ""
    heights_m: dict = {}
    weights: dict[str, float]
    widths_m: dict = {}
    gender: dict = {}
    qa: list[dict] = []
    timings_ms: dict = {}


class AvatarReady(Message, kw_only=True):
    """The exported avatar's files (glb, vrm, json) and its measures (paper §4, §5.3.1)."""

    version: ClassVar[int] = 1
    files: dict[str, str]
    ipd_mm: float = math.nan
    height_m: float = math.nan
    subject: str = ""
    timings_ms: dict = {}


class CaptureStatus(Message, kw_only=True):
    """A capture's state as the coordinator sees it (what the operator console shows)."""

    version: ClassVar[int] = 1
    state: CaptureState
    subject: str = ""
    stage: str = ""
    reason: str = ""
    qa: list[dict] = []
    warnings: list[str] = []
    files: dict = {}
    updated_at: float = msgspec.field(default_factory=time.time)


class StageError(Message, kw_only=True):
    """A stage failed a capture (StageFailure, exception, bad message, missed deadline)."""

    version: ClassVar[int] = 1
    stage: str
    reason: str
    kind: Literal["failure", "exception", "bad_message", "deadline"] = "failure"
    node: str = ""
    traceback: str = ""


class Heartbeat(Message, kw_only=True):
    """Liveness and counters of one node process (telemetry)."""

    version: ClassVar[int] = 1
    node: str
    replica: int = 0
    pid: int = 0
    state: str = "ready"
    processed: int = 0
    failed: int = 0
    busy_s: float = 0.0


class Log(Message, kw_only=True):
    """One structured log record of a node (telemetry)."""

    version: ClassVar[int] = 1
    node: str
    level: Literal["debug", "info", "warning", "error"] = "info"
    message: str = ""
    fields: dict = {}
    time: float = msgspec.field(default_factory=time.time)


#: the schemas in dataflow order
SCHEMAS = [CaptureRequest, Trigger, StereoPair, DepthFrame, FaceLandmarks, FaceShape, FaceTexture,
           BodyShape, AvatarReady, CaptureStatus, StageError, Heartbeat, Log]
