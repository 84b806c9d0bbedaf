"""The exported head keeps the face fit's metric shape (avatarbooth.rig.metric_head): the face
shapes' deltas are not shrunk with the body when the avatar is scaled to a short subject."""
import numpy as np
import pytest


@pytest.fixture(scope="module")
def rig():
    from avatarbooth.rig import load_rig

    return load_rig()


@pytest.mark.parametrize("height_m", [1.5, 1.9])
def test_baked_face_is_the_fitted_face(rig, height_m):
    from avatarbooth.nodes.exporter.export import bake_avatar, get_template

    names = list(rig.face_names)
    w = np.full(len(names), 0.5)
    # a long chin, a narrow and short face: the shapes whose size the body scale used to shrink
    w[names.index("chin_height")], w[names.index("head_scale_vert")], w[names.index("head_scale_horiz")] = 1.0, 0.1, 0.2
    baked, _ = bake_avatar(rig, w, np.zeros(len(rig.body_names)), height_m, get_template(rig))
    assert baked.head_rms_m < 2e-4      # the lips' slit shut is what is left
    got = np.asarray(baked.vertices, np.float64)[rig.landmark_vertices]
    want = np.asarray(rig.face_landmarks(w), np.float64)
    got, want = got - got.mean(0), want - want.mean(0)
    # the contour, brows, nose and eyes to 0.1 mm (the lips' slit is shut by up to 1.5 mm)
    err_mm = 1000 * np.linalg.norm(got[:48] - want[:48], axis=1)
    assert err_mm.max() < 0.1, f"baked face departs from the fitted one by {err_mm.max():.2f} mm"
    chin = 1000 * (want[8, 1] - want[27, 1]), 1000 * (got[8, 1] - got[27, 1])
    assert abs(chin[0] - chin[1]) < 0.1, f"nose-top-to-chin {chin[1]:.1f} mm, fitted {chin[0]:.1f} mm"


def test_metric_head_blends_into_the_body(rig):
    from avatarbooth.rig.metric_head import metric_head

    v = np.asarray(rig.body_mesh(np.full(len(rig.face_names), 0.5), np.zeros(len(rig.body_names)), 1.6), np.float64)
    out, rms = metric_head(rig, v, np.full(len(rig.face_names), 0.5))
    assert rms < 1e-6
    body = np.asarray(rig.head_weight) == 0
    assert np.array_equal(out[body], v[body])      # below the neck nothing moves
    moved = np.linalg.norm(out - v, axis=1)
    assert moved[~body].max() > 0.01               # the head gets its metric size back (1.6 m: s = 0.8)
