"""PTP (ISO 15740 / USB Still Image class) containers and the datasets of a Canon EOS session.

Paper §3: the stereo DSLRs are triggered and their JPEGs downloaded over USB 2. The codes and
layouts here were read from libgphoto2 ``camlibs/ptp2/ptp.h`` / ``ptp-pack.c`` (see
``../shared/notes/ptp-canon-eos.md``) and are checked byte for byte against the real EOS 60D
packets in ``../shared/data/ptp/`` by ``tests/test_ptp_codec.py``.

USB bulk container (all little-endian)::

    uint32 length  (header + payload, bytes)
    uint16 type    (1 command, 2 data, 3 response, 4 event)
    uint16 code    (operation, response or event code)
    uint32 transaction id
    payload        (command/response/event: up to 5 uint32 params; data: the dataset)

Everything here is pure: bytes in, Python values out, and back. Canon's own datasets (the
SetDevicePropValueEx data, the GetEvent record stream, the ImageFormat value) are in ``ptp_eos``.
"""
from __future__ import annotations

import struct
from dataclasses import dataclass

# --- container types -------------------------------------------------------------------------
COMMAND, DATA, RESPONSE, EVENT = 1, 2, 3, 4
CONTAINER_TYPES = {COMMAND: "command", DATA: "data", RESPONSE: "response", EVENT: "event"}
HEADER_SIZE = 12

# --- USB identity --------------------------------------------------------------------------
CANON_VENDOR_ID = 0x04A9
USB_CLASS_STILL_IMAGE = 6
PTP_VENDOR_CANON = 0x0000000B  # VendorExtensionID libgphoto2 uses for Canon


class OC:
    """Operation codes (standard PTP and Canon EOS, ptp.h)."""

    GetDeviceInfo = 0x1001
    OpenSession = 0x1002
    CloseSession = 0x1003
    GetStorageIDs = 0x1004
    GetObjectHandles = 0x1007
    GetObjectInfo = 0x1008
    GetObject = 0x1009
    GetDevicePropDesc = 0x1014
    GetDevicePropValue = 0x1015
    GetPartialObject = 0x101B
    EOS_GetStorageIDs = 0x9101
    EOS_GetStorageInfo = 0x9102
    EOS_GetPartialObject = 0x9107
    EOS_GetDeviceInfoEx = 0x9108
    EOS_RemoteRelease = 0x910F
    EOS_SetDevicePropValueEx = 0x9110
    EOS_GetRemoteMode = 0x9113
    EOS_SetRemoteMode = 0x9114
    EOS_SetEventMode = 0x9115
    EOS_GetEvent = 0x9116
    EOS_TransferComplete = 0x9117
    EOS_CancelTransfer = 0x9118
    EOS_ResetTransfer = 0x9119
    EOS_PCHDDCapacity = 0x911A
    EOS_SetUILock = 0x911B
    EOS_ResetUILock = 0x911C
    EOS_KeepDeviceOn = 0x911D
    EOS_RequestDevicePropValue = 0x9127
    EOS_RemoteReleaseOn = 0x9128
    EOS_RemoteReleaseOff = 0x9129


class RC:
    """Response codes (ptp.h)."""

    OK = 0x2001
    GeneralError = 0x2002
    SessionNotOpen = 0x2003
    InvalidTransactionID = 0x2004
    OperationNotSupported = 0x2005
    ParameterNotSupported = 0x2006
    IncompleteTransfer = 0x2007
    InvalidObjectHandle = 0x2009
    DevicePropNotSupported = 0x200A
    StoreFull = 0x200C
    AccessDenied = 0x200F
    DeviceBusy = 0x2019
    InvalidDevicePropValue = 0x201C
    InvalidParameter = 0x201D
    SessionAlreadyOpened = 0x201E
    TransactionCanceled = 0x201F
    CANON_UnknownCommand = 0xA001
    CANON_OperationRefused = 0xA005
    CANON_LensCoverClosed = 0xA006
    CANON_LowBattery = 0xA101
    CANON_ObjectNotReady = 0xA102
    CANON_CannotMakeObject = 0xA104


RC_NAMES = {v: k for k, v in vars(RC).items() if not k.startswith("_")}
OC_NAMES = {v: k for k, v in vars(OC).items() if not k.startswith("_")}


class EC:
    """Canon EOS event record types found inside GetEvent (0x9116) data (ptp.h)."""

    RequestGetEvent = 0xC101
    ObjectAddedEx = 0xC181
    ObjectRemoved = 0xC182
    RequestGetObjectInfoEx = 0xC183
    StorageStatusChanged = 0xC184
    StorageInfoChanged = 0xC185
    RequestObjectTransfer = 0xC186
    ObjectInfoChangedEx = 0xC187
    ObjectContentChanged = 0xC188
    PropValueChanged = 0xC189
    AvailListChanged = 0xC18A
    CameraStatusChanged = 0xC18B
    WillSoonShutdown = 0xC18D
    RequestCancelTransfer = 0xC18F
    Terminator = 0x0000


class DPC:
    """Canon EOS device property codes (ptp.h) used for the station's fixed settings (paper §3.2)."""

    Aperture = 0xD101
    ShutterSpeed = 0xD102
    ISOSpeed = 0xD103
    ExpCompensation = 0xD104
    AutoExposureMode = 0xD105
    DriveMode = 0xD106
    MeteringMode = 0xD107
    FocusMode = 0xD108
    WhiteBalance = 0xD109
    ColorTemperature = 0xD10A
    PictureStyle = 0xD110
    BatteryPower = 0xD111
    BatterySelect = 0xD112
    AvailableShots = 0xD11B
    CaptureDestination = 0xD11C
    ImageFormat = 0xD120
    ImageFormatCF = 0xD121
    ImageFormatSD = 0xD122
    AEModeDial = 0xD138


BATTERY_LEVEL = 0x5001  # standard PTP BatteryLevel (uint8 percent on EOS: enumeration [100, 0, 75, 0, 50])


CAPTUREDEST_PC = 4  # PTP_CANON_EOS_CAPTUREDEST_HD: keep the picture in RAM for the host
OFC_EXIF_JPEG = 0x3801

# PTP class-specific control requests (USB Still Image Capture Device Definition, §5.2)
CLASS_CANCEL_REQUEST = 0x64
CLASS_GET_EXTENDED_EVENT_DATA = 0x65
CLASS_DEVICE_RESET = 0x66
CLASS_GET_DEVICE_STATUS = 0x67
CANCEL_CODE = 0x4001


class PTPError(RuntimeError):
    """Any failure of a PTP exchange (``ptp_usb`` raises the transport's kinds of it)."""


class PTPFormatError(PTPError, ValueError):
    """Bytes that do not form the PTP structure they were read as (a PTPError, so a camera sending
    a malformed dataset is handled like any other failed exchange)."""


# --- containers ------------------------------------------------------------------------------
@dataclass(frozen=True)
class Container:
    """One USB bulk (or interrupt) PTP container.

    Attributes:
        type: 1 command, 2 data, 3 response, 4 event.
        code: operation / response / event code.
        transaction_id: uint32.
        params: uint32 parameters (command, response, event; at most 5).
        payload: the dataset bytes (data containers only).
    """

    type: int
    code: int
    transaction_id: int
    params: tuple[int, ...] = ()
    payload: bytes = b""

    @property
    def kind(self) -> str:
        return CONTAINER_TYPES.get(self.type, f"type{self.type}")

    @property
    def length(self) -> int:
        return HEADER_SIZE + (len(self.payload) if self.type == DATA else 4 * len(self.params))


def encode_container(c: Container) -> bytes:
    """Container -> bytes (header + params or payload)."""
    if c.type == DATA:
        body = bytes(c.payload)
    else:
        if len(c.params) > 5:
            raise PTPFormatError(f"a PTP {c.kind} carries at most 5 parameters, got {len(c.params)}")
        body = struct.pack(f"<{len(c.params)}I", *[int(p) & 0xFFFFFFFF for p in c.params])
    return struct.pack("<IHHI", HEADER_SIZE + len(body), c.type, c.code, c.transaction_id) + body


def decode_header(buf: bytes) -> tuple[int, int, int, int]:
    """First 12 bytes -> (length, type, code, transaction_id)."""
    if len(buf) < HEADER_SIZE:
        raise PTPFormatError(f"a PTP container needs a 12-byte header, got {len(buf)} bytes")
    return struct.unpack_from("<IHHI", buf, 0)


def decode_container(buf: bytes) -> Container:
    """Bytes of exactly one container -> Container (length field checked)."""
    buf = bytes(buf)
    length, ctype, code, tid = decode_header(buf)
    if length != len(buf):
        raise PTPFormatError(f"PTP container length field says {length} bytes, got {len(buf)}")
    body = buf[HEADER_SIZE:]
    if ctype == DATA:
        return Container(ctype, code, tid, (), body)
    if len(body) % 4 or len(body) > 20:
        raise PTPFormatError(f"PTP {CONTAINER_TYPES.get(ctype, ctype)} parameters must be 0-5 uint32, got {len(body)} bytes")
    return Container(ctype, code, tid, struct.unpack(f"<{len(body) // 4}I", body), b"")


def command(code: int, tid: int, *params: int) -> bytes:
    return encode_container(Container(COMMAND, code, tid, tuple(params)))


def response(code: int, tid: int, *params: int) -> bytes:
    return encode_container(Container(RESPONSE, code, tid, tuple(params)))


def data(code: int, tid: int, payload: bytes) -> bytes:
    return encode_container(Container(DATA, code, tid, (), bytes(payload)))


# --- primitive datatypes ---------------------------------------------------------------------
class _Reader:
    def __init__(self, buf: bytes, where: str):
        self.buf, self.pos, self.where = bytes(buf), 0, where

    def take(self, fmt: str):
        size = struct.calcsize("<" + fmt)
        if self.pos + size > len(self.buf):
            raise PTPFormatError(f"{self.where}: truncated at byte {self.pos} (needs {size} more)")
        vals = struct.unpack_from("<" + fmt, self.buf, self.pos)
        self.pos += size
        return vals[0] if len(vals) == 1 else vals

    def string(self) -> str:
        n = self.take("B")
        if n == 0:
            return ""
        raw = self.buf[self.pos:self.pos + 2 * n]
        if len(raw) < 2 * n:
            raise PTPFormatError(f"{self.where}: truncated PTP string at byte {self.pos}")
        try:
            text = raw.decode("utf-16-le")
        except UnicodeDecodeError:
            raise PTPFormatError(f"{self.where}: the PTP string at byte {self.pos} is not UTF-16") from None
        self.pos += 2 * n
        return text.rstrip("\x00")

    def array16(self) -> list[int]:
        n = self.take("I")
        return list(self.take(f"{n}H")) if n > 1 else ([self.take("H")] if n == 1 else [])

    def array32(self) -> list[int]:
        n = self.take("I")
        return list(self.take(f"{n}I")) if n > 1 else ([self.take("I")] if n == 1 else [])


def pack_string(s: str) -> bytes:
    """PTP string: uint8 number of UTF-16 code units including the NUL, then UTF-16LE (empty -> 0x00)."""
    if not s:
        return b"\x00"
    raw = (s + "\x00").encode("utf-16-le")
    return struct.pack("<B", len(raw) // 2) + raw


def pack_array16(values) -> bytes:
    values = list(values)
    return struct.pack(f"<I{len(values)}H", len(values), *values)


def pack_array32(values) -> bytes:
    values = list(values)
    return struct.pack(f"<I{len(values)}I", len(values), *values)


# --- DeviceInfo (GetDeviceInfo 0x1001 data) ----------------------------------------------------
@dataclass
class DeviceInfo:
    standard_version: int
    vendor_extension_id: int
    vendor_extension_version: int
    vendor_extension_desc: str
    functional_mode: int
    operations: list[int]
    events: list[int]
    properties: list[int]
    capture_formats: list[int]
    image_formats: list[int]
    manufacturer: str
    model: str
    device_version: str
    serial_number: str

    def supports(self, op: int) -> bool:
        return op in self.operations


def decode_device_info(payload: bytes) -> DeviceInfo:
    r = _Reader(payload, "DeviceInfo")
    return DeviceInfo(r.take("H"), r.take("I"), r.take("H"), r.string(), r.take("H"), r.array16(),
                      r.array16(), r.array16(), r.array16(), r.array16(), r.string(), r.string(),
                      r.string(), r.string())


def encode_device_info(d: DeviceInfo) -> bytes:
    return b"".join([
        struct.pack("<HIH", d.standard_version, d.vendor_extension_id, d.vendor_extension_version),
        pack_string(d.vendor_extension_desc), struct.pack("<H", d.functional_mode),
        pack_array16(d.operations), pack_array16(d.events), pack_array16(d.properties),
        pack_array16(d.capture_formats), pack_array16(d.image_formats),
        pack_string(d.manufacturer), pack_string(d.model), pack_string(d.device_version),
        pack_string(d.serial_number),
    ])


# --- ObjectInfo (GetObjectInfo 0x1008 data) ----------------------------------------------------
@dataclass
class ObjectInfo:
    storage_id: int
    object_format: int
    protection_status: int
    compressed_size: int
    thumb_format: int
    thumb_compressed_size: int
    thumb_width: int
    thumb_height: int
    image_width: int
    image_height: int
    image_bit_depth: int
    parent_object: int
    association_type: int
    association_desc: int
    sequence_number: int
    filename: str
    capture_date: str
    modification_date: str
    keywords: str


_OI_FMT = "IHHIHIIIIIIIHII"


def decode_object_info(payload: bytes) -> ObjectInfo:
    r = _Reader(payload, "ObjectInfo")
    head = r.take(_OI_FMT)
    return ObjectInfo(*head, r.string(), r.string(), r.string(), r.string())


def encode_object_info(o: ObjectInfo) -> bytes:
    head = struct.pack("<" + _OI_FMT, o.storage_id, o.object_format, o.protection_status, o.compressed_size,
                       o.thumb_format, o.thumb_compressed_size, o.thumb_width, o.thumb_height,
                       o.image_width, o.image_height, o.image_bit_depth, o.parent_object,
                       o.association_type, o.association_desc, o.sequence_number)
    return head + pack_string(o.filename) + pack_string(o.capture_date) + pack_string(o.modification_date) + pack_string(o.keywords)
