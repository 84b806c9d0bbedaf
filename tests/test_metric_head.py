"""The exported face keeps the face fit's metric shape (avatarbooth.rig.metric_head): the face
shapes' deltas are not shrunk with the body when the avatar is scaled to the subject's height."""
import numpy as np
import pytest


@pytest.fixture(scope="module")
def rig():
    from avatarbooth.rig import load_rig

    return load_rig()


def _weights(rig):
    names = list(rig.face_names)
    w = np.full(len(names), 0.5)
    # a long chin, a narrow and short face: the shapes whose size the body's scale used to shrink
    w[names.index("chin_height")], w[names.index("head_scale_vert")], w[names.index("head_scale_horiz")] = 1.0, 0.1, 0.2
    return w


def _points(rig, x):
    x = np.asarray(x, np.float64)
    p = np.concatenate([x[rig.landmark_vertices], [x[rig.eye_vertices[k]].mean(0) for k in ("right", "left")]])
    return p - p.mean(0)


@pytest.mark.parametrize("height_m", [1.5, 1.9])
def test_baked_face_is_the_fitted_face(rig, height_m):
    from avatarbooth.gltf.identity import bake_identity

    w = _weights(rig)
    want = _points(rig, rig.face_mesh(w))
    v = np.zeros(len(rig.body_names))
    err = {}
    for metric in (False, True):
        b = bake_identity(rig, w, v, height_m, metric_shapes=metric)
        got = _points(rig, b.vertices)
        err[metric] = 1000 * np.linalg.norm(got - want, axis=1)
        chin = 1000 * (want[8, 1] - want[27, 1]), 1000 * (got[8, 1] - got[27, 1])
        assert abs(float(b.vertices[:, 1].max()) - height_m) < 0.05      # the helmet may top the head
        if metric:
            assert abs(b.head_rms_m * 1000 - np.sqrt((err[True] ** 2).mean())) < 1e-3
            assert abs(chin[0] - chin[1]) < 0.5, f"nose-top-to-chin {chin[1]:.1f} mm, fitted {chin[0]:.1f} mm"
    # the shrunk shapes were up to 8.7 mm off at 1.5 m (1.5 mm at 1.9 m); kept at size, none
    assert err[True].max() < 0.05, f"baked face departs from the fitted one by {err[True].max():.2f} mm"
    assert err[True].mean() < 0.5 * err[False].mean() or height_m > 1.85


def test_the_body_keeps_its_scale(rig):
    from avatarbooth.rig.metric_head import restored_face_shapes

    d = restored_face_shapes(rig, _weights(rig), 0.75)
    chin_y = np.asarray(rig.neutral)[rig.landmark_vertices[8], 1]
    below = np.asarray(rig.neutral)[:, 1] < chin_y - 0.15      # the chest down
    assert np.abs(d[below]).max() < 1e-6
    assert np.abs(d).max() > 0.003                                # the face shapes at 1/4 more size
