"""MediaPipe's iris landmarks on the eye crops: the pupil centres of both photos, which the face
fitter triangulates for the IPD (paper §5.2).
"""
from __future__ import annotations

import contextlib
import math
import os
import sys

import numpy as np
from .backends import LandmarkError, ObjectPool, _lock
from .mediapipe_backend import mediapipe_model_dir, roi_affine

# ----------------------------------------------------------------------------- pupils (MediaPipe iris)

def litert_interpreter(path):
    """A LiteRT (TensorFlow Lite) interpreter of the ``.tflite`` file at ``path``, tensors
    allocated, one thread (the photos' threads run the model side by side): XNNPACK's kernels
    run the iris model in a third of OpenCV DNN's time, and ``invoke`` releases the GIL."""
    try:
        from ai_edge_litert.interpreter import Interpreter
    except ImportError as exc:
        raise LandmarkError(f"the LiteRT runtime does not load ({exc}); install it with `pip install ai-edge-litert` "
                            "(or `bash tools/setup.sh`)") from None
    with _stderr_silenced():   # LiteRT writes "INFO: Created TensorFlow Lite XNNPACK delegate" without a newline
        interpreter = Interpreter(model_path=str(path), num_threads=1)
        interpreter.allocate_tensors()
    return interpreter


@contextlib.contextmanager
def _stderr_silenced():
    """File descriptor 2 sent to /dev/null for the block: the C++ runtime's own log lines would
    break the node's log records (one JSON object a line) on the same stream."""
    sys.stderr.flush()
    saved, null = os.dup(2), os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, 2)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(null)


class IrisModel:
    """MediaPipe iris landmarks (``iris_landmark.tflite``, Apache-2.0) on 64² eye crops: the pupil
    centre of each eye, found from the 68-point eye corners (any backend). Run by LiteRT
    (:func:`litert_interpreter`); its points are OpenCV DNN's to 3·10⁻⁵ crop pixels."""

    size = 64
    roi_scale = 2.3  # MediaPipe iris_landmark_landmarks_to_roi: 2.3 × the corner distance, square
    recentre_stop = 0.005  # stop re-centring once the iris moves less than this share of the crop side (~1 px)
    #: MediaPipe's crop is kept (one model run) when the iris it finds lies within this share of the
    #: crop side from the crop's centre. Chosen on the synthetic IPD sets (seed 11, 20 captures; seed 7,
    #: 6): half the eyes' first iris lies within 5 % (their re-centred pupils moved 1–3 px, the IPDs
    #: 0.5 mm at most, mean error 0.39 vs 0.40 mm), while eye corners on the lower lid's crease put
    #: it 14 % off, which is re-centred as before
    centred_enough = 0.05

    def __init__(self) -> None:
        path = mediapipe_model_dir() / "iris_landmark.tflite"
        if not path.is_file():
            raise LandmarkError(f"{path} is missing; reinstall avatarbooth (the model ships in its assets)")
        # an interpreter serves one thread at a time: one per thread that runs the model at once
        self._nets = ObjectPool(lambda: litert_interpreter(path))
        with self._nets.take() as net, self._nets.take():   # a second for the other photo's thread, built now
            self._input = net.get_input_details()[0]["index"]   # (1, 64, 64, 3) float32 RGB in [0, 1]
            self._output = {d["name"]: d["index"] for d in net.get_output_details()}["output_iris"]   # (1, 15)

    def pupil(self, bgr: np.ndarray, outer: np.ndarray, inner: np.ndarray, flip: bool,
              recentre: int = 3, stats: dict | None = None) -> np.ndarray:
        """(2,) pupil centre in image pixels of the eye between two corner points. ``flip``
        mirrors the crop for the eye on the image's right (the model sees image-left eyes);
        ``recentre`` and ``stats`` as in :meth:`iris`."""
        return self.iris(bgr, outer, inner, flip, recentre, stats)[0]

    def iris(self, bgr: np.ndarray, outer: np.ndarray, inner: np.ndarray, flip: bool,
             recentre: int = 3, stats: dict | None = None) -> np.ndarray:
        """(5, 2) the model's iris points in image pixels: the centre, then four points on the
        iris's rim, for the eye between two corner points (``flip`` as in :meth:`pupil`).

        The crop is MediaPipe's (centred between the corners, 2.3 × their distance, turned with
        them); then ``recentre`` times again centred on the iris just found. The model's answer
        depends on where the eye sits in its crop: a corner pair placed on the lower lid's crease
        rather than the lid margin (the 68-point detectors do on some eyes) leaves the eye in the
        crop's top and the model's iris several millimetres low; centred on the iris, the crop
        shows the eye as the model was trained on it. An iris found within
        :attr:`centred_enough` of the first crop's centre is kept without re-centring, as is
        one that moves less than :attr:`recentre_stop` when re-centred. ``recentre=0`` is
        MediaPipe's own crop alone. ``stats``: a dict whose ``"runs"`` counts the model runs."""
        a, b = (outer, inner) if not flip else (inner, outer)  # a: the corner on the image's left
        d = np.asarray(b, float) - np.asarray(a, float)
        angle = math.atan2(d[1], d[0])
        side = self.roi_scale * float(np.hypot(*d))
        centre = 0.5 * (np.asarray(a, float) + np.asarray(b, float))
        c = self._iris_in_crop(bgr, centre, side, angle, flip)
        runs = 1
        if float(np.hypot(*(c[0] - centre))) >= self.centred_enough * side:
            for _ in range(int(recentre)):
                moved = c[0]
                c = self._iris_in_crop(bgr, moved, side, angle, flip)
                runs += 1
                if float(np.hypot(*(c[0] - moved))) < self.recentre_stop * side:
                    break   # the iris was where the crop was centred: another pass changes nothing
        if stats is not None:
            stats["runs"] = stats.get("runs", 0) + runs
        return c

    def _iris_in_crop(self, bgr: np.ndarray, centre: np.ndarray, side: float, angle: float, flip: bool) -> np.ndarray:
        """(5, 2) iris points, image pixels, of the model run on the square crop of ``side`` pixels
        centred at ``centre`` (2,) and turned by ``angle`` radians (mirrored when ``flip``)."""
        import cv2

        A = roi_affine(centre, side, angle, self.size)
        if flip:
            A = np.array([[-1.0, 0, self.size], [0, 1, 0]]) @ np.vstack([A, [0, 0, 1]])
        patch = cv2.warpAffine(bgr, A, (self.size, self.size), flags=cv2.INTER_LINEAR)
        rgb = (patch[None, :, :, ::-1].astype(np.float32) / 255.0)
        with self._nets.take() as net:
            net.set_tensor(self._input, np.ascontiguousarray(rgb))
            net.invoke()
            iris = net.get_tensor(self._output)
        c = iris.reshape(5, 3)[:, :2].astype(np.float64)
        Ainv = cv2.invertAffineTransform(A)
        return c @ Ainv[:, :2].T + Ainv[:, 2]

    #: the eyes of the 68 points: (outer corner, inner corner, mirrored crop) of the subject's
    #: right eye (36–41, on the image's left) and left eye (42–47)
    EYES = ((36, 39, False), (45, 42, True))

    def eye_pupil(self, bgr: np.ndarray, points68: np.ndarray, eye: int, recentre: int = 3,
                  stats: dict | None = None) -> np.ndarray:
        """(2,) pupil centre in image pixels of one eye of the 68 points (68, 2) px: ``eye`` 0 the
        subject's right, 1 the left (:attr:`EYES`; ``recentre`` and ``stats`` as in :meth:`iris`)."""
        p = np.asarray(points68, float)
        outer, inner, flip = self.EYES[eye]
        return self.pupil(bgr, p[outer], p[inner], flip, recentre, stats)

    def pupils(self, bgr: np.ndarray, points68: np.ndarray, recentre: int = 3, stats: dict | None = None) -> np.ndarray:
        """(2, 2) pupil centres [subject's right (36–41), left (42–47)] in image pixels
        (``recentre`` and ``stats`` as in :meth:`iris`)."""
        return np.stack([self.eye_pupil(bgr, points68, eye, recentre, stats) for eye in (0, 1)])


_iris: list = []


def get_iris_model() -> "IrisModel":
    """The iris model (loaded once); LandmarkError naming the file when it is not installed."""
    with _lock:
        if not _iris:
            _iris.append(IrisModel())
        return _iris[0]