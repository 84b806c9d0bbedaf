"""68-point landmark detectors (paper §5.1: "two sets of 2D facial landmarks p_1,i and p_2,i").

The paper uses OpenFace; we offer two backends with the same output, the iBUG 68-point layout
(0-based, jaw 0–16, brows 17–26, nose 27–35, subject's right eye 36–41, left eye 42–47, lips
48–67) in full-resolution pixel coordinates ((0, 0) = centre of the top-left pixel):

- ``dlib``: HOG face detection on a reduced image (1/8 of an 18 MP photo, falling back to 1/4
  and 1/2), then dlib's 68-point shape predictor (Kazemi & Sullivan 2014, the model of
  ``face_recognition_models``) at full resolution. The model was trained on iBUG 300-W, whose
  terms exclude commercial use (see ``avatarbooth licences``).
- ``mediapipe``: BlazeFace (``face_detection_short_range.tflite``) and the 468-point face mesh
  (``face_landmark.tflite``), both Apache-2.0, run by OpenCV's TFLite importer (no TensorFlow),
  then mapped to the 68 points with the published correspondence of P. Yan,
  "Mediapipe_2_Dlib_Landmarks" (2024). The ``.tflite`` files ship in ``assets/models/mediapipe``
  (:mod:`avatarbooth.models`; origin and licence in ``assets/models/LICENSES.md``).

Models are loaded once per process; both backends may be called from several threads at once
(dlib releases the GIL; OpenCV nets and dlib HOG detectors are kept one per thread).
"""
from __future__ import annotations

import os
import threading
from dataclasses import dataclass, field
from pathlib import Path
import numpy as np
from avatarbooth.imagesize import check_image_header

BACKENDS = ("dlib", "mediapipe")
N_POINTS = 68
#: outer eye corners (0-based), the NME normaliser and the head-pose points with the nose base
OUTER_EYE_CORNERS = (36, 45)
NOSE_BASE = 33


class LandmarkError(ValueError):
    """A photo cannot give landmarks (no face, unreadable JPEG, ...); the message names the photo
    and what the operator should do. The landmark node turns it into a StageFailure."""


@dataclass
class Face:
    """One detected face.

    Attributes:
        box: (x0, y0, x1, y1) detection box, full-resolution pixels.
        score: detector confidence (dlib: HOG SVM margin; mediapipe: probability).
        points: (68, 2) float64 iBUG landmarks, full-resolution pixels.
    """

    box: tuple[float, float, float, float]
    score: float
    points: np.ndarray
    extra: dict = field(default_factory=dict)

    @property
    def area(self) -> float:
        x0, y0, x1, y1 = self.box
        return max(0.0, x1 - x0) * max(0.0, y1 - y0)

    def to_json(self) -> dict:
        return {
            "box": [round(float(v), 2) for v in self.box],
            "score": round(float(self.score), 4),
            "points": np.round(self.points, 2).tolist(),
        }


# ----------------------------------------------------------------------------- decoding

#: the largest photo decoded (the station's DSLRs give 18 MP; a bigger header is a corrupt file)
MAX_PHOTO_PIXELS = 100_000_000


def decode_image(data: bytes, where: str = "photo") -> np.ndarray:
    """JPEG (or PNG/PPM) bytes -> (H, W, 3) uint8 BGR, EXIF orientation applied.

    Raises LandmarkError naming ``where`` for empty, non-image, corrupt or truncated files. A
    JPEG must end with its EOI marker: OpenCV decodes a truncated file into a grey-padded image
    without an error, which would give wrong landmarks silently.
    """
    import cv2

    data = bytes(data) if not isinstance(data, (bytes, bytearray)) else data
    if not data:
        raise LandmarkError(f"{where}: the file is empty; capture again (check the camera's card and cable)")
    is_jpeg = data[:2] == b"\xff\xd8"
    if is_jpeg and not data.rstrip(b"\x00")[-2:] == b"\xff\xd9":
        raise LandmarkError(f"{where}: the JPEG is truncated (no end-of-image marker, {len(data)} bytes); "
                            "the transfer from the camera was cut off — capture again")
    check_image_header(data, MAX_PHOTO_PIXELS, where, LandmarkError)
    try:
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    except cv2.error:
        img = None
    if img is None:
        kind = "JPEG" if is_jpeg else "image (not a JPEG)"
        raise LandmarkError(f"{where}: not a readable {kind}; the file is corrupt — capture again")
    return img


def read_image_file(path: str | os.PathLike) -> np.ndarray:
    """Read an image file into (H, W, 3) BGR, raising LandmarkError naming the path."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise LandmarkError(f"{p}: cannot read ({exc.strerror})") from None
    return decode_image(data, str(p))


_lock = threading.RLock()


class ObjectPool:
    """Objects that must not be shared between threads at once (dlib HOG detectors, cv2.dnn nets)
    but are costly to build: ``with pool.take() as obj`` lends one, building another only when
    all are in use."""

    def __init__(self, factory) -> None:
        import queue

        self._factory = factory
        self._free: "queue.SimpleQueue" = queue.SimpleQueue()
        self._free.put(factory())

    def take(self):
        import contextlib
        import queue

        @contextlib.contextmanager
        def lend():
            try:
                obj = self._free.get_nowait()
            except queue.Empty:
                obj = self._factory()
            try:
                yield obj
            finally:
                self._free.put(obj)

        return lend()


# ----------------------------------------------------------------------------- registry

_backends: dict[str, object] = {}


def get_backend(name: str = "dlib"):
    """The backend ``name`` ("dlib" or "mediapipe"), created once per process."""
    if name not in BACKENDS:
        raise LandmarkError(f"unknown landmark backend {name!r}; choose one of {', '.join(BACKENDS)}")
    with _lock:
        if name not in _backends:
            if name == "dlib":
                from .dlib_backend import DlibBackend as backend
            else:
                from .mediapipe_backend import MediaPipeBackend as backend
            _backends[name] = backend()
        return _backends[name]
