"""Checks of a PNG or JPEG's header and structure, made before the bytes reach the decoder.

A decoder allocates the whole image the header declares before it reads a single row, and fills
what a truncated or corrupt file lacks; so a 100-byte file declaring 30000 × 30000 pixels costs
gigabytes. And OpenCV's PNG reader loops, allocating without bound, on a chunk whose length runs
past the end of the data. Readers of bytes from outside (photos, depth frames, face textures)
call :func:`check_image_header` first: the declared size against what the station can produce,
and a PNG's chunk list (lengths within the data, CRCs, IHDR first, IEND last).
"""
from __future__ import annotations

import struct
import zlib

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
#: JPEG start-of-frame markers (SOF0..SOF15 without DHT 0xC4, JPG 0xC8, DAC 0xCC)
_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def declared_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) in pixels from a PNG IHDR or a JPEG start-of-frame; None if neither is found.

    The size is the stored one, before any EXIF rotation (which does not change the pixel count).
    """
    data = memoryview(data)
    if len(data) >= 24 and bytes(data[:8]) == PNG_SIGNATURE and bytes(data[12:16]) == b"IHDR":
        w, h = struct.unpack_from(">II", data, 16)
        return w, h
    if len(data) < 4 or bytes(data[:2]) != b"\xff\xd8":
        return None
    pos = 2
    while pos + 4 <= len(data):
        if data[pos] != 0xFF:
            return None
        marker = data[pos + 1]
        if marker == 0xFF:                       # fill byte
            pos += 1
            continue
        if marker == 0x01 or 0xD0 <= marker <= 0xD7:   # markers without a length
            pos += 2
            continue
        if marker in (0xD9, 0xDA):               # end of image / start of scan: no frame header before it
            return None
        (length,) = struct.unpack_from(">H", data, pos + 2)
        if marker in _SOF and pos + 9 <= len(data):
            h, w = struct.unpack_from(">HH", data, pos + 5)
            return w, h
        if length < 2:
            return None
        pos += 2 + length
    return None


def png_chunk_problem(data: bytes) -> str | None:
    """What is wrong with a PNG's chunk list (None if it is well formed up to IEND)."""
    data = memoryview(data)
    pos, first = 8, True
    while True:
        if pos + 12 > len(data):
            return f"the data ends inside a chunk header at byte {pos} (no IEND chunk)"
        length, kind = struct.unpack_from(">I4s", data, pos)
        if pos + 12 + length > len(data):
            return f"chunk {kind!r} at byte {pos} declares {length} bytes, beyond the end of the data"
        (crc,) = struct.unpack_from(">I", data, pos + 8 + length)
        if zlib.crc32(data[pos + 4:pos + 8 + length]) != crc:
            return f"chunk {kind!r} at byte {pos} fails its CRC"
        if first and kind != b"IHDR":
            return "the first chunk is not IHDR"
        if kind == b"IEND":
            return None
        pos, first = pos + 12 + length, False


def check_image_header(data: bytes, max_pixels: int, where: str, error: type[Exception]) -> None:
    """Raise ``error`` naming ``where`` when the header declares more than ``max_pixels`` pixels,
    or a PNG's chunks are not well formed."""
    if bytes(data[:8]) == PNG_SIGNATURE:
        problem = png_chunk_problem(data)
        if problem:
            raise error(f"{where}: not a readable PNG ({problem}); the file is corrupt")
    size = declared_size(data)
    if size is not None and size[0] * size[1] > max_pixels:
        raise error(f"{where}: the image declares {size[0]} × {size[1]} pixels, more than the "
                    f"{max_pixels / 1e6:.0f} MP this reader accepts; the file is corrupt or not from the station")
