"""Decoding for the purpose: DCT-scaled grey for detection, one full decode for the points — the
landmarks, pupils and crop are the naive full decode's."""
from __future__ import annotations

import numpy as np
import pytest

import cv2

from avatarbooth.nodes.landmark_detector import decode
from avatarbooth.nodes.landmark_detector.backends import LandmarkError, decode_image
from avatarbooth.nodes.landmark_detector.bench import station_calibration
from avatarbooth.nodes.landmark_detector.stereo import detect_stereo_landmarks
from avatarbooth.nodes.landmark_detector.synthetic import planar_face_photos, scaled_calibration


@pytest.fixture(scope="module")
def station():
    """(calibration at 1/4 of the real size, the two JPEGs of a planar face photographed in it)."""
    cal = scaled_calibration(station_calibration(), 4)
    return cal, planar_face_photos(cal)


@pytest.fixture(scope="module")
def cal(station):
    return station[0]


@pytest.fixture(scope="module")
def pair(station):
    return station[1]


def test_purpose_gives_the_naive_result(pair, cal):
    naive = detect_stereo_landmarks(pair[0], pair[1], cal, decode="full")
    purpose = detect_stereo_landmarks(memoryview(pair[0]), memoryview(pair[1]), cal, decode="purpose")
    assert purpose.best_camera == naive.best_camera
    # the face region decoded alone has the whole photo's pixels: the same points and crop exactly
    np.testing.assert_array_equal(purpose.points_2d, naive.points_2d)
    assert purpose.crop_offset == naive.crop_offset
    np.testing.assert_array_equal(purpose.crop, naive.crop)
    # the iris crops are warped from the region with shifted coordinates: the same up to the warp's rounding
    if naive.pupils_3d is not None:
        np.testing.assert_allclose(purpose.pupils_2d, naive.pupils_2d, atol=0.1)
        np.testing.assert_allclose(purpose.pupils_3d, naive.pupils_3d, atol=5e-4)
    w, h = cal.c1.image_size
    for cam in ("c1", "c2"):   # the face region only, not the whole photo
        assert 0 < purpose.timings_ms["decoded_mp"][cam] < 0.6 * w * h / 1e6, purpose.timings_ms["decoded_mp"]
        assert naive.timings_ms["decoded_mp"][cam] == round(w * h / 1e6, 2)
    assert "decode_reduced_ms" in str(purpose.timings_ms) or purpose.timings_ms["decode_ms"]["c1"] > 0


def test_reduced_decode_is_the_scaled_photo(pair):
    full = decode_image(pair[0], "c1.jpg")
    small = decode.decode_reduced_gray(pair[0], 8, "c1.jpg")
    h, w = full.shape[:2]
    assert small.shape == (-(-h // 8), -(-w // 8))
    ref = cv2.resize(cv2.cvtColor(full, cv2.COLOR_BGR2GRAY), (small.shape[1], small.shape[0]), interpolation=cv2.INTER_AREA)
    assert np.abs(small.astype(int) - ref.astype(int)).mean() < 4.0


def test_full_decode_matches_opencv_and_applies_exif_orientation(pair):
    ref = decode_image(pair[0], "c1.jpg")
    img = decode.decode_full(pair[0], "c1.jpg")
    assert img.shape == ref.shape and np.abs(img.astype(int) - ref.astype(int)).mean() < 1.0
    for k in range(1, 9):
        shown = decode.orient(np.arange(6).reshape(2, 3), k)
        assert shown.shape == ((2, 3) if k < 5 else (3, 2))
    # orientation 6 (rotate 90° clockwise to show): a JPEG carrying it decodes as OpenCV shows it
    exif = (b"Exif\x00\x00" + b"MM\x00\x2a\x00\x00\x00\x08" + b"\x00\x01" + b"\x01\x12\x00\x03\x00\x00\x00\x01"
            + b"\x00\x06\x00\x00" + b"\x00\x00\x00\x00")
    rotated = pair[0][:2] + b"\xff\xe1" + (len(exif) + 2).to_bytes(2, "big") + exif + pair[0][2:]
    assert decode.exif_orientation(memoryview(rotated)) == 6
    np.testing.assert_array_equal(decode.decode_full(rotated, "c1.jpg"),
                                  cv2.imdecode(np.frombuffer(rotated, np.uint8), cv2.IMREAD_COLOR))


def test_bad_files_are_named(pair):
    with pytest.raises(LandmarkError, match="c1.jpg: the file is empty"):
        decode.decode_full(b"", "c1.jpg")
    with pytest.raises(LandmarkError, match="c2.jpg: the JPEG is truncated"):
        decode.decode_reduced_gray(pair[1][: len(pair[1]) // 2], 8, "c2.jpg")
    with pytest.raises(LandmarkError, match="c1.jpg: not a readable"):
        decode.decode_full(b"\xff\xd8" + b"garbage" * 100 + b"\xff\xd9", "c1.jpg")


def test_a_reused_decode_buffer_gives_the_same_pixels_and_landmarks(pair, cal):
    """Decoding into a lent buffer (no fresh pages per photo) changes no pixel, and what the
    landmark detector returns owns its pixels: a later capture reusing the buffer leaves it alone."""
    fresh = decode.decode_full(pair[0], "c1.jpg")
    buffers = decode.DecodeBuffers(keep=1)
    with buffers.lend(fresh.nbytes + 10) as buf:
        buf[:] = 7
        img = decode.decode_full(pair[0], "c1.jpg", buf)
        assert np.shares_memory(img, buf)
        np.testing.assert_array_equal(img, fresh)
    with buffers.lend(fresh.nbytes) as again:
        assert again is buf                           # kept for the next photo
    with buffers.lend(fresh.nbytes) as a, buffers.lend(fresh.nbytes) as b:
        assert a is not b                             # two photos at once never share one
    first = detect_stereo_landmarks(pair[0], pair[1], cal)
    crop = first.crop.copy()
    second = detect_stereo_landmarks(pair[0], pair[1], cal)   # decodes into the same buffers
    assert not any(np.shares_memory(first.crop, b) for b in decode.DECODE_BUFFERS._free)
    np.testing.assert_array_equal(first.crop, crop)
    np.testing.assert_array_equal(second.crop, crop)
    np.testing.assert_array_equal(second.points_2d, first.points_2d)


def test_the_landmarks_are_handed_over_before_the_pupils(pair, cal):
    """``on_landmarks`` (the node's preview) gets the points, QA and crop while the pupils are
    still being found; the finished result is the one without the hand-over."""
    seen = []

    def early(r):
        seen.append((r.pupils_3d is None, r.points_2d.copy(), r.crop.copy()))

    whole = detect_stereo_landmarks(pair[0], pair[1], cal)
    handed = detect_stereo_landmarks(pair[0], pair[1], cal, on_landmarks=early)
    assert len(seen) == 1 and seen[0][0]                       # no pupils yet when handed over
    np.testing.assert_array_equal(seen[0][1], whole.points_2d)
    np.testing.assert_array_equal(seen[0][2], whole.crop)
    assert whole.pupils_3d is not None
    np.testing.assert_array_equal(handed.pupils_3d, whole.pupils_3d)
    assert handed.timings_ms["landmarks_ms"] <= handed.timings_ms["total_ms"]
    assert handed.timings_ms["iris_runs"]["c1"] >= 2 and handed.timings_ms["pupils_ms"]["c2"] > 0
