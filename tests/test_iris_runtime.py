"""The iris model run by LiteRT: the points of OpenCV's DNN on the same crops, in less time,
side by side in two threads, and without the runtime's log lines on the node's stderr."""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from skimage import data as skimage_data

from avatarbooth.nodes.landmark_detector.backends import get_backend
from avatarbooth.nodes.landmark_detector.iris import IrisModel, get_iris_model
from avatarbooth.nodes.landmark_detector.mediapipe_backend import mediapipe_model_dir


@pytest.fixture(scope="module")
def face():
    bgr = np.ascontiguousarray(skimage_data.astronaut()[..., ::-1])
    return bgr, get_backend("dlib").detect(bgr)[0].points


def _opencv_iris(patch: np.ndarray) -> np.ndarray:
    """(5, 2) iris points in crop pixels of OpenCV DNN on a 64² BGR crop (the former runtime)."""
    import cv2

    net = cv2.dnn.readNetFromTFLite(str(mediapipe_model_dir() / "iris_landmark.tflite"))
    net.setInput((patch[..., ::-1].astype(np.float32) / 255.0).transpose(2, 0, 1)[None].copy())
    return net.forward("output_iris").reshape(5, 3)[:, :2]


def test_litert_gives_opencv_dnns_iris_points(face):
    import cv2

    from avatarbooth.nodes.landmark_detector.mediapipe_backend import roi_affine

    bgr, p = face
    model = get_iris_model()
    for outer, inner, flip in IrisModel.EYES:
        a, b = (p[outer], p[inner]) if not flip else (p[inner], p[outer])
        side = IrisModel.roi_scale * float(np.hypot(*(b - a)))
        angle = float(np.arctan2(*(b - a)[::-1]))
        c = model._iris_in_crop(bgr, 0.5 * (a + b), side, angle, flip)
        A = roi_affine(0.5 * (a + b), side, angle, IrisModel.size)
        if flip:
            A = np.array([[-1.0, 0, IrisModel.size], [0, 1, 0]]) @ np.vstack([A, [0, 0, 1]])
        patch = cv2.warpAffine(bgr, A, (IrisModel.size, IrisModel.size), flags=cv2.INTER_LINEAR)
        in_crop = c @ A[:, :2].T + A[:, 2]
        np.testing.assert_allclose(in_crop, _opencv_iris(patch), atol=1e-3)   # 1/1000 of a crop pixel


def test_two_threads_find_the_pupils_of_one_thread(face):
    bgr, p = face
    model = get_iris_model()
    alone = model.pupils(bgr, p)
    with ThreadPoolExecutor(2) as pool:
        both = list(pool.map(lambda eye: model.eye_pupil(bgr, p, eye), [0, 1] * 4))
    for k, pupil in enumerate(both):
        np.testing.assert_array_equal(pupil, alone[k % 2])


def test_loading_the_model_writes_nothing_to_stderr(capfd):
    IrisModel()
    assert capfd.readouterr().err == ""


def test_the_eyes_as_pool_tasks_give_the_pupils_of_the_sequential_run():
    """detect_stereo_landmarks runs each eye as a task of the photos' pool, beside the other
    photo and the triangulation: the pupils are exactly those of the same photos run on one
    thread, and each eye's iris runs and CPU time are reported."""
    from avatarbooth.nodes.landmark_detector.bench import station_calibration
    from avatarbooth.nodes.landmark_detector.stereo import detect_stereo_landmarks
    from avatarbooth.nodes.landmark_detector.synthetic import planar_face_photos, scaled_calibration

    cal = scaled_calibration(station_calibration(), 4)
    pair = planar_face_photos(cal)
    with ThreadPoolExecutor(2) as pool:
        r = detect_stereo_landmarks(pair[0], pair[1], cal, pool=pool)
    alone = detect_stereo_landmarks(pair[0], pair[1], cal)
    for k in (0, 1):
        np.testing.assert_array_equal(r.pupils_2d[k], alone.pupils_2d[k])
        np.testing.assert_array_equal(r.points_2d[k], alone.points_2d[k])
    assert sum(r.timings_ms["iris_runs"].values()) >= 4 and all(v > 0 for v in r.timings_ms["pupils_cpu_ms"].values())
