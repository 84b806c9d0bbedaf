"""synth --photo-shape: face weights fitted to a photo's landmarks recover the shape that drew them."""
from __future__ import annotations

import numpy as np
import pytest


def test_photo_face_weights_recover_the_drawing_weights():
    pytest.importorskip("scipy")
    from avatarbooth.rig import load_rig
    from avatarbooth.synth.photo_shape import detector_landmark_model, photo_face_weights

    rig = load_rig()
    base, B = detector_landmark_model(rig)
    rng = np.random.default_rng(5)
    k = rig.face_names.index("head_size")
    w_true = rng.uniform(0.2, 0.8, len(rig.face_names))
    w_true[k] = 0.5
    xy = base + np.tensordot(w_true, B, 1)                     # metres, y up
    a = np.radians(4.0)
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    photo = 4000.0 * (xy * [1.0, -1.0]) @ R.T + [600.0, 700.0]  # image px, y down
    w = photo_face_weights(rig, photo)
    assert w[k] == 0.5 and np.all((0 <= w) & (w <= 1))
    shape_weights = [i for i in range(len(w)) if i != k]
    assert np.sqrt(np.mean((w[shape_weights] - w_true[shape_weights]) ** 2)) < 0.12
    # a random guess is far worse
    assert np.sqrt(np.mean((0.5 - w_true[shape_weights]) ** 2)) > 0.12
