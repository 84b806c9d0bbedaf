"""Canon EOS vendor datasets of a PTP session (paper §3: the stereo DSLRs over USB 2): the
SetDevicePropValueEx (0x9110) data, the GetEvent (0x9116) record stream, and the ImageFormat
value of the station's fixed settings. Layouts from libgphoto2 ``camlibs/ptp2/ptp-pack.c`` (see
``../shared/notes/ptp-canon-eos.md``), checked byte for byte against the EOS 60D packets in
``../shared/data/ptp/`` by ``tests/test_ptp_codec.py``. Pure: bytes in, Python values out, and back.
"""
from __future__ import annotations

import struct
from dataclasses import dataclass

from .ptp_codec import EC, OFC_EXIF_JPEG, PTPFormatError


# --- Canon EOS SetDevicePropValueEx (0x9110 data) ----------------------------------------------
def encode_eos_prop_value(prop: int, value: int | bytes) -> bytes:
    """0x9110 data: uint32 size, uint32 property code, value (uint32, or raw bytes)."""
    body = struct.pack("<I", value) if isinstance(value, int) else bytes(value)
    return struct.pack("<II", 8 + len(body), prop) + body


def decode_eos_prop_value(payload: bytes) -> tuple[int, int | bytes]:
    if len(payload) < 8:
        raise PTPFormatError("SetDevicePropValueEx data shorter than 8 bytes")
    size, prop = struct.unpack_from("<II", payload)
    if size != len(payload):
        raise PTPFormatError(f"SetDevicePropValueEx size field {size} != {len(payload)} bytes")
    body = payload[8:]
    return prop, (struct.unpack("<I", body)[0] if len(body) == 4 else body)


# --- Canon EOS GetEvent (0x9116 data) ------------------------------------------------------------
@dataclass
class EventRecord:
    """One record of the EOS event stream: uint32 size, uint32 type, body.

    Typed views: ``prop``/``value`` for PropValueChanged (0xC189), ``prop``/``datatype``/``values`` for
    AvailListChanged (0xC18A), ``object_*`` for ObjectAddedEx (0xC181) and RequestObjectTransfer
    (0xC186). ``body`` always holds the exact bytes, so encoding a decoded record is lossless.
    """

    type: int
    body: bytes = b""

    @property
    def prop(self) -> int | None:
        if self.type in (EC.PropValueChanged, EC.AvailListChanged) and len(self.body) >= 4:
            return struct.unpack_from("<I", self.body)[0]
        return None

    @property
    def value(self) -> int | bytes | None:
        """PropValueChanged value: uint32 when the value is 4 bytes, else the raw bytes."""
        if self.type != EC.PropValueChanged:
            return None
        raw = self.body[4:]
        return struct.unpack("<I", raw)[0] if len(raw) == 4 else raw

    @property
    def values(self) -> list[int] | None:
        """AvailListChanged: the allowed uint32 values of ``prop`` (datatype 3 or 6 = 4-byte items)."""
        if self.type != EC.AvailListChanged or len(self.body) < 12:
            return None
        _, _dtype, count = struct.unpack_from("<III", self.body)
        n = min(count, (len(self.body) - 12) // 4)
        return list(struct.unpack_from(f"<{n}I", self.body, 12))

    @property
    def object_handle(self) -> int | None:
        if self.type in (EC.ObjectAddedEx, EC.RequestObjectTransfer) and len(self.body) >= 4:
            return struct.unpack_from("<I", self.body)[0]
        return None

    @property
    def object_size(self) -> int | None:
        off = {EC.ObjectAddedEx: 0x1C, EC.RequestObjectTransfer: 0x14}.get(self.type)
        if off is None or len(self.body) < off - 8 + 4:
            return None
        return struct.unpack_from("<I", self.body, off - 8)[0]

    @property
    def object_format(self) -> int | None:
        off = {EC.ObjectAddedEx: 0x10, EC.RequestObjectTransfer: 0x0C}.get(self.type)
        if off is None or len(self.body) < off - 8 + 2:
            return None
        return struct.unpack_from("<H", self.body, off - 8)[0]

    @property
    def object_name(self) -> str | None:
        off = {EC.ObjectAddedEx: 0x28, EC.RequestObjectTransfer: 0x1C}.get(self.type)
        if off is None or len(self.body) < off - 8:
            return None
        return self.body[off - 8:].split(b"\x00", 1)[0].decode("ascii", "replace")


def decode_eos_events(payload: bytes) -> list[EventRecord]:
    """GetEvent data -> records (the terminator record size 8, type 0 ends the list, excluded)."""
    payload = bytes(payload)
    out, pos = [], 0
    while pos + 8 <= len(payload):
        size, rtype = struct.unpack_from("<II", payload, pos)
        if size == 8 and rtype == 0:
            return out
        if size < 8 or pos + size > len(payload):
            raise PTPFormatError(f"EOS event record at byte {pos} has size {size} beyond the {len(payload)}-byte data")
        out.append(EventRecord(rtype, payload[pos + 8:pos + size]))
        pos += size
    raise PTPFormatError("EOS event data has no terminator record (size 8, type 0)")


def encode_eos_events(records: list[EventRecord]) -> bytes:
    """Records -> GetEvent data, terminator appended."""
    parts = [struct.pack("<II", 8 + len(r.body), r.type) + bytes(r.body) for r in records]
    return b"".join(parts) + struct.pack("<II", 8, 0)


def prop_changed(prop: int, value: int | bytes) -> EventRecord:
    body = struct.pack("<I", prop) + (struct.pack("<I", value) if isinstance(value, int) else bytes(value))
    return EventRecord(EC.PropValueChanged, body)


def avail_list(prop: int, values: list[int], datatype: int = 3) -> EventRecord:
    return EventRecord(EC.AvailListChanged, struct.pack(f"<III{len(values)}I", prop, datatype, len(values), *values))


def object_added(handle: int, storage_id: int, size: int, name: str, parent: int = 0,
                 ofc: int = OFC_EXIF_JPEG) -> EventRecord:
    """An ObjectAddedEx (0xC181) record with libgphoto2's field offsets (ptp-pack.c PTP_ece_OA_*)."""
    body = bytearray(0x28 - 8)
    struct.pack_into("<IIH", body, 0, handle, storage_id, ofc)
    struct.pack_into("<II", body, 0x1C - 8, size, parent)
    return EventRecord(EC.ObjectAddedEx, bytes(body) + name.encode("ascii") + b"\x00")


# --- the station's fixed settings (paper §3.2) -------------------------------------------------
#: EOS ImageFormat (0xD120) value for a single Large/Fine JPEG: count 1, then one 16-byte entry
#: (size 0x10, type 1 = JPEG, image size 0 = Large, compression 3 = Fine), as libgphoto2 packs it.
IMAGE_FORMAT_LARGE_FINE_JPEG = struct.pack("<5I", 1, 0x10, 1, 0, 3)


def decode_image_format(raw: bytes) -> list[dict]:
    """EOS ImageFormat value -> [{kind: 'jpeg'|'raw', size: 0 L/1 M/2 S, compression: 2 normal / 3 fine}]."""
    if len(raw) < 4:
        raise PTPFormatError("EOS image format value shorter than 4 bytes")
    n = struct.unpack_from("<I", raw)[0]
    out, pos = [], 4
    for _ in range(n):
        if pos + 16 > len(raw):
            raise PTPFormatError("EOS image format value truncated")
        size, kind, isize, comp = struct.unpack_from("<4I", raw, pos)
        out.append({"kind": {1: "jpeg", 6: "raw"}.get(kind, f"type{kind}"), "size": isize, "compression": comp})
        pos += max(size, 16)
    return out
