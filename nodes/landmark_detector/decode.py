"""Decoding each photo for its purpose (paper §5.1's inputs: two 18 MP DSLR JPEGs).

Face detection needs only a coarse picture: :func:`decode_reduced_gray` asks libjpeg-turbo for
a DCT-domain scaled decode (1/8, 1/4 or 1/2: the inverse DCT computes the smaller image from the
low frequencies, so the full image is never made) in grey, the detector's input. The 68 points,
the pupils and the texture's face crop need full resolution: :func:`decode_full` is one colour
decode by simplejpeg (libjpeg-turbo, shipped inside its wheel), about 2.8× as fast as
``cv2.imdecode`` of the same file on our machine, and it runs only once a face was found.
A cropped decode of the face region was measured and rejected: libjpeg-turbo 2.1's only crop is
the lossless transform (entropy-decode and re-encode the region), which took longer than the
whole decode.

Both apply the EXIF orientation (DESIGN: pixel coordinates are those of the oriented image), as
``cv2.imdecode`` does, and reject empty, truncated and unreadable files with the same messages
as :func:`avatarbooth.nodes.landmark_detector.backends.decode_image`.
"""
from __future__ import annotations

import struct

import numpy as np

from .backends import LandmarkError

#: reduction factor -> OpenCV flag of the DCT-domain scaled grey decode
_REDUCED_GRAY = {1: "IMREAD_GRAYSCALE", 2: "IMREAD_REDUCED_GRAYSCALE_2", 4: "IMREAD_REDUCED_GRAYSCALE_4",
                 8: "IMREAD_REDUCED_GRAYSCALE_8"}

def check_jpeg(data, where: str) -> memoryview:
    """The bytes of a whole JPEG as a memoryview (no copy); LandmarkError for empty or truncated files."""
    mv = memoryview(data).cast("B")
    if not len(mv):
        raise LandmarkError(f"{where}: the file is empty; capture again (check the camera's card and cable)")
    if bytes(mv[:2]) != b"\xff\xd8":
        raise LandmarkError(f"{where}: not a readable image (not a JPEG); the file is corrupt — capture again")
    end = len(mv)
    while end > 2 and mv[end - 1] == 0:   # zero padding after EOI, as some cameras write
        end -= 1
    if bytes(mv[end - 2:end]) != b"\xff\xd9":
        raise LandmarkError(f"{where}: the JPEG is truncated (no end-of-image marker, {len(mv)} bytes); "
                            "the transfer from the camera was cut off — capture again")
    return mv


def exif_orientation(mv: memoryview) -> int:
    """EXIF orientation tag (1–8) of a JPEG, 1 when absent; reads only the APP1 header."""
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
        flip = {5: None, 6: 1, 7: "both", 8: 0}[orientation]
    else:
        flip = {2: 1, 3: "both", 4: 0}[orientation]
    if flip == 1:
        img = img[:, ::-1]
    elif flip == 0:
        img = img[::-1]
    elif flip == "both":
        img = img[::-1, ::-1]
    return np.ascontiguousarray(img)


def decode_reduced_gray(data, factor: int, where: str = "photo") -> np.ndarray:
    """(ceil(H/f), ceil(W/f)) uint8 grey of a JPEG, scaled in the DCT domain by 1/``factor`` (1, 2, 4, 8).

    OpenCV's ``IMREAD_REDUCED_GRAYSCALE_*`` (libjpeg-turbo's ``scale_denom``) applies the EXIF
    orientation itself. Measured against PyTurboJPEG's ``scaling_factor`` on an 18 MP photo: the same
    time (≈ 1/8 of a full colour ``cv2.imdecode``).
    """
    import cv2

    mv = check_jpeg(data, where)
    img = cv2.imdecode(np.frombuffer(mv, np.uint8), getattr(cv2, _REDUCED_GRAY[int(factor)]))
    if img is None:
        raise LandmarkError(f"{where}: not a readable JPEG; the file is corrupt — capture again")
    return img


def jpeg_size(data, where: str = "photo") -> tuple[int, int]:
    """(width, height) of a JPEG as stored (before the EXIF orientation), from its header alone."""
    import simplejpeg

    mv = check_jpeg(data, where)
    try:
        h, w, _, _ = simplejpeg.decode_jpeg_header(mv)
    except ValueError as exc:
        raise LandmarkError(f"{where}: not a readable JPEG ({exc}); the file is corrupt — capture again") from None
    if w <= 0 or h <= 0:
        raise LandmarkError(f"{where}: not a readable JPEG (no image in it); the file is corrupt — capture again")
    return int(w), int(h)


class DecodeBuffers:
    """Full-resolution decode buffers kept for the next photo (``with buffers.lend(nbytes) as buf``).

    A fresh 54 MB array per 18 MP decode costs the kernel ≈ 14,000 page faults, each zeroing a
    page that the decoder then overwrites: a quarter of the decode's CPU time (35 → 27 ms
    measured). A lent buffer is the caller's until the ``with`` ends — the photo's pixels must
    not be used after it; at most ``keep`` buffers wait for reuse (the two photos of one capture:
    a landmark replica works on one capture at a time)."""

    def __init__(self, keep: int = 2) -> None:
        import threading

        self._free: list[np.ndarray] = []
        self._keep = keep
        self._lock = threading.Lock()

    def lend(self, nbytes: int):
        import contextlib

        @contextlib.contextmanager
        def lent():
            with self._lock:
                fits = [k for k, b in enumerate(self._free) if b.nbytes >= nbytes]
                buf = self._free.pop(min(fits, key=lambda k: self._free[k].nbytes)) if fits else None
            if buf is None:
                buf = np.empty(nbytes, np.uint8)
            try:
                yield buf
            finally:
                with self._lock:
                    if len(self._free) < self._keep:
                        self._free.append(buf)

        return lent()


#: the decode buffers of this process (landmark detector threads share them)
DECODE_BUFFERS = DecodeBuffers()


def decode_full(data, where: str = "photo", out: np.ndarray | None = None) -> np.ndarray:
    """(H, W, 3) uint8 BGR of a JPEG at full resolution, EXIF orientation applied.

    simplejpeg (libjpeg-turbo, bundled in its wheel) decodes straight into BGR: on an 18 MP photo
    40 ms against 113 ms for ``cv2.imdecode``, with the same pixels (both are libjpeg-turbo with
    the same IDCT and upsampling). ``out``: a writable uint8 buffer of at least H·W·3 bytes to
    decode into (:class:`DecodeBuffers`; the result is then a view of it), else a new array.
    """
    import simplejpeg

    mv = check_jpeg(data, where)
    try:
        h, w, _, _ = simplejpeg.decode_jpeg_header(mv)
        if out is not None and out.nbytes < h * w * 3:
            out = None
        img = simplejpeg.decode_jpeg(mv, colorspace="BGR", buffer=out) if w > 0 and h > 0 else None
    except ValueError as exc:
        raise LandmarkError(f"{where}: not a readable JPEG ({exc}); the file is corrupt — capture again") from None
    if img is None or img.shape[:2] != (h, w):
        raise LandmarkError(f"{where}: not a readable JPEG (no image in it); the file is corrupt — capture again")
    return orient(img, exif_orientation(mv))
