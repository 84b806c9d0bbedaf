"""Cropped and scaled JPEG decoding (avatarbooth.jpeg): the pixels of OpenCV's decode of the whole
file cut to the box, bit for bit; corrupt files raise JpegError; the decode runs without the GIL.

OpenCV's wheel carries its own libjpeg-turbo (3.x), the C extension links the system's (2.1.5);
both use the accurate integer IDCT and fancy upsampling, so no pixel differs. That includes the
box's first and last columns: the extension decodes one iMCU more on each side, since libjpeg's
upsampler treats a crop's edge columns as image edges (without the margin a box starting on an
iMCU boundary differed by up to 2 grey levels in its first column)."""
from __future__ import annotations

import threading

import numpy as np
import pytest

import cv2

from avatarbooth import jpeg


def _photo(w: int, h: int, seed: int = 0, **params) -> bytes:
    """A JPEG of smooth colour gradients with grain (chroma varies, so upsampling matters)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    img = np.stack([128 + 100 * np.sin(xx / 37.0), 128 + 100 * np.cos(yy / 23.0), (xx + yy) % 256], -1)
    img = np.clip(img + rng.normal(0, 12, img.shape), 0, 255).astype(np.uint8)
    flags = [cv2.IMWRITE_JPEG_QUALITY, 90]
    for k, v in params.items():
        flags += [getattr(cv2, k), v]
    ok, data = cv2.imencode(".jpg", img, flags)
    assert ok
    return data.tobytes()


def _with_orientation(data: bytes, orientation: int) -> bytes:
    """The JPEG with an EXIF APP1 segment carrying ``orientation``."""
    exif = (b"Exif\x00\x00" + b"MM\x00\x2a\x00\x00\x00\x08" + b"\x00\x01" + b"\x01\x12\x00\x03\x00\x00\x00\x01"
            + orientation.to_bytes(2, "big") + b"\x00\x00" + b"\x00\x00\x00\x00")
    return data[:2] + b"\xff\xe1" + (len(exif) + 2).to_bytes(2, "big") + exif + data[2:]


def _cv2(data: bytes, flag: int) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(data, np.uint8), flag)


def test_the_c_extension_is_built():
    assert jpeg._turbo is not None, (f"avatarbooth.jpeg decodes with its fallback: {jpeg.BACKEND}; "
                                     "run `bash tools/setup.sh` on a machine with build-essential and libjpeg62-turbo-dev")
    assert jpeg.BACKEND.startswith("libjpeg-turbo ")


@pytest.mark.parametrize("subsampling", ["420", "422", "444"])
def test_regions_are_the_whole_decode_cut_to_the_box(subsampling):
    factor = {"420": cv2.IMWRITE_JPEG_SAMPLING_FACTOR_420, "422": cv2.IMWRITE_JPEG_SAMPLING_FACTOR_422,
              "444": cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444}[subsampling]
    data = _photo(1003, 1501, IMWRITE_JPEG_SAMPLING_FACTOR=factor)   # sides not a multiple of the iMCU
    full = _cv2(data, cv2.IMREAD_COLOR)
    assert jpeg.header(data) == (1003, 1501)
    rng = np.random.default_rng(1)
    boxes = [(0, 0, 1003, 1501), (16, 32, 48, 64), (0, 1500, 1003, 1), (1002, 0, 1, 1501), (17, 3, 985, 1497)]
    boxes += [(int(x), int(y), int(rng.integers(1, 1003 - x + 1)), int(rng.integers(1, 1501 - y + 1)))
              for x, y in zip(rng.integers(0, 1003, 25), rng.integers(0, 1501, 25))]
    for x, y, w, h in boxes:
        np.testing.assert_array_equal(jpeg.decode_region(data, x, y, w, h), full[y:y + h, x:x + w], err_msg=str((x, y, w, h)))
    grey = _cv2(data, cv2.IMREAD_GRAYSCALE)
    np.testing.assert_array_equal(jpeg.decode_region(data, 17, 3, 500, 700, gray=True), grey[3:703, 17:517])


@pytest.mark.parametrize("scale", [2, 4, 8])
def test_scaled_decodes_are_opencvs_reduced_decodes(scale):
    data = _photo(1003, 1501, seed=2)
    for gray, kind in ((False, "COLOR"), (True, "GRAYSCALE")):
        ref = _cv2(data, getattr(cv2, f"IMREAD_REDUCED_{kind}_{scale}"))
        img = jpeg.decode_scaled(data, scale, gray)
        assert img.shape[:2] == (jpeg.scaled_size(1501, scale), jpeg.scaled_size(1003, scale))
        np.testing.assert_array_equal(img, ref)
        x, y = 40 // scale, 120 // scale
        np.testing.assert_array_equal(jpeg.decode_region(data, x, y, 300 // scale, 200 // scale, scale, gray),
                                      ref[y:y + 200 // scale, x:x + 300 // scale])


def test_the_fallback_gives_the_same_pixels():
    data = _photo(640, 480, seed=3)
    np.testing.assert_array_equal(jpeg._decode_region_fallback(data, 33, 21, 100, 200, 1, False),
                                  jpeg.decode_region(data, 33, 21, 100, 200))
    np.testing.assert_array_equal(jpeg._decode_region_fallback(data, 3, 2, 50, 40, 4, True),
                                  jpeg.decode_region(data, 3, 2, 50, 40, 4, True))


@pytest.mark.parametrize("orientation", range(1, 9))
def test_boxes_are_in_the_image_as_shown(orientation):
    data = _with_orientation(_photo(320, 240, seed=4), orientation)
    shown = _cv2(data, cv2.IMREAD_COLOR)          # OpenCV applies the EXIF orientation
    assert jpeg.header(data) == (shown.shape[1], shown.shape[0])
    np.testing.assert_array_equal(jpeg.decode_scaled(data), shown)
    x, y, w, h = 17, 45, 100, 61
    np.testing.assert_array_equal(jpeg.decode_region(data, x, y, w, h), shown[y:y + h, x:x + w])
    reduced = _cv2(data, cv2.IMREAD_REDUCED_COLOR_2)
    np.testing.assert_array_equal(jpeg.decode_region(data, 8, 20, 50, 30, 2), reduced[20:50, 8:58])


def test_decoding_into_a_given_buffer():
    data = _photo(400, 300, seed=5)
    buf = np.full(200 * 100 * 3 + 7, 9, np.uint8)
    img = jpeg.decode_region(data, 10, 20, 200, 100, out=buf)
    assert np.shares_memory(img, buf)
    np.testing.assert_array_equal(img, _cv2(data, cv2.IMREAD_COLOR)[20:120, 10:210])
    with pytest.raises(ValueError, match="out holds"):
        jpeg.decode_region(data, 0, 0, 400, 300, out=np.empty(10, np.uint8))


def test_corrupt_files_and_bad_boxes_raise_a_clear_error():
    data = _photo(400, 300, seed=6)
    with pytest.raises(jpeg.JpegError, match="not a readable JPEG"):
        jpeg.decode_scaled(b"")
    with pytest.raises(jpeg.JpegError, match="not a readable JPEG"):
        jpeg.decode_scaled(b"\xff\xd8" + b"garbage" * 100 + b"\xff\xd9")
    with pytest.raises(jpeg.JpegError, match="not a readable JPEG"):
        jpeg.decode_scaled(data[: len(data) // 2])                    # truncated: libjpeg's warning is an error
    broken = bytearray(data)
    sos = broken.index(b"\xff\xda")
    broken[sos + 200: sos + 260] = b"\xff\xd0" * 30                     # restart markers where none belong
    with pytest.raises(jpeg.JpegError, match="not a readable JPEG"):
        jpeg.decode_scaled(bytes(broken))
    with pytest.raises(jpeg.JpegError, match="not inside the 400×300 image"):
        jpeg.decode_region(data, 390, 0, 20, 10)
    with pytest.raises(jpeg.JpegError, match="scale_denom"):
        jpeg.decode_scaled(data, 3)
    huge = bytearray(data)
    sof = huge.index(b"\xff\xc0")
    huge[sof + 5: sof + 9] = (60000).to_bytes(2, "big") + (60000).to_bytes(2, "big")
    with pytest.raises(jpeg.JpegError, match="more than any camera"):
        jpeg.decode_scaled(bytes(huge))
    np.testing.assert_array_equal(jpeg.decode_scaled(data), _cv2(data, cv2.IMREAD_COLOR))   # still works after errors


def test_the_decode_releases_the_gil():
    """While one thread decodes, another runs Python: it counts loop turns while the decoding
    thread is inside the C call (a decode holding the GIL would leave it at ~0)."""
    data = _photo(3000, 2000, seed=7)
    inside = threading.Event()
    done = threading.Event()
    turns = [0]

    def decode():
        for _ in range(5):
            inside.set()
            jpeg.decode_scaled(data)
            inside.clear()
        done.set()

    t = threading.Thread(target=decode)
    t.start()
    while not done.is_set():
        if inside.is_set():
            turns[0] += 1
    t.join()
    assert turns[0] > 100, turns[0]
