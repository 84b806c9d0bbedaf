"""The body fit on synthetic captures through the Kinect v2 class sensor model, fitted and
loose clothing (avatarbooth/synth/depth_noise.py, clothing.py; slow: renders whole captures)."""
from __future__ import annotations

import pytest


@pytest.mark.slow
def test_sensor_depth_captures_fit_within_the_targets_and_a_loose_shirt_is_flagged():
    from avatarbooth.nodes.body_fitter.limits import BodyLimits
    from avatarbooth.nodes.body_fitter.stage import fit_body_shape
    from avatarbooth.rig import load_rig
    from avatarbooth.synth.capture import synthesize_capture
    from avatarbooth.synth.faces import load_face_photos
    from avatarbooth.synth.options import SynthOptions

    rig = load_rig()
    photos = load_face_photos(None)
    for index in (0, 3):      # a floor 2.1 and 1.9 degrees off level in the sensor's view
        fits = {}
        for clothing in ("none", "loose"):
            capture, _ = synthesize_capture(index, 31, photos, rig, SynthOptions(
                dslr_scale=0.1, depth_noise="kinect_v2", clothing=clothing))
            fits[clothing] = fit = fit_body_shape(capture.depth, capture.background, capture.calibration.depth,
                                                  rig, BodyLimits())
            truth = capture.truth
            assert abs(fit.height_m - truth["height_m"]) < 0.01
            qa = {q["check"]: q for q in fit.qa}
            assert qa["body_fitted_clothes"]["ok"] == (clothing == "none"), qa["body_fitted_clothes"]
            assert qa["body_t_pose"]["ok"]
        for name, width in fits["none"].widths_m.items():
            assert abs(width - truth["torso_widths_m"][name]) < 0.015, (index, name)
        # the shirt widens the waist far beyond the sensor's error
        assert fits["loose"].widths_m["torso_middle"] - truth["torso_widths_m"]["torso_middle"] > 0.02
