"""Loose clothing in the depth map: the hem's depth step (nodes/body_fitter/clothing.py)."""
import numpy as np
import pytest

from avatarbooth.nodes.body_fitter.limits import BodyLimits
from avatarbooth.nodes.body_fitter.render import default_depth_camera, simulate_depth_frame, station_plate
from avatarbooth.nodes.body_fitter.stage import fit_body_shape
from avatarbooth.render import render_depth, vertex_normals
from avatarbooth.synth.clothing import Garment, loose_shirt
from avatarbooth.synth.subject import make_subject


def _frame(cam, verts, tris, seed):
    z = render_depth(cam, verts, tris).astype(np.float32)
    z = np.where(np.isfinite(z), z, 0.0).astype(np.float32)
    return simulate_depth_frame(z, station_plate(cam), np.random.default_rng(seed))


@pytest.mark.parametrize("gender,ease", [("male", 0.012), ("female", 0.025)])
def test_a_loose_shirt_is_flagged_and_fitted_clothes_are_not(template_rig, gender, ease):
    rig = template_rig
    cam = default_depth_camera()
    subject = make_subject(rig, np.random.default_rng([7, len(gender)]), gender)
    tris = np.concatenate(list(subject.triangles.values()))
    shirt = loose_shirt(rig, subject.verts, vertex_normals(subject.verts, tris), subject.height_m,
                        Garment(ease_m=ease, drape=0.8, hem_frac=0.47))
    checks = {}
    for name, verts in (("tight", subject.verts), ("loose", shirt)):
        d, bg = _frame(cam, verts, tris, seed=3)
        fit = fit_body_shape(d, bg, cam, rig, BodyLimits())
        checks[name] = next(q for q in fit.qa if q["check"] == "body_fitted_clothes")
    assert checks["tight"]["ok"] and checks["tight"]["value"] < 0.015
    assert not checks["loose"]["ok"] and checks["loose"]["value"] > 0.025
    assert "tuck it in" in checks["loose"]["advice"] and "fitted booth shirt" in checks["loose"]["advice"]
