"""The recording format: capture folders written and read back (DESIGN.md)."""
from __future__ import annotations

import numpy as np
import pytest

from avatarbooth.recording import Capture, RecordingError, list_captures, read_capture, write_capture
from tests.test_cameras import station_calibration


def make_capture(capture_id="cap-001") -> Capture:
    rng = np.random.default_rng(1)
    depth = rng.integers(500, 4000, size=(424, 512)).astype(np.uint16)
    depth[0, 0] = 0
    return Capture(
        meta={"capture_id": capture_id, "subject": "Ada", "serials": {"c1": "SER-c1"}, "notes": ""},
        calibration=station_calibration(),
        c1_jpeg=b"\xff\xd8fake-jpeg-1\xff\xd9",
        c2_jpeg=b"\xff\xd8fake-jpeg-2\xff\xd9",
        depth=depth,
        background=np.full((424, 512), 3500, np.uint16),
        truth={"height_m": 1.7},
    )


def test_write_and_read_back(tmp_path):
    cap = make_capture()
    write_capture(tmp_path / "cap-001", cap)
    back = read_capture(tmp_path / "cap-001")
    assert back.capture_id == "cap-001" and back.subject == "Ada"
    assert back.c1_jpeg == cap.c1_jpeg and back.c2_jpeg == cap.c2_jpeg
    assert back.depth.dtype == np.uint16 and np.array_equal(back.depth, cap.depth)
    assert np.array_equal(back.background, cap.background)
    assert back.truth == {"height_m": 1.7}
    assert "captured_at" in back.meta
    assert list_captures(tmp_path) == [tmp_path / "cap-001"]
    assert not [p for p in (tmp_path / "cap-001").iterdir() if ".tmp" in p.name]


def test_missing_file_is_named(tmp_path):
    write_capture(tmp_path / "c", make_capture())
    (tmp_path / "c" / "c2.jpg").unlink()
    with pytest.raises(RecordingError, match="c2.jpg is missing"):
        read_capture(tmp_path / "c")


def test_corrupt_depth_is_named(tmp_path):
    write_capture(tmp_path / "c", make_capture())
    (tmp_path / "c" / "depth.png").write_bytes(b"not a png")
    with pytest.raises(RecordingError, match="depth.png"):
        read_capture(tmp_path / "c")


def test_eight_bit_depth_is_rejected(tmp_path):
    import cv2

    write_capture(tmp_path / "c", make_capture())
    cv2.imwrite(str(tmp_path / "c" / "background.png"), np.zeros((424, 512), np.uint8))
    with pytest.raises(RecordingError, match="16-bit"):
        read_capture(tmp_path / "c")
