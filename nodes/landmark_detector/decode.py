"""Decoding each photo for its purpose (paper §5.1's inputs: two 18 MP DSLR JPEGs).

Face detection needs only a coarse picture: :func:`decode_reduced_gray` is a DCT-domain scaled
decode (1/8, 1/4 or 1/2: the inverse DCT computes the smaller image from the low frequencies, so
the full image is never made) in grey, the detector's input. The 68 points, the pupils and the
texture's face crop need full resolution, but only around the face: :func:`decode_box` decodes
that box alone (:mod:`avatarbooth.jpeg`: libjpeg-turbo skips the rows above it without their
inverse DCT, decodes only its columns and stops after its last row), with the pixels of the
whole photo's decode. :func:`decode_full` remains for the MediaPipe fallback detector, which
looks at the whole photo.

All apply the EXIF orientation (DESIGN: pixel coordinates are those of the oriented image), as
``cv2.imdecode`` does, and reject empty, truncated and unreadable files with the same messages
as :func:`avatarbooth.nodes.landmark_detector.backends.decode_image`.
"""
from __future__ import annotations

import numpy as np

from avatarbooth import jpeg
from avatarbooth.jpeg import exif_orientation, orient  # noqa: F401  (re-exported: the photo's orientation)

from .backends import LandmarkError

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


def decode_reduced_gray(data, factor: int, where: str = "photo") -> np.ndarray:
    """(ceil(H/f), ceil(W/f)) uint8 grey of a JPEG, scaled in the DCT domain by 1/``factor`` (1, 2, 4, 8).

    The pixels of OpenCV's ``IMREAD_REDUCED_GRAYSCALE_*`` (tests/test_jpeg.py), which took the same time.
    """
    mv = check_jpeg(data, where)
    try:
        return jpeg.decode_scaled(mv, int(factor), gray=True)
    except jpeg.JpegError as exc:
        raise LandmarkError(f"{where}: {exc}; the file is corrupt — capture again") from None


def jpeg_size(data, where: str = "photo") -> tuple[int, int]:
    """(width, height) of a JPEG as shown (EXIF orientation applied), from its header alone."""
    mv = check_jpeg(data, where)
    try:
        return jpeg.header(mv)
    except jpeg.JpegError as exc:
        raise LandmarkError(f"{where}: {exc}; the file is corrupt — capture again") from None


def decode_box(data, box: tuple[int, int, int, int], where: str = "photo", out: np.ndarray | None = None) -> np.ndarray:
    """(y1 - y0, x1 - x0, 3) uint8 BGR of the box (x0, y0, x1, y1) of a JPEG at full resolution
    (pixels of the photo as shown), decoded alone (:func:`avatarbooth.jpeg.decode_region`);
    ``out`` as in :func:`decode_full`."""
    x0, y0, x1, y1 = (int(v) for v in box)
    mv = check_jpeg(data, where)
    try:
        return jpeg.decode_region(mv, x0, y0, x1 - x0, y1 - y0, out=out)
    except jpeg.JpegError as exc:
        raise LandmarkError(f"{where}: {exc}; the file is corrupt — capture again") from None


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
    """(H, W, 3) uint8 BGR of a JPEG at full resolution, EXIF orientation applied (the pixels of
    ``cv2.imdecode``, in a third of its time). ``out``: a writable uint8 buffer of at least H·W·3
    bytes to decode into (:class:`DecodeBuffers`; the result is then a view of it), else a new array.
    """
    w, h = jpeg_size(data, where)
    if out is not None and out.nbytes < h * w * 3:
        out = None
    return decode_box(data, (0, 0, w, h), where, None if out is None else out[: h * w * 3])
