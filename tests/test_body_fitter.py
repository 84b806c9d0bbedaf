"""Tests of the depth-based body fit (paper §5.3.1) on synthetic depth maps of our own making
(the template rig rendered into the depth camera, and flat boxes)."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from avatarbooth.cameras import Camera
from avatarbooth.nodes.body_fitter.height import height_from_depth_camera, metric_from_pixels
from avatarbooth.nodes.body_fitter.limits import BodyFitError, BodyLimits, TORSO_NAMES
from avatarbooth.nodes.body_fitter.presets import combine_body_shape, gender_override
from avatarbooth.nodes.body_fitter.ratios import rig_body_ratios
from avatarbooth.nodes.body_fitter.render import render_depth, simulate_depth_frame, station_plate
from avatarbooth.nodes.body_fitter.segmentation import fill_holes, row_largest_segments, segment_subject
from avatarbooth.nodes.body_fitter.stage import BodyFit, fit_body_shape
from avatarbooth.nodes.body_fitter.torso import eq4_weight

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_body_synth import depth_capture, true_top


@pytest.fixture(scope="module")
def rig(template_rig):
    return template_rig


def box_scene(depth_camera, boxes, wall_z=-1.2):
    """Depth/plate of axis-aligned boxes (x0, x1, y0, y1, z) — flat cut-outs facing the camera."""
    plate = station_plate(depth_camera, wall_z=wall_z)
    w, h = depth_camera.image_size
    z = np.zeros((h, w), np.float32)
    for x0, x1, y0, y1, zz in boxes:
        verts = np.array([[x0, y0, zz], [x1, y0, zz], [x1, y1, zz], [x0, y1, zz]], float)
        part = render_depth(verts, np.array([[0, 1, 2], [0, 2, 3]]), depth_camera)
        z = np.where((part > 0) & ((z == 0) | (part < z)), part, z)
    return simulate_depth_frame(z, plate, noise=False)


def t_pose_boxes(height=1.7, arms=True):
    h = height
    boxes = [(-0.08, 0.08, 0.87 * h, h, 0.0),          # head + neck
             (-0.18, 0.18, 0.47 * h, 0.87 * h, 0.05),   # torso
             (-0.16, -0.04, 0.0, 0.48 * h, 0.03), (0.04, 0.16, 0.0, 0.48 * h, 0.03)]  # legs
    if arms:
        boxes += [(-0.5 * h, 0.5 * h, 0.78 * h, 0.83 * h, 0.0)]
    else:
        boxes += [(-0.26, -0.19, 0.45 * h, 0.82 * h, 0.0), (0.19, 0.26, 0.45 * h, 0.82 * h, 0.0)]
    return boxes


def qa_by_check(qa):
    return {q["check"]: q for q in qa}


# -- pure pieces ------------------------------------------------------------------------------


def test_row_largest_segments():
    m = np.array([[0, 1, 1, 0, 1, 1, 1, 0],
                  [0, 0, 0, 0, 0, 0, 0, 0],
                  [1, 1, 1, 1, 1, 1, 1, 1],
                  [1, 0, 1, 0, 1, 0, 1, 1]], bool)
    assert row_largest_segments(m).tolist() == [3, 0, 8, 2]


def test_eq3_and_eq4():
    assert metric_from_pixels(365, 1.9, 365.0) == pytest.approx(1.9)
    assert eq4_weight(0.20, 0.18, 0.22) == pytest.approx(0.5)
    assert eq4_weight(0.30, 0.18, 0.22) == 1.0      # clamped
    assert eq4_weight(0.10, 0.18, 0.22) == 0.0


def test_fill_holes():
    m = np.zeros((9, 9), bool)
    m[2:7, 2:7] = True
    m[4, 4] = False
    m[0, 0] = False
    out = fill_holes(m)
    assert out[4, 4] and not out[0, 0] and out.sum() == 25


# -- segmentation -----------------------------------------------------------------------------


def test_segmentation_of_a_box_body(depth_camera):
    d, bg = box_scene(depth_camera, t_pose_boxes(1.7))
    seg = segment_subject(d, bg, depth_camera)
    # everything at 1.85–1.9 m depth
    assert 1.84 < seg.d_sub < 1.91
    top = depth_camera.project(np.array([[0.0, 1.7, 0.0]]))[0, 1]
    assert abs(seg.bbox[0] - top) <= 1.5
    assert seg.second_area_ratio == 0.0


def test_unknown_pixels_are_handled(depth_camera):
    d, bg = box_scene(depth_camera, t_pose_boxes(1.7))
    seg0 = segment_subject(d, bg, depth_camera)
    d2, bg2 = d.copy(), bg.copy()
    # the plate has no reading behind the torso: the subject's reading there is plausible -> foreground
    r, c = np.nonzero(seg0.mask)
    bg2[r[: len(r) // 3], c[: len(c) // 3]] = 0
    # holes without reading inside the body, and dropouts everywhere
    rng = np.random.default_rng(3)
    d2[rng.random(d2.shape) < 0.03] = 0
    d2[200:204, 250:254] = 0
    seg = segment_subject(d2, bg2, depth_camera)
    assert abs(int(seg.mask.sum()) - int(seg0.mask.sum())) < 0.02 * seg0.mask.sum()
    assert seg.mask[202, 252] == seg0.mask[202, 252]


def test_far_readings_where_plate_is_empty_are_not_subject(depth_camera):
    d, bg = box_scene(depth_camera, t_pose_boxes(1.7))
    bg2 = bg.copy()
    bg2[:, :40] = 0       # plate lost a strip of wall; the depth map still sees the wall there (3 m)
    seg = segment_subject(d, bg2, depth_camera)
    assert seg.bbox[2] > 40


# -- bad input --------------------------------------------------------------------------------


def test_zero_depth_map_is_a_clear_error(depth_camera):
    d, bg = box_scene(depth_camera, t_pose_boxes())
    with pytest.raises(BodyFitError, match="no readings"):
        segment_subject(np.zeros_like(d), bg, depth_camera)


def test_no_subject_fails(depth_camera, rig, body_ratios):
    _, bg = box_scene(depth_camera, [])
    rng = np.random.default_rng(0)
    noisy = (bg.astype(float) + rng.normal(0, 8, bg.shape)).clip(0, 65535).astype(np.uint16)
    with pytest.raises(BodyFitError, match="no subject in front of the background plate"):
        fit_body_shape(noisy, bg, depth_camera, rig, ratios=body_ratios)


def test_plate_of_another_size(depth_camera):
    d, bg = box_scene(depth_camera, t_pose_boxes())
    with pytest.raises(BodyFitError, match="background plate is 640x480"):
        segment_subject(d, np.zeros((480, 640), np.uint16) + 3000, depth_camera)


def test_calibration_of_another_size(depth_camera):
    d, bg = box_scene(depth_camera, t_pose_boxes())
    small = Camera((320, 240), depth_camera.K, depth_camera.dist, depth_camera.R, depth_camera.t)
    with pytest.raises(BodyFitError, match="calibration is for 320x240"):
        segment_subject(d, bg, small)


def test_clipped_subject_gives_qa_advice(rig, depth_camera, body_ratios):
    # 60 cm to the side: an arm leaves the frame
    d, bg, _ = depth_capture(rig, 1.8, shift=(0.75, 0.0), seed=2)
    fit = fit_body_shape(d, bg, depth_camera, rig, ratios=body_ratios)
    q = qa_by_check(fit.qa)
    assert not q["body_arms_in_view"]["ok"] and "cut off" in q["body_arms_in_view"]["advice"]
    assert not q["body_centred"]["ok"]
    # head above the frame: a sensor mounted too low (0.75 m) and tilted down sees no head top
    from avatarbooth.cameras import intrinsics, look_at

    R, t = look_at(np.array([0.0, 0.75, 1.9]), np.array([0.0, 0.35, 0.0]))
    low = Camera((512, 424), intrinsics(365.0, (512, 424)), np.zeros(5), R, t)
    d, bg, _ = depth_capture(rig, 1.95, camera=low, seed=3)
    fit = fit_body_shape(d, bg, low, rig)
    q = qa_by_check(fit.qa)
    assert not q["body_head_in_view"]["ok"] and "head is cut off" in q["body_head_in_view"]["advice"]


def test_unknown_limit_is_rejected():
    with pytest.raises(BodyFitError, match="unknown body_fitter limit"):
        BodyLimits.from_params({"tolerance": 0.05})
    assert BodyLimits.from_params({"tolerance_m": 0.04}).tolerance_m == 0.04


# -- QA ---------------------------------------------------------------------------------------


def test_qa_t_pose_and_second_person(depth_camera, rig, body_ratios):
    d, bg = box_scene(depth_camera, t_pose_boxes(1.7, arms=True))
    fit = fit_body_shape(d, bg, depth_camera, rig, ratios=body_ratios)
    q = qa_by_check(fit.qa)
    assert q["body_t_pose"]["ok"] and q["body_one_person"]["ok"] and q["body_on_mark"]["ok"]
    d, bg = box_scene(depth_camera, t_pose_boxes(1.7, arms=False))
    q = qa_by_check(fit_body_shape(d, bg, depth_camera, rig, ratios=body_ratios).qa)
    assert not q["body_t_pose"]["ok"] and "T-pose" in q["body_t_pose"]["advice"]
    # a second person 0.9 m to the side, same size as the torso
    boxes = t_pose_boxes(1.7, arms=False) + [(0.75, 1.05, 0.0, 1.6, 0.0)]
    d, bg = box_scene(depth_camera, boxes)
    q = qa_by_check(fit_body_shape(d, bg, depth_camera, rig, ratios=body_ratios).qa)
    assert not q["body_one_person"]["ok"]


def test_qa_off_the_mark(rig, depth_camera, body_ratios):
    d, bg, _ = depth_capture(rig, 1.75, shift=(0.0, -0.35), seed=4)
    q = qa_by_check(fit_body_shape(d, bg, depth_camera, rig, ratios=body_ratios).qa)
    assert not q["body_on_mark"]["ok"] and "step forward" in q["body_on_mark"]["advice"]
    d, bg, _ = depth_capture(rig, 1.75, shift=(0.0, 0.0), seed=4)
    q = qa_by_check(fit_body_shape(d, bg, depth_camera, rig, ratios=body_ratios).qa)
    assert all(x["ok"] for x in q.values()), [x for x in q.values() if not x["ok"]]


# -- height and weights on rendered bodies ----------------------------------------------------


@pytest.mark.parametrize("height", [1.52, 1.68, 1.83, 1.97])
def test_height_from_depth_camera_is_within_a_centimetre(rig, depth_camera, body_ratios, height):
    d, bg, _ = depth_capture(rig, height, seed=int(height * 100))
    fit = fit_body_shape(d, bg, depth_camera, rig, ratios=body_ratios)
    truth = true_top(rig, height)
    assert fit.height_method == "depth_camera"
    assert abs(fit.heights_m["depth_camera"] - truth) < 0.012
    assert abs(fit.height_m - truth) < 0.012   # the height the stage reports is that one
    assert set(fit.heights_m) == {"silhouette", "depth_camera"}


def test_silhouette_top_underestimates_without_the_correction(rig, depth_camera, body_ratios):
    """The geometry the depth-camera height corrects: a ray grazing the head from below."""
    d, bg, _ = depth_capture(rig, 1.9, seed=7, noise=False)
    seg = segment_subject(d, bg, depth_camera)
    naive = BodyLimits(head_vertex_behind_front_m=0.0, head_top_radius_m=0.0)
    h_naive = height_from_depth_camera(seg, depth_camera, naive).height_m
    h = height_from_depth_camera(seg, depth_camera).height_m
    truth = true_top(rig, 1.9)
    assert h_naive < truth - 0.02          # the head top behind the face plane reads low
    assert abs(h - truth) < 0.01


def test_a_hole_at_the_torso_edge_does_not_narrow_it(rig, depth_camera, body_ratios):
    """A sensor dropout over the hip's side (no reading where the plate has one, 12 px wide, as a
    Kinect v2 loses at a silhouette edge) cuts the rows' silhouettes short; the widths are read
    across it, so the hips keep their width (it read 6 cm narrow with the rows taken as seen)."""
    from avatarbooth.nodes.body_fitter.torso import torso_regions, torso_widths

    d, bg, _ = depth_capture(rig, 1.75, seed=5)
    seg = segment_subject(d, bg, depth_camera)
    before = torso_widths(seg, depth_camera, BodyLimits(), d, bg)
    r0, r1 = torso_regions(seg, BodyLimits(), depth_camera)["torso_lower"]   # the rows torso_widths reads
    rows = slice(r0 + 2, r1 - 2)               # most of the region's rows
    left = int(np.argmax(seg.mask[(r0 + r1) // 2]))
    holed = d.copy()
    holed[rows, left - 3:left + 9] = 0          # from outside the body into it
    seg_h = segment_subject(holed, bg, depth_camera)
    assert (seg_h.bridged_row_segments[rows] > seg_h.row_segments[rows] + 1).mean() > 0.8   # the hole is there
    after = torso_widths(seg_h, depth_camera, BodyLimits(), holed, bg)
    assert after["torso_lower"] == pytest.approx(before["torso_lower"], abs=0.01), (before, after)
    assert after["torso_upper"] == pytest.approx(before["torso_upper"], abs=0.002)


def test_torso_weights_follow_the_blendshapes(rig, depth_camera, body_ratios):
    names = list(rig.body_names)

    def tol(name):
        # a weight is only as sure as the width it is read from: torso_middle widens the waist by
        # ~1.4 cm per unit weight (torso_upper/lower ~4.5/5.8 cm), so a 4 mm width error, well
        # inside the 1.5 cm the widths must hold, is ~0.3 of its weight
        response_m = (body_ratios.am[name] - body_ratios.a0[name]) * 1.75
        return max(0.2, 0.004 / abs(response_m))

    for name, value in (("torso_middle", 0.6), ("torso_lower", 0.4), ("torso_upper", 1.0)):
        v = np.zeros(4)
        v[names.index(name)] = value
        d, bg, _ = depth_capture(rig, 1.75, v=v, seed=11)
        fit = fit_body_shape(d, bg, depth_camera, rig, ratios=body_ratios)
        assert fit.weights[name] == pytest.approx(value, abs=tol(name)), (name, fit.weights, tol(name))
    # a body without the shapes: each weight within what a 4 mm width error makes of it (the
    # waist's 90th percentile reads 24.3–24.9 cm over noise seeds 12–19 of this body: middle
    # weights 0–0.26)
    d, bg, _ = depth_capture(rig, 1.75, seed=12)
    fit = fit_body_shape(d, bg, depth_camera, rig, ratios=body_ratios)
    for name in TORSO_NAMES:
        assert fit.weights[name] < tol(name), (name, fit.weights)


def test_female_compensation_keeps_torso_weights_low(rig, depth_camera, body_ratios):
    v = np.array([0, 0, 0, 1.0])
    d, bg, _ = depth_capture(rig, 1.65, v=v, seed=13)
    plain = fit_body_shape(d, bg, depth_camera, rig, ratios=body_ratios, female_weight=0.0)
    comp = fit_body_shape(d, bg, depth_camera, rig, ratios=body_ratios, female_weight=1.0)
    assert comp.weights["torso_lower"] <= plain.weights["torso_lower"]
    assert comp.weights["torso_lower"] < 0.2


def test_ratios_measured_from_the_rig(rig, depth_camera, body_ratios):
    for n in TORSO_NAMES:
        assert body_ratios.am[n] > body_ratios.a0[n] > 0.1
    assert 0.8 < body_ratios.span_ratio < 1.2
    again = rig_body_ratios(rig, depth_camera)
    assert again is body_ratios    # cached


# -- overrides --------------------------------------------------------------------------------


def test_presets_and_gender_override():
    presets = {"tall": {"height_m": 1.9, "weights": {"torso_middle": 0.5}}}
    fit = BodyFit(1.7, "depth_camera", {"depth_camera": 1.7}, {n: 0.1 for n in TORSO_NAMES}, {}, [])
    g = {"label": "female", "p_female": 0.9, "c_g": 14.0, "female_weight": 0.8, "source": "gender-v1.onnx"}
    out = combine_body_shape(fit, g, {}, presets)
    assert out["weights"]["female"] == 0.8 and out["height_m"] == 1.7
    out = combine_body_shape(fit, gender_override("male"), {"gender": "male"}, presets)
    assert out["weights"]["female"] == 0.0 and out["gender"]["source"] == "override"
    out = combine_body_shape(fit, g, {"body_preset": "tall"}, presets)
    assert out["height_m"] == 1.9 and out["weights"]["torso_middle"] == 0.5 and out["height_method"] == "preset:tall"
    with pytest.raises(BodyFitError, match="unknown body preset 'short'.*tall"):
        combine_body_shape(fit, g, {"body_preset": "short"}, presets)


def test_head_without_readings_is_advice(rig, depth_camera, body_ratios):
    """Dark hair: no readings on the top of the head -> the silhouette stops short; QA says so."""
    d, bg, _ = depth_capture(rig, 1.8, seed=21)
    seg = segment_subject(d, bg, depth_camera)
    top = seg.bbox[0]
    d2 = d.copy()
    d2[: top + 40] = 0                       # ~20 cm of head without readings (a dark hood)
    fit = fit_body_shape(d2, bg, depth_camera, rig, ratios=body_ratios)
    q = qa_by_check(fit.qa)
    assert not q["body_head_seen"]["ok"] and "hair" in q["body_head_seen"]["advice"]
    fit = fit_body_shape(d, bg, depth_camera, rig, ratios=body_ratios)
    assert qa_by_check(fit.qa)["body_head_seen"]["ok"]


def test_the_torso_regions_hold_when_the_sensor_loses_the_feet_and_hand_tips(rig, depth_camera):
    """The regions hang from the arm line, measured to a fraction of a row along the arms, down
    to the floor beneath the subject (the calibration's, at the subject's depth): a sensor that
    loses the feet's last rows to the floor and the hand tips to mixed pixels moves neither (a
    seed-13 Kinect v2 capture read its feet 4 rows short and its waist 2.15 cm narrow when the
    regions were placed on the silhouette's bottom and the median of its widest rows)."""
    from avatarbooth.nodes.body_fitter.torso import torso_region_spans, torso_widths

    d, bg, _ = depth_capture(rig, 1.75, seed=5, noise=False)
    seg = segment_subject(d, bg, depth_camera)
    lost = d.copy()
    top, bottom, left, right = seg.bbox
    lost[bottom - 3:bottom + 1] = bg[bottom - 3:bottom + 1]     # the feet's last 4 rows read as floor
    lost[:, left:left + 6] = bg[:, left:left + 6]                 # the hand tips as background
    lost[:, right - 5:right + 1] = bg[:, right - 5:right + 1]
    seg_l = segment_subject(lost, bg, depth_camera)
    assert seg_l.bbox[1] <= bottom - 3                            # the silhouette is shorter
    limits = BodyLimits()
    spans, spans_l = torso_region_spans(seg, limits, depth_camera), torso_region_spans(seg_l, limits, depth_camera)
    for name in TORSO_NAMES:
        assert np.allclose(spans[name], spans_l[name], atol=0.3), (name, spans[name], spans_l[name])
    # placed on the silhouette's bottom instead, they move by a row and more
    assert abs(torso_region_spans(seg, limits)["torso_lower"][1] - torso_region_spans(seg_l, limits)["torso_lower"][1]) > 1.0
    w, w_l = torso_widths(seg, depth_camera, limits, d, bg), torso_widths(seg_l, depth_camera, limits, lost, bg)
    for name in TORSO_NAMES:
        assert abs(w[name] - w_l[name]) < 0.0005, (name, w, w_l)   # 1.1 mm at the hips on the old placement


def test_a_floor_the_calibration_puts_away_from_the_feet_falls_back_to_the_silhouette(rig, depth_camera):
    """A depth calibration whose floor lies far from the feet the sensor sees (wrong extrinsics,
    a subject on a step): the regions are measured to the silhouette's bottom, not to that floor."""
    import dataclasses

    from avatarbooth.nodes.body_fitter.torso import body_bottom_y, floor_row_y

    d, bg, _ = depth_capture(rig, 1.75, seed=5, noise=False)
    seg = segment_subject(d, bg, depth_camera)
    assert abs(body_bottom_y(seg, depth_camera) - floor_row_y(seg, depth_camera)) < 1e-9   # agrees: the floor
    assert abs(floor_row_y(seg, depth_camera) - (seg.bbox[1] + 1)) < 12
    # the camera 0.4 m lower than calibrated: its floor row lands far below the feet
    wrong = dataclasses.replace(depth_camera, t=np.asarray(depth_camera.t, float) + depth_camera.R @ np.array([0.0, -0.4, 0.0]))
    assert abs(floor_row_y(seg, wrong) - (seg.bbox[1] + 1)) > 40
    assert body_bottom_y(seg, wrong) == seg.bbox[1] + 1.0
