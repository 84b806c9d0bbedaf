"""Loose clothing for the depth sensor and the torso-width truth (avatarbooth/synth/clothing.py,
body_truth.py)."""
import numpy as np
import pytest

from avatarbooth.render import vertex_normals
from avatarbooth.synth.body_truth import true_torso_widths_m
from avatarbooth.synth.clothing import Garment, loose_shirt
from avatarbooth.synth.subject import make_subject
from avatarbooth.nodes.body_fitter.render import default_depth_camera


@pytest.fixture(scope="module")
def subject_and_rig():
    from avatarbooth.rig import load_rig

    rig = load_rig()
    return make_subject(rig, np.random.default_rng([5, 0]), "male"), rig


def test_a_loose_shirt_widens_the_chest_by_its_ease_and_the_waist_by_its_drape(subject_and_rig):
    subject, rig = subject_and_rig
    cam = default_depth_camera()
    tris = np.concatenate(list(subject.triangles.values()))
    body = true_torso_widths_m(cam, subject.verts, tris)
    shirt = loose_shirt(rig, subject.verts, vertex_normals(subject.verts, tris), subject.height_m,
                        Garment(ease_m=0.02, drape=1.0))
    clothed = true_torso_widths_m(cam, shirt, tris)
    assert 0.02 < clothed["torso_upper"] - body["torso_upper"] < 0.06      # ≈ twice the ease
    assert clothed["torso_middle"] - body["torso_middle"] > clothed["torso_upper"] - body["torso_upper"]
    # the head and arms keep their skin
    head = rig.parts["head"].vertices
    assert np.allclose(shirt[head], subject.verts[head])
    assert abs(shirt[:, 1].max() - subject.verts[:, 1].max()) < 1e-9


def test_torso_width_truth_is_the_fitters_measurement(subject_and_rig):
    subject, rig = subject_and_rig
    w = true_torso_widths_m(default_depth_camera(), subject.verts, np.concatenate(list(subject.triangles.values())))
    assert set(w) == {"torso_upper", "torso_middle", "torso_lower", "body_scale_m"}
    assert 0.2 < w["torso_upper"] < 0.5 and 0.2 < w["torso_lower"] < 0.5
