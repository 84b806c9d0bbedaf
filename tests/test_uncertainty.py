"""Height and IPD uncertainties: the geometry's propagation, and their way into avatar.json and the console."""
import json
import math

import numpy as np
import pytest

from avatarbooth.uncertainty import sidecar_uncertainties, signed_stats, uncertainty_extras


def test_ipd_uncertainty_from_the_stereo_geometry():
    from avatarbooth.nodes.face_fitter.ipd import PUPIL_PIXEL_SIGMA, far_pd_uncertainty_mm
    from avatarbooth.synth.station import station_calibration

    cal = station_calibration(None)
    P = np.array([[-0.031, 1.6, 0.1], [0.031, 1.6, 0.1]])
    s = far_pd_uncertainty_mm(P, (cal.c1, cal.c2))
    # two views at ≈ 1.9 m, f ≈ 12,786 px: σ_X ≈ 2.5 px · 1.9 / 12786 / √2 per pupil, √2 for the difference
    z = float(cal.c1.to_camera(P[:1])[0, 2])
    assert s == pytest.approx(1000 * PUPIL_PIXEL_SIGMA * z / cal.c1.focal_px, rel=0.05)
    assert 0.2 < s < 0.6
    # twice the pixel noise, twice the uncertainty; the vergence model adds a little
    assert far_pd_uncertainty_mm(P, (cal.c1, cal.c2), pixel_sigma=2 * PUPIL_PIXEL_SIGMA) == pytest.approx(2 * s, rel=1e-6)
    assert far_pd_uncertainty_mm(P, (cal.c1, cal.c2), target=[0, 1.6, 2.1]) > s


def test_height_uncertainty_grows_with_the_depth_noise():
    from avatarbooth.nodes.body_fitter.uncertainty import HEAD_MODEL_SIGMA_M, depth_sigma_m, height_uncertainty_m
    from avatarbooth.synth.station import station_calibration

    cam = station_calibration(None).depth
    head = {"ray_elevation_deg": 20.0, "front_z": 0.1, "vertex_z": 0.03, "n_front": 30}
    s = height_uncertainty_m(head, cam)
    assert HEAD_MODEL_SIGMA_M < s < 0.01
    assert height_uncertainty_m(head, cam, sigma_at_2m=0.02) > s
    assert depth_sigma_m(4.0) == pytest.approx(4 * depth_sigma_m(2.0))


def test_extras_sidecar_and_stats(tmp_path):
    class F:
        ipd_uncertainty_mm = 0.41234

    class B:
        height_uncertainty_m = float("nan")

    assert uncertainty_extras(F(), B()) == {"ipd_uncertainty_mm": 0.412, "height_uncertainty_m": None}
    out = tmp_path / "out"
    (out / "cap").mkdir(parents=True)
    side = out / "cap" / "avatar.json"
    side.write_text(json.dumps({"measurements": {"ipd_uncertainty_mm": 0.4, "height_uncertainty_m": 0.005}}))
    assert sidecar_uncertainties(str(side), out) == {"ipd_uncertainty_mm": 0.4, "height_uncertainty_m": 0.005}
    # outside the avatar folder, or missing: nothing
    assert sidecar_uncertainties(str(side), tmp_path / "elsewhere") == {"ipd_uncertainty_mm": None, "height_uncertainty_m": None}
    assert sidecar_uncertainties(str(out / "nope.json"), out)["ipd_uncertainty_mm"] is None
    st = signed_stats([0.1, -0.3, None, 0.5])
    assert st["mean"] == pytest.approx(0.1) and st["max_abs"] == 0.5 and st["n"] == 3
    assert math.isclose(st["std"], float(np.std([0.1, -0.3, 0.5])), abs_tol=1e-4)
