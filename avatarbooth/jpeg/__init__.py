"""JPEG decoding for the purpose: a region of a photo, at full or DCT-reduced resolution.

An 18 MP DSLR photo is decoded whole only when the whole is needed. :func:`decode_region`
makes the pixels of one box (the face for the 68 points, the iris and the texture's crop) and
:func:`decode_scaled` the whole photo at 1/2, 1/4 or 1/8 in the DCT domain (face detection).
Both come from libjpeg-turbo through the C extension ``avatarbooth.jpeg._turbo`` (built by
``pip install`` against the system's libjpeg-turbo: Debian ``libjpeg62-turbo-dev``), which
skips the rows above the box without their inverse DCT (``jpeg_skip_scanlines``), decodes
only the box's iMCU columns (``jpeg_crop_scanline``), stops after its last row, and runs
without the GIL. The extension is optional: without it both functions decode the whole photo
(simplejpeg at full size, ``cv2.imdecode`` DCT-reduced) and cut the box out, with the same
pixels, only slower. :data:`BACKEND` names the path in use.

Pixels are those of the EXIF-oriented image (DESIGN "The station"): boxes are given and
images returned as the photo is shown, BGR (like OpenCV) or grey, uint8.
"""
from __future__ import annotations

import struct

import numpy as np

try:
    from . import _turbo
except ImportError as exc:   # built without libjpeg-turbo's headers or a C compiler, or its library gone
    import importlib.util

    _turbo = None
    _WHY_NOT = "was not built" if importlib.util.find_spec(f"{__name__}._turbo") is None else f"does not load ({exc})"

#: the largest image decoded (width × height as stored); a bigger header is a corrupt or hostile file
MAX_PIXELS = 100_000_000
SCALES = (1, 2, 4, 8)

if _turbo is not None:
    BACKEND = f"libjpeg-turbo {_turbo.LIBJPEG_TURBO_VERSION} (avatarbooth.jpeg._turbo: cropped and scaled decodes)"
else:
    BACKEND = (f"simplejpeg / OpenCV (whole-photo decodes; the C extension avatarbooth.jpeg._turbo "
               f"{_WHY_NOT}; install libjpeg-turbo's headers, e.g. Debian libjpeg62-turbo-dev, and reinstall)")


class JpegError(ValueError):
    """The bytes are not a JPEG this module can decode, or the box is not inside the image."""


def exif_orientation(data) -> int:
    """EXIF orientation tag (1–8) of a JPEG, 1 when absent; reads only the APP1 header."""
    mv = memoryview(data).cast("B")
    i = 2
    n = len(mv)
    while i + 4 <= n and mv[i] == 0xFF:
        marker = mv[i + 1]
        if marker in (0xDA, 0xD9):        # start of scan: no more headers
            return 1
        seg = struct.unpack(">H", mv[i + 2:i + 4])[0]
        if marker == 0xE1 and bytes(mv[i + 4:i + 10]) == b"Exif\x00\x00":
            t = bytes(mv[i + 10:i + 2 + seg])
            end = "<" if t[:2] == b"II" else ">"
            try:
                ifd = struct.unpack(end + "I", t[4:8])[0]
                for k in range(struct.unpack(end + "H", t[ifd:ifd + 2])[0]):
                    e = ifd + 2 + 12 * k
                    if struct.unpack(end + "H", t[e:e + 2])[0] == 0x0112:
                        v = struct.unpack(end + "H", t[e + 8:e + 10])[0]
                        return v if 1 <= v <= 8 else 1
            except struct.error:
                return 1
            return 1
        i += 2 + seg
    return 1


def orient(img: np.ndarray, orientation: int) -> np.ndarray:
    """Apply an EXIF orientation (1–8) to a decoded (H, W[, C]) image (the stored pixels -> as shown)."""
    if orientation == 1:
        return img
    if orientation in (5, 6, 7, 8):
        img = np.swapaxes(img, 0, 1)                    # transpose, then the remaining flip
    hflip, vflip = orientation in (2, 3, 6, 7), orientation in (3, 4, 7, 8)
    if hflip:
        img = img[:, ::-1]
    if vflip:
        img = img[::-1]
    return np.ascontiguousarray(img)


def stored_box(orientation: int, shown_wh: tuple[int, int], box: tuple[int, int, int, int]) -> tuple[int, int, int, int]:
    """(x, y, w, h) in the stored pixels of the box (x, y, w, h) of the image as shown (``shown_wh``
    its (width, height)) under an EXIF orientation: the inverse of :func:`orient` on a box."""
    x, y, w, h = box
    if orientation in (2, 3, 6, 7):
        x = shown_wh[0] - x - w
    if orientation in (3, 4, 7, 8):
        y = shown_wh[1] - y - h
    if orientation in (5, 6, 7, 8):
        x, y, w, h = y, x, h, w
    return x, y, w, h


def header(data) -> tuple[int, int]:
    """(width, height) of a JPEG as shown (EXIF orientation applied), from its header alone."""
    w, h = _stored_size(data)
    return (h, w) if exif_orientation(data) in (5, 6, 7, 8) else (w, h)


def _stored_size(data) -> tuple[int, int]:
    if _turbo is not None:
        try:
            w, h, _ = _turbo.header(data)
        except ValueError as exc:
            raise JpegError(f"not a readable JPEG ({exc})") from None
    else:
        import simplejpeg

        try:
            h, w, _, _ = simplejpeg.decode_jpeg_header(data)
        except ValueError as exc:
            raise JpegError(f"not a readable JPEG ({exc})") from None
    if w <= 0 or h <= 0:
        raise JpegError("not a readable JPEG (no image in it)")
    if w * h > MAX_PIXELS:
        raise JpegError(f"the JPEG header claims {w}×{h} pixels, more than any camera of the station makes")
    return int(w), int(h)


def scaled_size(size: int, scale_denom: int) -> int:
    """Pixels along one side of an image of ``size`` pixels decoded at 1/``scale_denom`` (libjpeg rounds up)."""
    return -(-int(size) // int(scale_denom))


def decode_region(data, x: int, y: int, w: int, h: int, scale_denom: int = 1, gray: bool = False,
                  out: np.ndarray | None = None) -> np.ndarray:
    """(h, w, 3) uint8 BGR (or (h, w) grey) of the box at column ``x``, row ``y`` of a JPEG.

    The box is in pixels of the image as shown (EXIF orientation applied) and scaled by
    1/``scale_denom`` (1, 2, 4 or 8; the box then counts pixels of the reduced image, whose side
    is :func:`scaled_size`). ``out``: a writable C-contiguous uint8 buffer of at least w·h·3 (or
    w·h) bytes to decode into, the result then a view of it (unless an EXIF orientation other
    than 1 makes a turned copy). Raises JpegError for unreadable data or a box not inside the
    image. The pixels equal those of ``cv2.imdecode`` of the whole file, cut to the box
    (tests/test_jpeg.py).
    """
    if int(scale_denom) not in SCALES:
        raise JpegError(f"scale_denom must be one of {SCALES}, not {scale_denom}")
    sw, sh = _stored_size(data)
    o = exif_orientation(data)
    shown = (sh, sw) if o in (5, 6, 7, 8) else (sw, sh)
    W, H = scaled_size(shown[0], scale_denom), scaled_size(shown[1], scale_denom)
    x, y, w, h = int(x), int(y), int(w), int(h)
    if w <= 0 or h <= 0 or x < 0 or y < 0 or x + w > W or y + h > H:
        raise JpegError(f"the box x={x} y={y} w={w} h={h} is not inside the {W}×{H} image")
    bx, by, bw, bh = stored_box(o, (W, H), (x, y, w, h))
    if _turbo is None:
        return _decode_region_fallback(data, x, y, w, h, scale_denom, gray, out)
    if out is None:
        # numpy maps a big array with transparent huge pages: a fresh 54 MB buffer from C
        # (4 KiB pages) costs ~13,000 page faults, more than the decode itself
        out = np.empty(w * h * (1 if gray else 3), np.uint8)
    try:
        buf, rh, rw, ch = _turbo.decode(data, bx, by, bw, bh, int(scale_denom), bool(gray), out.reshape(-1))
    except ValueError as exc:
        raise JpegError(f"not a readable JPEG ({exc})") from None
    img = np.frombuffer(buf, np.uint8, rh * rw * ch).reshape((rh, rw, ch) if ch > 1 else (rh, rw))
    return orient(img, o)


def decode_scaled(data, scale_denom: int = 1, gray: bool = False, out: np.ndarray | None = None) -> np.ndarray:
    """The whole JPEG at 1/``scale_denom`` (1, 2, 4, 8; DCT-domain scaling): (H', W', 3) BGR or
    (H', W') grey uint8, EXIF orientation applied (``out`` as in :func:`decode_region`)."""
    w, h = header(data)
    return decode_region(data, 0, 0, scaled_size(w, scale_denom), scaled_size(h, scale_denom), scale_denom, gray, out)


def _decode_region_fallback(data, x: int, y: int, w: int, h: int, scale_denom: int, gray: bool,
                            out: np.ndarray | None = None) -> np.ndarray:
    """Without the C extension: the whole file decoded, cut to the box (copied into ``out`` when
    given). Colour at full size by simplejpeg (libjpeg-turbo in its wheel, ~2.5× as fast as
    ``cv2.imdecode``; straight into ``out`` for the whole upright photo), grey or reduced by
    OpenCV (``IMREAD_REDUCED_*``); both give the same pixels as the extension."""
    import cv2

    mv = memoryview(data).cast("B")
    shape = (h, w) if gray else (h, w, 3)
    if out is not None and out.nbytes < int(np.prod(shape)):
        raise JpegError(f"out holds {out.nbytes} bytes, the box needs {int(np.prod(shape))}")
    if int(scale_denom) == 1 and not gray:
        import simplejpeg

        o = exif_orientation(mv)
        try:
            whole = (x, y) == (0, 0) and o == 1 and simplejpeg.decode_jpeg_header(mv)[:2] == (h, w)
            if whole and out is not None:
                return simplejpeg.decode_jpeg(mv, colorspace="BGR", buffer=out.reshape(-1)[: h * w * 3])
            img = orient(simplejpeg.decode_jpeg(mv, colorspace="BGR"), o)
        except ValueError as exc:
            raise JpegError(f"not a readable JPEG ({exc})") from None
    else:
        flag = cv2.IMREAD_GRAYSCALE if int(scale_denom) == 1 else getattr(
            cv2, f"IMREAD_REDUCED_{'GRAYSCALE' if gray else 'COLOR'}_{int(scale_denom)}")
        img = cv2.imdecode(np.frombuffer(mv, np.uint8), flag)
        if img is None:
            raise JpegError("not a readable JPEG (OpenCV could not decode it)")
    if out is None:
        return np.ascontiguousarray(img[y:y + h, x:x + w])
    dst = out.reshape(-1)[: int(np.prod(shape))].reshape(shape)
    dst[...] = img[y:y + h, x:x + w]
    return dst
