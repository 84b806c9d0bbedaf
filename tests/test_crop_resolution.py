"""The face crop travels at the face texture's resolution: shrunk to one crop pixel per texel
where the photo has more (an 18 MP photo gives 1.5–1.8), its points and the pupils mapped with
it, and the texture made from it the texture of the full-resolution crop."""
from __future__ import annotations

import numpy as np
import pytest

import cv2

from avatarbooth.nodes.landmark_detector.geometry import texture_resolution_crop


@pytest.fixture(scope="module")
def rig():
    from avatarbooth.rig import load_rig

    return load_rig()


def _photo_like_crop(rig, px_per_texel: float):
    """The face texture's reference image I_ref resampled to ``px_per_texel`` crop px per texel:
    a face crop of known landmarks (the layout's p_ref mapped) and known resolution."""
    ref = np.asarray(rig.reference_texture())[..., :3]
    size = int(round(ref.shape[0] * px_per_texel))
    crop = cv2.resize(np.ascontiguousarray(ref), (size, size), interpolation=cv2.INTER_CUBIC)
    s = size / ref.shape[0]
    return crop, (rig.p_ref + 0.5) * s - 0.5


def test_a_crop_with_more_pixels_than_texels_is_shrunk_to_one_per_texel(rig):
    from avatarbooth.nodes.texture_builder.checks import check_texture_inputs
    from avatarbooth.nodes.texture_builder.plan import texture_plan
    from avatarbooth.nodes.texture_builder.warp import crop_texture_scale

    crop, pts = _photo_like_crop(rig, 1.7)
    small, spts, scale = texture_resolution_crop(crop, pts, rig.p_ref, 1.0)
    assert scale[0] == pytest.approx(1 / 1.7, rel=2e-3) and scale[1] == pytest.approx(1 / 1.7, rel=2e-3)
    assert small.shape[:2] == (round(crop.shape[0] * scale[1]), round(crop.shape[1] * scale[0]))
    assert small.nbytes < 0.36 * crop.nbytes
    # the points are where the landmarks are in the shrunk pixels: the layout's own, 1 px per texel
    np.testing.assert_allclose(spts, rig.p_ref, atol=0.05)
    # the texture builder now samples it at one crop pixel per texel
    plan = texture_plan(rig, "affine", 8, 1.0)
    q = check_texture_inputs(small, spts, plan.control_ref)
    assert crop_texture_scale(q, plan.control_ref) == pytest.approx(1.0, abs=0.03)


def test_a_crop_with_fewer_pixels_than_texels_keeps_its_pixels(rig):
    crop, pts = _photo_like_crop(rig, 0.6)
    same, spts, scale = texture_resolution_crop(crop, pts, rig.p_ref, 1.0)
    assert scale == (1.0, 1.0)
    np.testing.assert_array_equal(same, crop)
    np.testing.assert_array_equal(spts, pts)
    assert not np.shares_memory(same, crop)   # its own pixels: the photo's decode buffer is reused
    full, _, unscaled = texture_resolution_crop(*_photo_like_crop(rig, 1.7), rig.p_ref, 0.0)
    assert unscaled == (1.0, 1.0) and full.shape[0] == round(1024 * 1.7)


def test_the_texture_of_the_shrunk_crop_is_the_full_crops(rig):
    """What the consumer sees does not change: the face texture from the crop as it travels
    against the texture from the full-resolution crop, inside the face mask."""
    from avatarbooth.nodes.texture_builder.plan import texture_plan
    from avatarbooth.nodes.texture_builder.stage import build_face_texture

    plan = texture_plan(rig, "affine", 8, 1.0)
    crop, pts = _photo_like_crop(rig, 1.7)
    small, spts, _ = texture_resolution_crop(crop, pts, rig.p_ref, 1.0)
    full_tex = build_face_texture(crop, pts, rig, plan=plan).image.astype(np.float32)
    small_tex = build_face_texture(small, spts, rig, plan=plan).image.astype(np.float32)
    mask = np.asarray(rig.face_mask()) > 0.5
    mask = mask if mask.ndim == 2 else mask[..., 0]
    diff = np.abs(full_tex - small_tex)[mask]
    assert diff.mean() < 1.5, diff.mean()
    assert np.percentile(diff, 99) < 12, np.percentile(diff, 99)


def test_face_landmarks_map_photo_pixels_into_the_crop():
    from avatarbooth.messages import FaceLandmarks

    pts = np.array([[1000.0, 800.0], [1400.5, 900.25]])
    lm = FaceLandmarks(points_2d=np.zeros((2, 68, 2), np.float32), landmarks_3d=np.zeros((68, 3)),
                       reprojection_px=np.zeros(68, np.float32), best_camera="c1", backend="dlib",
                       crop=np.zeros((10, 10, 3), np.uint8), crop_offset=[900, 700],
                       crop_points=np.zeros((68, 2), np.float32), crop_scale=[0.5, 0.25], calibration={})
    np.testing.assert_allclose(lm.photo_to_crop(pts), [[49.75, 24.625], [250.0, 49.6875]])
    old = FaceLandmarks(points_2d=np.zeros((2, 68, 2), np.float32), landmarks_3d=np.zeros((68, 3)),
                        reprojection_px=np.zeros(68, np.float32), best_camera="c1", backend="dlib",
                        crop=np.zeros((10, 10, 3), np.uint8), crop_offset=[900, 700],
                        crop_points=np.zeros((68, 2), np.float32), calibration={})
    assert list(old.crop_scale) == [1.0, 1.0]   # a recording without the field: full resolution
    np.testing.assert_allclose(old.photo_to_crop(pts), pts - [900, 700])


def test_the_landmark_node_forwards_the_crop_at_the_textures_resolution(tmp_path, rig):
    """The station's node on a full-size synthetic capture: the crop shrunk, its points the best
    photo's mapped, the pupils mapped into it on the iris."""
    from avatarbooth.nodes.landmark_detector.node import LandmarkDetector
    from avatarbooth.messages import StereoPair
    from avatarbooth.recording import read_capture
    from avatarbooth.runtime.testing import run_inline
    from avatarbooth.synth.commands import synthesize

    synthesize(tmp_path, 1, seed=3)
    cap = read_capture(next(p for p in tmp_path.iterdir() if p.is_dir()))
    pair = StereoPair(c1_jpeg=cap.c1_jpeg, c2_jpeg=cap.c2_jpeg, calibration=cap.calibration.to_dict())
    lm = run_inline(LandmarkDetector, {"StereoPair": pair}, {"backend": "dlib"})[0]
    assert 0.4 < lm.crop_scale[0] < 0.9 and lm.crop_scale[1] == pytest.approx(lm.crop_scale[0], rel=2e-3)
    b = 0 if lm.best_camera == "c1" else 1
    np.testing.assert_allclose(lm.photo_to_crop(lm.points_2d[b]), lm.crop_points, atol=1e-3)
    eye = 0.5 * (lm.crop_points[36] + lm.crop_points[39])
    pupil = lm.photo_to_crop(lm.pupils.points_2d[lm.best_camera])[0]
    assert np.linalg.norm(pupil - eye) < 0.25 * np.linalg.norm(lm.crop_points[36] - lm.crop_points[39])
    full = run_inline(LandmarkDetector, {"StereoPair": pair}, {"backend": "dlib", "crop_px_per_texel": 0})[0]
    assert list(full.crop_scale) == [1.0, 1.0] and full.crop.nbytes > 2.5 * lm.crop.nbytes


def test_a_bad_crop_resolution_parameter_is_named():
    from avatarbooth.nodes.landmark_detector.node import LandmarkDetector
    from avatarbooth.runtime.testing import InlineNode

    for bad in ("sharp", -1):
        with pytest.raises(ValueError, match="crop_px_per_texel"):
            InlineNode(LandmarkDetector, {"backend": "dlib", "crop_px_per_texel": bad})
