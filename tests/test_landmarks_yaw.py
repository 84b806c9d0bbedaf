"""Turned heads: ``synth --head-turn`` and the landmark evaluation on synthetic captures."""
from __future__ import annotations

import numpy as np
import pytest


def test_a_fixed_yaw_keeps_every_other_random_draw():
    from avatarbooth.synth.subject import head_rotation

    a, b = np.random.default_rng(5), np.random.default_rng(5)
    _, angles0 = head_rotation(a)
    R1, angles1 = head_rotation(b, yaw_deg=30.0)
    assert angles1[0] == 30.0 and angles1[1:] == angles0[1:]
    assert a.random() == b.random()  # the same numbers were drawn
    # the face's forward axis (+z) turns toward +x (the subject's left) by about 30 degrees
    f = R1 @ np.array([0.0, 0.0, 1.0])
    assert np.degrees(np.arctan2(f[0], f[2])) == pytest.approx(30.0, abs=2.0)


@pytest.fixture(scope="module")
def turned_captures(tmp_path_factory, template_rig):
    from avatarbooth.synth.commands import synthesize

    out = tmp_path_factory.mktemp("turned")
    synthesize(out, 2, seed=21, dslr_scale=0.12, head_turn_deg=30.0)
    return out


def test_turned_captures_are_two_annotated_views_each(turned_captures):
    import json

    from avatarbooth.nodes.landmark_detector.evaluate import capture_views

    views = capture_views(turned_captures)
    assert [v[2] for v in views] == ["syn-0021-000/c1 yaw +30", "syn-0021-000/c2 yaw +30",
                                     "syn-0021-001/c1 yaw -30", "syn-0021-001/c2 yaw -30"]
    for photo, truth, _ in views:
        t = json.loads((photo.parent / "truth.json").read_text())
        assert truth.shape == (68, 2)
        assert abs(t["extras"]["subject"]["pose_deg"]["Head"][0]) == 30.0
    # the head turned to the subject's left (+30) puts the nose tip (30) toward the image's
    # right of the eyes' midpoint, and to its left when turned right: the projection follows the pose
    shift = []
    for _, truth, _ in views:
        mid = 0.5 * (truth[36] + truth[45])
        shift.append((truth[30, 0] - mid[0]) / np.linalg.norm(truth[45] - truth[36]))
    assert shift[0] < -0.1 and shift[2] > 0.1 or shift[0] > 0.1 and shift[2] < -0.1


@pytest.mark.slow
def test_dlib_finds_heads_turned_30_degrees(tmp_path, template_rig):
    from avatarbooth.nodes.landmark_detector.evaluate import evaluate_backends
    from avatarbooth.synth.commands import synthesize

    synthesize(tmp_path, 2, seed=21, dslr_scale=0.5, head_turn_deg=30.0)
    r = evaluate_backends(tmp_path, ("dlib",))
    assert r["n_images"] == 4 and not r["misses"]["dlib"]
    assert r["mean_nme_inner"]["dlib"] < 0.10  # frontal synthetic views: about 0.03


def test_side_light_and_a_partly_closed_eye(tmp_path, template_rig):
    import json

    import cv2

    from avatarbooth.nodes.landmark_detector.evaluate import capture_views
    from avatarbooth.synth.commands import synthesize

    synthesize(tmp_path, 1, seed=21, dslr_scale=0.12, side_light=0.8, droop_lid_mm=0.5)
    (photo, truth, label), _ = capture_views(tmp_path)
    assert label.endswith("side light 0.8 right lid low")
    lids = json.loads((photo.parent / "truth.json").read_text())["eyelids"]
    # the right lid came down to the pupil's margin, the left stayed open
    assert lids["droop_blink_right"] > 0 and lids["mrd1_mm"][0] <= 0.75 and lids["mrd1_mm"][1] >= 2.5
    img = cv2.imread(str(photo)).astype(float).mean(2)

    def patch(c, r=4):
        x, y = np.round(c).astype(int)
        return img[y - r:y + r, x - r:x + r].mean()

    right_cheek, left_cheek = patch(0.5 * (truth[2] + truth[31])), patch(0.5 * (truth[14] + truth[35]))
    assert left_cheek > 1.3 * right_cheek  # the hard light is on the subject's left
