"""Minimal glTF 2.0 binary (GLB) container: buffer layout, accessors, reading back.

The writer lays out byte blobs (4-byte aligned) in one BIN chunk and builds the matching
`bufferViews`; accessors are plain dicts made by the helpers here. The reader parses a GLB into
(json dict, bin bytes) and decodes accessors (incl. sparse) to numpy, so our own checks and tests
do not depend on a third-party loader.
"""
from __future__ import annotations

import json
import struct
from dataclasses import dataclass, field

import numpy as np

GLB_MAGIC = 0x46546C67
CHUNK_JSON = 0x4E4F534A
CHUNK_BIN = 0x004E4942

FLOAT, UBYTE, USHORT, UINT = 5126, 5121, 5123, 5125
ARRAY_BUFFER, ELEMENT_ARRAY_BUFFER = 34962, 34963
_NP = {FLOAT: np.float32, UBYTE: np.uint8, USHORT: np.uint16, UINT: np.uint32, 5120: np.int8, 5122: np.int16}
_NCOMP = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}


class GlbError(ValueError):
    """A file that is not a readable GLB."""


@dataclass
class BufferLayout:
    """Byte blobs in one binary buffer; each `add` returns a bufferView index."""

    blobs: list = field(default_factory=list)
    views: list = field(default_factory=list)
    size: int = 0

    def add(self, data, target: int | None = None, stride: int | None = None) -> int:
        data = memoryview(data).cast("B")
        pad = (-self.size) % 4
        if pad:
            self.blobs.append(b"\0" * pad)
            self.size += pad
        view = {"buffer": 0, "byteOffset": self.size, "byteLength": len(data)}
        if target is not None:
            view["target"] = target
        if stride is not None:
            view["byteStride"] = stride
        self.blobs.append(data)
        self.size += len(data)
        self.views.append(view)
        return len(self.views) - 1

    def tobytes(self) -> bytes:
        pad = (-self.size) % 4
        return b"".join(self.blobs) + b"\0" * pad


def accessor(view: int | None, ctype: int, count: int, atype: str, *, vmin=None, vmax=None,
             normalized: bool = False, sparse: dict | None = None, byte_offset: int = 0) -> dict:
    a = {"componentType": ctype, "count": int(count), "type": atype}
    if view is not None:
        a["bufferView"] = view
        if byte_offset:
            a["byteOffset"] = byte_offset
    if normalized:
        a["normalized"] = True
    if vmin is not None:
        # exact float32 values as doubles: the validator compares them with the data
        a["min"] = np.asarray(vmin, np.float32).astype(np.float64).tolist()
        a["max"] = np.asarray(vmax, np.float32).astype(np.float64).tolist()
    if sparse is not None:
        a["sparse"] = sparse
    return a


def encode_json(doc: dict) -> bytes:
    """Compact UTF-8 JSON of a glTF document (msgspec: ~10× faster than json.dumps here)."""
    try:
        import msgspec
    except ImportError:  # pragma: no cover
        return json.dumps(doc, separators=(",", ":"), ensure_ascii=False, allow_nan=False).encode("utf-8")
    return msgspec.json.encode(doc)


def glb_chunks(doc: dict, binary) -> list:
    """The GLB file as a list of byte chunks (header, JSON chunk, BIN chunk), ready to write."""
    js = encode_json(doc)
    js += b" " * ((-len(js)) % 4)
    pad = (-len(binary)) % 4
    total = 12 + 8 + len(js) + 8 + len(binary) + pad
    return [struct.pack("<III", GLB_MAGIC, 2, total), struct.pack("<II", len(js), CHUNK_JSON), js,
            struct.pack("<II", len(binary) + pad, CHUNK_BIN), binary, b"\0" * pad]


def pack_glb(doc: dict, binary: bytes) -> bytes:
    """GLB bytes of a glTF JSON document and its BIN chunk (padded per the spec)."""
    js = encode_json(doc)
    js += b" " * ((-len(js)) % 4)
    binary = bytes(binary) + b"\0" * ((-len(binary)) % 4)
    total = 12 + 8 + len(js) + (8 + len(binary) if binary else 0)
    head = struct.pack("<III", GLB_MAGIC, 2, total) + struct.pack("<II", len(js), CHUNK_JSON)
    parts = [head, js]
    if binary:
        parts += [struct.pack("<II", len(binary), CHUNK_BIN), binary]
    return b"".join(parts)


def read_glb(data: bytes) -> tuple[dict, bytes]:
    """Parse GLB bytes into (glTF JSON dict, BIN chunk bytes)."""
    if len(data) < 20:
        raise GlbError("file is too short to be a GLB")
    magic, version, total = struct.unpack_from("<III", data, 0)
    if magic != GLB_MAGIC:
        raise GlbError("not a GLB file (bad magic; expected 'glTF')")
    if version != 2:
        raise GlbError(f"GLB version {version}, expected 2")
    jlen, jtype = struct.unpack_from("<II", data, 12)
    if jtype != CHUNK_JSON:
        raise GlbError("first GLB chunk is not JSON")
    doc = json.loads(bytes(data[20:20 + jlen]).decode("utf-8"))
    off = 20 + jlen
    binary = b""
    if off + 8 <= len(data):
        blen, btype = struct.unpack_from("<II", data, off)
        if btype == CHUNK_BIN:
            binary = bytes(data[off + 8:off + 8 + blen])
    return doc, binary


def read_accessor(doc: dict, binary: bytes, index: int) -> np.ndarray:
    """Decode accessor `index` into a float or int array of shape (count, ncomp) (sparse applied)."""
    a = doc["accessors"][index]
    n = _NCOMP[a["type"]]
    dt = np.dtype(_NP[a["componentType"]])
    count = a["count"]
    if "bufferView" in a:
        v = doc["bufferViews"][a["bufferView"]]
        start = v.get("byteOffset", 0) + a.get("byteOffset", 0)
        stride = v.get("byteStride", dt.itemsize * n)
        if stride == dt.itemsize * n:
            out = np.frombuffer(binary, dt, count * n, start).reshape(count, n).copy()
        else:
            rows = np.frombuffer(binary, np.uint8, stride * (count - 1) + dt.itemsize * n, start)
            out = np.stack([np.frombuffer(rows[i * stride:i * stride + dt.itemsize * n].tobytes(), dt)
                            for i in range(count)])
    else:
        out = np.zeros((count, n), dt)
    sp = a.get("sparse")
    if sp:
        iv = doc["bufferViews"][sp["indices"]["bufferView"]]
        idt = np.dtype(_NP[sp["indices"]["componentType"]])
        idx = np.frombuffer(binary, idt, sp["count"], iv.get("byteOffset", 0) + sp["indices"].get("byteOffset", 0))
        vv = doc["bufferViews"][sp["values"]["bufferView"]]
        vals = np.frombuffer(binary, dt, sp["count"] * n, vv.get("byteOffset", 0) + sp["values"].get("byteOffset", 0))
        out[idx.astype(np.int64)] = vals.reshape(-1, n)
    if a.get("normalized"):
        out = out.astype(np.float32) / float(np.iinfo(dt).max)
    return out
