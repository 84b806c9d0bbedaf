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


def test_photo_shape_offsets_give_the_photo_exact_proportions():
    """The residual offsets move the detector's 68 points of face_mesh(w) onto a photo the 15
    weights cannot express, leave the skull and neck alone and keep each eyeball rigid."""
    pytest.importorskip("scipy")
    from avatarbooth.likeness.metrics import shape_nme
    from avatarbooth.rig import load_rig
    from avatarbooth.synth.photo_shape import detector_landmark_model, photo_face_weights, photo_shape_offsets

    rig = load_rig()
    base, B = detector_landmark_model(rig)
    rng = np.random.default_rng(7)
    w_true = rng.uniform(0.2, 0.8, len(rig.face_names))
    xy = base + np.tensordot(w_true, B, 1)
    xy = xy + rng.normal(0.0, 0.003, xy.shape)                 # 3 mm of shape beyond the rig's
    photo = 4000.0 * (xy * [1.0, -1.0]) + [600.0, 700.0]
    w = photo_face_weights(rig, photo)
    off = photo_shape_offsets(rig, w, photo)

    def frontal(offsets):
        m = base + np.tensordot(w, B, 1)
        lv = rig.landmark_vertices
        return (m + offsets[lv, :2]) * [1.0, -1.0]

    before = shape_nme(frontal(np.zeros_like(off)), photo)
    after = shape_nme(frontal(off), photo)
    assert before > 0.02 and after < 0.3 * before
    M = rig.face_mesh(w)
    crown = rig.parts["head"].vertices.start + int(np.argmax(M[rig.parts["head"].vertices, 1]))
    assert np.linalg.norm(off[crown]) < 1e-6
    assert np.all(off[:, 2] == 0.0)
    for side in ("left", "right"):
        e = off[rig.eye_vertices[side]]
        assert np.ptp(e, axis=0).max() < 1e-12                  # the eyeball moves rigidly


def test_the_face_photo_is_lit_once():
    """Vertices textured by the face photo get the soft boxes' frontal level, not a second
    Lambert shading on top of the photo's own; the rest keeps Lambert shading."""
    from avatarbooth.rig import load_rig
    from avatarbooth.synth.dslr import photo_lit_weight, soft_box_shading
    from avatarbooth.synth.textures import synthesis_mask

    rig = load_rig()
    a = photo_lit_weight(rig, synthesis_mask(rig, rig.face_mask()))
    nose = rig.landmark_vertices[30]
    assert a[nose] > 0.95 and a[: rig.parts["body"].vertices.stop].max() == 0.0
    n = np.zeros((len(a), 3))
    n[:, 0] = 1.0                                               # every normal to the side
    lit = soft_box_shading(None, rig, n, np.random.default_rng(1), a)
    plain = soft_box_shading(None, rig, n, np.random.default_rng(1))
    front = soft_box_shading(None, rig, np.array([[0.0, 0.0, 1.0]]), np.random.default_rng(1))[0]
    assert abs(lit[nose] - front) < 0.05 * front and abs(lit[nose] - plain[nose]) > 0.05
    assert np.allclose(lit[a == 0], plain[a == 0])
