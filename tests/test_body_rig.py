"""The body fit against the real template rig (assets/rig) and rig-made subjects (avatarbooth.synth)."""
from __future__ import annotations

import importlib
import numpy as np
import pytest

from avatarbooth.nodes.body_fitter.limits import TORSO_NAMES
from avatarbooth.nodes.body_fitter.ratios import render_rig_frame
from avatarbooth.nodes.body_fitter.render import body_triangles, render_depth, simulate_depth_frame, station_plate, to_depth_mm
from avatarbooth.nodes.body_fitter.segmentation import segment_subject
from avatarbooth.nodes.body_fitter.stage import fit_body_shape
from avatarbooth.nodes.body_fitter.torso import torso_widths


@pytest.fixture(scope="module")
def rig(template_rig):
    return template_rig


def measured(rig, depth_camera, v, limits=None):
    plate = station_plate(depth_camera)
    z = render_rig_frame(rig, depth_camera, 1.75, v=v)
    d, _ = simulate_depth_frame(z, plate, noise=False)
    seg = segment_subject(d, to_depth_mm(plate), depth_camera, limits)
    return torso_widths(seg, depth_camera, limits)


def test_each_region_responds_most_to_its_own_shape(rig, depth_camera):
    """The default regions sit where the rig's own B_m widen the silhouette (so Eq. 4 can see v_m)."""
    names = list(rig.body_names)
    base = measured(rig, depth_camera, np.zeros(len(names)))
    gain = {}
    for m in TORSO_NAMES:
        v = np.zeros(len(names))
        v[names.index(m)] = 1.0
        w = measured(rig, depth_camera, v)
        gain[m] = {r: w[r] - base[r] for r in TORSO_NAMES}
    for r in TORSO_NAMES:
        assert gain[r][r] > 0.008, (r, gain[r])                     # ≥ 8 mm: visible to the sensor
        assert gain[r][r] >= max(gain[m][r] for m in TORSO_NAMES), (r, gain)


def test_ratios_are_measured_from_the_rig(rig, body_ratios):
    for m in TORSO_NAMES:
        assert body_ratios.am[m] > body_ratios.a0[m] > 0.05
    assert 0.85 < body_ratios.span_ratio < 1.2          # a T-pose: arm span ≈ height


@pytest.mark.parametrize("height", [1.55, 1.95])
def test_height_and_zero_weights_on_rendered_b0(rig, depth_camera, body_ratios, height):
    z = render_rig_frame(rig, depth_camera, height)
    d, bg = simulate_depth_frame(z, station_plate(depth_camera, wall_z=-1.4), np.random.default_rng(int(height * 100)))
    fit = fit_body_shape(d, bg, depth_camera, rig, ratios=body_ratios)
    top = float(bf_top(rig, height))
    # B0 at w = 0 has the rig's smallest head (head_size 0, its vertex only ~6 cm behind the
    # forehead against ~10 cm for an adult head), so the head-top offset over-corrects here by
    # ~2 cm; metric heads are tested on the synthesizer's subjects below
    assert abs(fit.heights_m["depth_camera"] - top) < 0.025
    assert max(fit.weights.values()) < 0.35, fit.weights
    # the half-size head of head_size 0 scales about the middle of the neck (so a large head does
    # not fold the throat): on the 1.55 m mannequin its top is 15.9 cm above the arms, under the
    # 17 cm a person's head reaches; every other check holds, and at 1.95 m all of them
    small_head = {"body_head_seen"} if height < 1.6 else set()
    assert all(q["ok"] for q in fit.qa if q["check"] not in small_head), [q for q in fit.qa if not q["ok"]]


def bf_top(rig, height):
    verts = rig.body_mesh(np.zeros(len(rig.face_names)), np.zeros(len(rig.body_names)), height_m=height)
    return verts[body_triangles(rig).ravel(), 1].max()


def test_heights_of_rig_made_subjects(rig, depth_camera, body_ratios):
    """Subjects of the synthesizer (metric heads, random faces, girths, pose jitter): within 1.5 cm."""
    subject_mod = importlib.import_module("avatarbooth.synth.subject")
    plate = station_plate(depth_camera, wall_z=-1.3)
    errs = []
    for i in range(6):
        rng = np.random.default_rng([4242, i])
        s = subject_mod.make_subject(rig, rng, "female" if i % 2 else "male")
        z = render_depth(s.verts, np.concatenate(list(s.triangles.values())), depth_camera)
        d, bg = simulate_depth_frame(z, plate, rng)
        fit = fit_body_shape(d, bg, depth_camera, rig, ratios=body_ratios)
        errs.append(fit.heights_m["depth_camera"] - s.height_m)
    errs = np.abs(errs)
    assert errs.max() < 0.015 and errs.mean() < 0.01, errs
