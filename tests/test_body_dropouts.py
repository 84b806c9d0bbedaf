"""The sensor's dropouts in the segmentation (nodes/body_fitter/segmentation.py): a hole across
an arm keeps the hand on the body; a patch without readings is no subject."""
import sys
from pathlib import Path

import numpy as np

from avatarbooth.nodes.body_fitter.limits import BodyLimits
from avatarbooth.nodes.body_fitter.ratios import arm_span_px
from avatarbooth.nodes.body_fitter.segmentation import segment_subject

sys.path.insert(0, str(Path(__file__).parent))
from test_body_fitter import box_scene, t_pose_boxes  # noqa: E402


def test_a_hole_across_the_forearm_keeps_the_hand_and_the_span(depth_camera):
    d, bg = box_scene(depth_camera, t_pose_boxes())
    limits = BodyLimits()
    whole = segment_subject(d, bg, depth_camera, limits)
    cut = d.copy()
    c = whole.bbox[3] - 25                          # 25 px in from the right hand's tip
    cut[:, c - 6:c + 6] = 0                          # no readings in a 12 px band: the arm is cut
    seg = segment_subject(cut, bg, depth_camera, limits)
    assert seg.bbox[3] == whole.bbox[3]              # the hand beyond the hole is still the body's
    assert abs(arm_span_px(seg) - arm_span_px(whole)) <= 1
    assert seg.second_area_ratio == 0.0


def test_a_patch_without_readings_does_not_take_the_subjects_place(depth_camera):
    d, bg = box_scene(depth_camera, t_pose_boxes())
    limits = BodyLimits()
    whole = segment_subject(d, bg, depth_camera, limits)
    blinded = d.copy()
    blinded[:150, :90] = 0                           # a sunlit corner: larger than the body, no readings
    seg = segment_subject(blinded, bg, depth_camera, limits)
    assert seg.bbox == whole.bbox and np.array_equal(seg.mask, whole.mask)


def test_a_torso_mostly_without_readings_fails_with_what_to_do(depth_camera, template_rig):
    import pytest

    from avatarbooth.nodes.body_fitter.limits import BodyFitError
    from avatarbooth.nodes.body_fitter.stage import fit_body_shape

    d, bg = box_scene(depth_camera, t_pose_boxes())
    seg = segment_subject(d, bg, depth_camera, BodyLimits())
    top, bottom = seg.bbox[:2]
    r0, r1 = top + int(0.25 * (bottom - top)), top + int(0.45 * (bottom - top))
    c = int(np.median(np.nonzero(seg.mask[r0:r1])[1]))
    dark = d.copy()
    rng = np.random.default_rng(1)
    torso = np.zeros_like(seg.mask)
    torso[r0:r1, c - 25:c + 25] = True
    dark[torso & seg.mask & (rng.random(d.shape) < 0.6)] = 0    # a dark top: 60 % of its readings missing
    with pytest.raises(BodyFitError, match="depth has holes at the torso.*dark or shiny top"):
        fit_body_shape(dark, bg, depth_camera, template_rig, BodyLimits())


def test_arms_at_different_heights_keep_the_whole_span(depth_camera):
    """No row crosses both arms when one is held a little higher than the other; the span is
    still hand tip to hand tip (the T-pose check compares it with the height)."""
    h = 1.7
    boxes = t_pose_boxes(h, arms=False)[:4]          # head and neck, torso, legs
    boxes += [(-0.5 * h, -0.17, 0.80 * h, 0.84 * h, 0.0), (0.17, 0.5 * h, 0.74 * h, 0.78 * h, 0.0)]
    d, bg = box_scene(depth_camera, boxes)
    seg = segment_subject(d, bg, depth_camera, BodyLimits())
    widest_row = float(seg.bridged_row_segments[seg.bbox[0]:seg.bbox[1] + 1].max())
    assert arm_span_px(seg) == seg.bbox[3] - seg.bbox[2] + 1
    assert arm_span_px(seg) > 1.5 * widest_row
