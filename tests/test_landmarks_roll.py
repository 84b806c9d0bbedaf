"""Rolled heads: the turned-photo sweep of the dlib backend (nodes/landmark_detector/roll.py)."""
import numpy as np

from avatarbooth.nodes.landmark_detector.backends import Face
from avatarbooth.nodes.landmark_detector.evaluate import rolled
from avatarbooth.nodes.landmark_detector.roll import detect_rolled, face_turned_back, turned


def _face(points, score, **extra):
    lo, hi = points.min(0), points.max(0)
    return Face((*lo, *hi), score, points, extra)


def test_turn_and_back_is_identity():
    img = np.zeros((120, 200, 3), np.uint8)
    pts = np.random.default_rng(0).uniform(20, 100, (68, 2))
    out, A = turned(img, 25.0)
    f = face_turned_back(_face(pts @ A[:, :2].T + A[:, 2], 1.0), A)
    assert np.allclose(f.points, pts, atol=1e-9)
    assert f.extra["roll_turn_deg"] == -25.0 or abs(abs(f.extra["roll_turn_deg"]) - 25.0) < 1e-6
    # the evaluation's rolled photos use the same geometry
    _, p2 = rolled(img, pts, 25.0)
    assert np.allclose(p2, pts @ A[:, :2].T + A[:, 2])


def test_a_confident_upright_face_is_kept_without_turning():
    calls = []
    up = [_face(np.random.default_rng(1).uniform(0, 50, (68, 2)), 1.2)]
    out = detect_rolled(lambda img: calls.append(1) or [], np.zeros((60, 60, 3), np.uint8), up, 0.5)
    assert out == up and not calls


def test_a_turned_hog_face_replaces_a_weak_or_mediapipe_one():
    img = np.zeros((200, 200, 3), np.uint8)
    pts = np.random.default_rng(2).uniform(60, 140, (68, 2))

    def detect(turned_img):
        # whatever the turn, the detector finds the face upright there with a HOG margin 0.3
        A = turned_boxes.pop(0)
        return [_face(pts @ A[:, :2].T + A[:, 2], 0.3)]

    turned_boxes = [turned(img, a)[1] for a in (-25.0, 25.0)]
    wrong = _face(pts + 5.0, 0.8, box_from="mediapipe")
    out = detect_rolled(detect, img, [wrong], 0.5)
    assert len(out) == 1 and "box_from" not in out[0].extra
    assert np.allclose(out[0].points, pts, atol=1e-6)
