"""Glasses and beards: ``synth --glasses`` / ``--beard`` and the landmark evaluation on them."""
from __future__ import annotations

import numpy as np
import pytest

from avatarbooth.synth.accessories import (beard_mask, brow_colour_bgr, draw_glasses, paint_beard,
                                           paint_glasses)


def _disk_mean(img, c, r=6):
    x, y = np.round(c).astype(int)
    return img[y - r:y + r + 1, x - r:x + r + 1].astype(float).mean(axis=(0, 1))


def test_glasses_frame_the_eyes_and_leave_the_mouth(template_rig):
    p = np.asarray(template_rig.p_ref, float)
    skin = np.full((1024, 1024, 3), (120, 150, 200), np.uint8)
    g = draw_glasses(np.random.default_rng(1))
    out = paint_glasses(skin, p, g)
    changed = np.any(out != skin, axis=2)
    for eye in (slice(36, 42), slice(42, 48)):
        c = p[eye].mean(axis=0)
        w = np.linalg.norm(p[eye][3] - p[eye][0])
        ys, xs = np.nonzero(changed)
        near = (np.abs(xs - c[0]) < 1.1 * w) & (np.abs(ys - c[1]) < 0.9 * w)
        assert near.sum() > 2000                         # a rim and a tinted lens round each eye
        # the rim passes outside the eye's corners, never through the eye's landmarks
        assert all(np.abs(out[int(y), int(x)].astype(int) - np.array(g.colour_bgr)).max() > 20 for x, y in p[eye])
    assert not changed[int(p[62, 1]) - 20:int(p[57, 1]) + 20, int(p[48, 0]):int(p[54, 0])].any()   # the mouth
    assert g.to_json()["rim"] == round(g.rim, 3)


def test_the_beard_covers_the_chin_and_jaw_not_the_lips_or_eyes(template_rig):
    p = np.asarray(template_rig.p_ref, float)
    m = beard_mask((1024, 1024), p)
    chin = 0.6 * p[8] + 0.4 * p[57]
    assert m[int(chin[1]), int(chin[0])] > 0.9
    assert m[int(p[66, 1]), int(p[66, 0])] < 0.2        # the lips stay bare
    assert m[int(p[40, 1]):int(p[40, 1]) + 1, :].max() < 0.05  # nothing at the eyes' height
    skin = np.full((1024, 1024, 3), (120, 150, 200), np.uint8)
    for x, y in p[17:27]:                                # dark brows: the beard's colour
        skin[int(y) - 4:int(y) + 5, int(x) - 4:int(x) + 5] = (20, 30, 40)
    colour = brow_colour_bgr(skin, p)
    assert max(colour) < 40
    light = paint_beard(skin, p, colour, 0.3, np.random.default_rng(2))
    full = paint_beard(skin, p, colour, 1.0, np.random.default_rng(2))
    base, stubble, beard = (_disk_mean(x, chin).mean() for x in (skin, light, full))
    assert base > stubble > beard                        # denser is darker
    assert np.array_equal(full[int(p[66, 1]), int(p[66, 0])], skin[int(p[66, 1]), int(p[66, 0])])


def test_synth_writes_glasses_and_a_beard_into_the_truth_and_the_labels(tmp_path, template_rig, capsys):
    import json

    from avatarbooth.nodes.landmark_detector.evaluate import capture_views
    from avatarbooth.synth.commands import synthesize

    synthesize(tmp_path / "a", 1, seed=21, dslr_scale=0.12, glasses=True, beard=0.7)
    synthesize(tmp_path / "b", 1, seed=21, dslr_scale=0.12)
    ta = json.loads((tmp_path / "a/syn-0021-000/truth.json").read_text())
    tb = json.loads((tmp_path / "b/syn-0021-000/truth.json").read_text())
    assert set(ta["extras"]["accessories"]) == {"glasses", "beard"} and tb["extras"]["accessories"] == {}
    assert ta["extras"]["accessories"]["beard"]["density"] == 0.7
    # the same subject otherwise: the 68 landmark vertices, the height and the IPD are unchanged
    assert ta["landmarks_3d"] == tb["landmarks_3d"] and ta["ipd_mm"] == tb["ipd_mm"]
    labels = [v[2] for v in capture_views(tmp_path / "a")]
    assert labels[0].endswith("glasses beard 0.7")
    from avatarbooth.cli import main

    assert main(["synth", "--out", str(tmp_path / "c"), "--beard", "2"]) == 2
    assert "--beard must be 0..1" in capsys.readouterr().err


@pytest.mark.slow
def test_dlib_finds_faces_with_glasses_and_a_full_beard(tmp_path, template_rig):
    from avatarbooth.nodes.landmark_detector.evaluate import evaluate_backends
    from avatarbooth.synth.commands import synthesize

    synthesize(tmp_path, 2, seed=21, dslr_scale=0.5, glasses=True, beard=0.9)
    r = evaluate_backends(tmp_path, ("dlib",))
    assert r["n_images"] == 4 and not r["misses"]["dlib"]
    assert r["mean_nme_inner"]["dlib"] < 0.06  # without them: about 0.03
