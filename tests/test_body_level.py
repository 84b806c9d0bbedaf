"""Torso widths on a floor seen off level (nodes/body_fitter/level.py)."""
import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest

from avatarbooth.nodes.body_fitter.floor import fit_floor_plane
from avatarbooth.nodes.body_fitter.level import level_depth_frame, levelling_homography, tilt_rotation
from avatarbooth.nodes.body_fitter.limits import BodyLimits
from avatarbooth.nodes.body_fitter.render import default_depth_camera
from avatarbooth.nodes.body_fitter.segmentation import segment_subject
from avatarbooth.nodes.body_fitter.stage import fit_body_shape
from avatarbooth.nodes.body_fitter.torso import torso_regions
from avatarbooth.synth.station import rotation_about

sys.path.insert(0, str(Path(__file__).parent))
from test_body_synth import depth_capture  # noqa: E402


def _turned(cam, pitch_deg, roll_deg):
    Rt = rotation_about(np.array([1.0, 0, 0]), np.radians(pitch_deg)) @ rotation_about(np.array([0, 0, 1.0]), np.radians(roll_deg))
    return dataclasses.replace(cam, R=np.asarray(cam.R) @ Rt), Rt


def test_the_homography_maps_the_mark_plane_to_its_level_image():
    cam = default_depth_camera()
    seen, Rt = _turned(cam, 1.5, -1.2)
    floor = type("F", (), {"normal": Rt @ np.array([0, 1.0, 0])})()
    assert np.allclose(tilt_rotation(floor.normal) @ [0, 1.0, 0], floor.normal)
    H = levelling_homography(cam, floor)
    X = np.array([[0.0, 1.45, 0.0], [0.3, 1.0, 0.0], [-0.6, 0.4, 0.0]])   # points of the plane z = 0
    seen_px = seen.project(X)
    mapped = np.c_[seen_px, np.ones(3)] @ H.T
    assert np.allclose(mapped[:, :2] / mapped[:, 2:], cam.project(X), atol=0.05)


@pytest.mark.parametrize("pitch,roll", [(1.8, 0.0), (-2.0, 1.5)])
def test_the_torso_regions_on_a_turned_floor_are_the_level_ones(template_rig, pitch, roll):
    rig = template_rig
    cam = default_depth_camera()
    limits = BodyLimits()
    d0, b0, _ = depth_capture(rig, 1.75, noise=False)
    level = torso_regions(segment_subject(d0, b0, cam, limits), limits)
    seen, _ = _turned(cam, pitch, roll)
    d1, b1, _ = depth_capture(rig, 1.75, camera=seen, noise=False)   # read with the nominal calibration
    floor = fit_floor_plane(b1, cam)
    assert floor.tilt_deg > 1.0
    turned = torso_regions(segment_subject(d1, b1, cam, limits), limits)
    ld, lb = level_depth_frame(d1, b1, cam, floor)
    levelled = torso_regions(segment_subject(ld, lb, cam, limits), limits)
    off = lambda regs: max(abs(a - b) for n in regs for a, b in zip(regs[n], level[n]))  # noqa: E731
    assert off(levelled) <= 1 < off(turned)
    # the widths (integer pixels of a clean render, 0.5 cm each) stay within two pixels
    fit, ref = fit_body_shape(d1, b1, cam, rig, limits), fit_body_shape(d0, b0, cam, rig, limits)
    assert all(abs(fit.widths_m[n] - w) < 0.011 for n, w in ref.widths_m.items())
    d, b = level_depth_frame(d0, b0, cam, fit_floor_plane(b0, cam))
    assert d is d0 and b is b0     # a level floor keeps the frame
