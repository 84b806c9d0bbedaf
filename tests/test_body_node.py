"""The body_fitter node on the runtime's inline harness: DepthFrame + FaceLandmarks -> BodyShape."""
from __future__ import annotations

import importlib
import sys
from pathlib import Path

import numpy as np
import pytest

from avatarbooth.nodes.body_fitter.limits import BODY_WEIGHT_NAMES, BodyFitError
from avatarbooth.nodes.body_fitter.node import BodyFitter
from avatarbooth.runtime import StageFailure

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_body_synth import depth_capture  # noqa: E402

testing = importlib.import_module("avatarbooth.runtime.testing")
messages = importlib.import_module("avatarbooth.messages")

PRESETS = {"suit_m": {"height_m": 1.80, "weights": {"torso_upper": 0.5, "torso_middle": 0.3, "torso_lower": 0.2}},
           "suit_f": {"height_m": 1.65, "weights": {"torso_lower": 0.4, "female": 1.0}}}


@pytest.fixture(scope="module")
def face():
    skdata = importlib.import_module("skimage.data")
    from avatarbooth.nodes.body_fitter.gender import detect_face_crop_image

    bgr = np.ascontiguousarray(skdata.astronaut()[..., ::-1])
    return detect_face_crop_image(bgr)


@pytest.fixture(scope="module")
def node():
    n = testing.InlineNode(BodyFitter, params={"body_presets": PRESETS, "limits": {"max_lateral_m": 0.2}})
    yield n
    n.close()


def depth_msg(height=1.75, **kw):
    from avatarbooth.rig import load_rig   # cached: the rig the node loaded

    d, bg, cam = depth_capture(load_rig(), height, **kw)
    return messages.DepthFrame(depth=d, background=bg, depth_camera=cam.to_dict(), serial="test")


def landmarks_msg(face):
    crop, pts = face
    return messages.FaceLandmarks(
        points_2d=np.zeros((2, 68, 2), np.float32), landmarks_3d=np.zeros((68, 3)),
        reprojection_px=np.zeros(68, np.float32), best_camera="c1", qa=[], crop=crop, crop_offset=[0, 0],
        crop_points=pts.astype(np.float32), calibration={}, backend="dlib")


def test_node_joins_depth_and_face(node, face):
    out = node.run({"DepthFrame": depth_msg(1.75), "FaceLandmarks": landmarks_msg(face)}, capture_id="c-1")
    assert len(out) == 1
    shape = out[0]
    assert shape.schema == "BodyShape"
    assert abs(shape.height_m - 1.75) < 0.015 and shape.height_method == "depth_camera"
    # one standard deviation from the depth geometry (nodes/body_fitter/uncertainty.py)
    assert 0.004 < shape.height_uncertainty_m < 0.01
    assert set(shape.weights) == set(BODY_WEIGHT_NAMES)
    assert shape.gender["label"] == "female" and shape.gender["source"] == "gender-v1.onnx"
    assert shape.weights["female"] == pytest.approx(shape.gender["female_weight"])
    assert {"gender", "body_fit"} <= set(shape.timings_ms)
    assert all(q["ok"] for q in shape.qa if q["check"].startswith("body_")), shape.qa


def test_overrides_win(node, face):
    inputs = {"DepthFrame": depth_msg(1.70, seed=5), "FaceLandmarks": landmarks_msg(face)}
    shape = node.run(inputs, overrides={"gender": "male"})[0]
    assert shape.weights["female"] == 0.0 and shape.gender["source"] == "override"
    shape = node.run(inputs, overrides={"body_preset": "suit_m"})[0]
    assert shape.height_m == 1.80 and shape.weights["torso_upper"] == 0.5 and shape.height_method == "preset:suit_m"
    assert shape.height_uncertainty_m != shape.height_uncertainty_m  # a preset's height: unknown (NaN)
    assert shape.weights["female"] == pytest.approx(shape.gender["female_weight"])   # preset has no female
    shape = node.run(inputs, overrides={"body_preset": "suit_f", "gender": "male"})[0]
    assert shape.weights["female"] == 0.0 and shape.height_m == 1.65


def test_bad_inputs_fail_the_capture_and_the_node_keeps_serving(node, face):
    good = depth_msg(1.75)
    lm = landmarks_msg(face)
    zeros = messages.DepthFrame(depth=np.zeros((424, 512), np.uint16), background=good.background,
                                depth_camera=good.depth_camera)
    with pytest.raises(StageFailure, match="no readings"):
        node.run({"DepthFrame": zeros, "FaceLandmarks": lm})
    empty = messages.DepthFrame(depth=good.background, background=good.background, depth_camera=good.depth_camera)
    with pytest.raises(StageFailure, match="no subject in front of the background plate"):
        node.run({"DepthFrame": empty, "FaceLandmarks": lm})
    # (a plate of another size than the depth map is refused by the DepthFrame schema itself;
    # segment_subject names it too, see test_body_fitter) — frames of another sensor mode:
    other = messages.DepthFrame(depth=np.full((480, 640), 2000, np.uint16),
                                background=np.full((480, 640), 3000, np.uint16), depth_camera=good.depth_camera)
    with pytest.raises(StageFailure, match="calibration is for 512x424"):
        node.run({"DepthFrame": other, "FaceLandmarks": lm})
    with pytest.raises(StageFailure, match="unknown body preset 'nope'"):
        node.run({"DepthFrame": good, "FaceLandmarks": lm}, overrides={"body_preset": "nope"})
    # a preset rescues a capture the depth fit cannot serve
    shape = node.run({"DepthFrame": empty, "FaceLandmarks": lm}, overrides={"body_preset": "suit_m"})[0]
    assert shape.height_m == 1.80 and any(q["check"] == "body_depth_fit" and not q["ok"] for q in shape.qa)
    # and the node still serves a good capture
    assert abs(node.run({"DepthFrame": good, "FaceLandmarks": lm})[0].height_m - 1.75) < 0.015


def test_clipped_subject_is_advice_not_failure(node, face):
    shape = node.run({"DepthFrame": depth_msg(1.8, shift=(0.75, 0.0), seed=2), "FaceLandmarks": landmarks_msg(face)})[0]
    bad = {q["check"] for q in shape.qa if not q["ok"]}
    assert "body_arms_in_view" in bad and "body_centred" in bad


def test_no_face_in_crop_gives_advice(node, face):
    lm = landmarks_msg(face)
    lm.crop = np.full_like(lm.crop, 90)
    lm.crop_points = np.full((68, 2), 5.0, np.float32)   # degenerate landmarks
    shape = node.run({"DepthFrame": depth_msg(1.75), "FaceLandmarks": lm})[0]
    assert shape.weights["female"] == 0.0 and shape.gender["source"] == "none"
    assert any(q["check"] == "gender_face" and not q["ok"] for q in shape.qa)


def test_bad_preset_in_launch_file_is_reported_at_setup():
    with pytest.raises(BodyFitError, match="height_m"):
        testing.InlineNode(BodyFitter, params={"body_presets": {"x": {"weights": {}}}})
