"""The vertex offset from the head's flanks (nodes/body_fitter/head_flanks.py): ellipsoid heads
rendered into the station's depth camera, and the rig's own heads at both ends of its head size."""
from __future__ import annotations

import numpy as np
import pytest

from avatarbooth.nodes.body_fitter.head_flanks import (VERTEX_MODEL, HeadFlanks, centre_runs, fit_vertex_model,
                                                       head_flanks, vertex_geometry)
from avatarbooth.nodes.body_fitter.render import render_depth, station_plate


def ellipsoid_head(camera, a: float, b: float, c: float, top_m: float = 1.75, forward_m: float = 0.10):
    """(depth, plate) metres of an ellipsoid head (semi-axes a across, b up, c front to back) whose
    top is ``top_m`` over the floor and front ``forward_m`` toward the camera, before the wall."""
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=5)
    v = np.asarray(s.vertices) * [a, b, c] + [0.0, top_m - b, forward_m - c]
    z = render_depth(v, np.asarray(s.faces), camera)
    plate = station_plate(camera)
    depth = np.where((z > 0) & (z < plate), z, plate)
    return depth, plate


def flanks_of(depth, plate, camera):
    mask = depth < plate - 0.05
    rows = np.flatnonzero(mask.any(axis=1))
    col = float(np.median(np.nonzero(mask[rows[0]:rows[0] + 20])[1]))
    f = float(camera.K[1, 1])
    front = depth[rows[0] + 6:rows[0] + 16, int(col) - 3:int(col) + 4]
    z_front = float(np.median(front[mask[rows[0] + 6:rows[0] + 16, int(col) - 3:int(col) + 4]]))
    return head_flanks(depth, plate, mask, rows[0] - 0.5, col, z_front, f / z_front)


def test_centre_runs():
    m = np.array([[0, 1, 1, 1, 0, 1], [0, 0, 0, 0, 0, 0], [1, 1, 1, 1, 1, 1]], bool)
    a, b = centre_runs(m, 2)
    assert a.tolist() == [1, -1, 0] and b.tolist() == [3, -2, 5]


def test_a_longer_head_recedes_more_at_its_flanks(depth_camera):
    short = flanks_of(*ellipsoid_head(depth_camera, 0.075, 0.12, 0.090), depth_camera)
    long = flanks_of(*ellipsoid_head(depth_camera, 0.075, 0.12, 0.110), depth_camera)
    assert short.measured and long.measured
    assert abs(short.half_breadth_m - long.half_breadth_m) < 0.002     # the same breadth
    assert long.recession_m > short.recession_m + 0.002
    d_short, rho = vertex_geometry(short, 0.07, 0.0)
    d_long, _ = vertex_geometry(long, 0.07, 0.0)
    assert rho == VERTEX_MODEL[3] and d_long > d_short + 0.004


def test_the_half_breadth_follows_the_head(depth_camera):
    narrow = flanks_of(*ellipsoid_head(depth_camera, 0.070, 0.12, 0.10), depth_camera)
    broad = flanks_of(*ellipsoid_head(depth_camera, 0.085, 0.12, 0.10), depth_camera)
    # rows 4-14 cm below the crown of an ellipsoid 12 cm high: 0.6-1.0 of its half-breadth
    for f, a in ((narrow, 0.070), (broad, 0.085)):
        assert 0.6 * a < f.half_breadth_m < a
    assert 0.6 * 0.015 < broad.half_breadth_m - narrow.half_breadth_m < 0.015


def test_a_hole_over_the_temples_keeps_the_fixed_offset(depth_camera):
    depth, plate = ellipsoid_head(depth_camera, 0.075, 0.12, 0.10)
    ok = flanks_of(depth, plate, depth_camera)
    mask = depth < plate - 0.05
    rows = np.flatnonzero(mask.any(axis=1))
    holed = depth.copy()
    holed[rows[0] + 6:rows[0] + 40][mask[rows[0] + 6:rows[0] + 40]] = 0.0   # no readings on the head's upper half
    none = head_flanks(holed, plate, mask, rows[0] - 0.5, float(np.median(np.nonzero(mask)[1])),
                       float(np.median(depth[mask])), depth_camera.K[1, 1] / 1.9)
    assert ok.measured and not none.measured
    assert vertex_geometry(none, 0.0718, 0.0) == (0.0718, 0.0)
    assert vertex_geometry(HeadFlanks(float("nan"), 0.07, 40, 10), 0.0718, 0.0) == (0.0718, 0.0)


def test_the_model_fit_recovers_its_coefficients():
    rng = np.random.default_rng(5)
    r = rng.uniform(0.005, 0.03, 40)
    a = rng.uniform(0.055, 0.085, 40)
    phi = np.radians(rng.uniform(12, 28, 40))
    truth = (0.07, 2.0, -0.25, 0.1)
    delta = truth[0] + truth[1] * r + truth[2] * a - truth[3] * np.tan(phi / 2)
    coef, sd = fit_vertex_model(list(zip(r, a, phi, delta)))
    assert np.allclose(coef, truth, atol=1e-9) and sd < 1e-9
    with pytest.raises(ValueError, match="at least 6 captures"):
        fit_vertex_model([(0.01, 0.07, 0.3, 0.07)] * 3)


@pytest.mark.parametrize("head_size", [0.12, 0.66])
def test_small_and_large_rig_heads_are_measured_to_the_crown(template_rig, depth_camera, body_ratios, head_size):
    """The rig's head at both ends of the head sizes synthetic subjects get (the fixed 7 cm
    offset was 1 cm off there): within 0.8 cm on noise-free depth, and the fixed Δ worse."""
    from avatarbooth.gltf.identity import bake_identity
    from avatarbooth.nodes.body_fitter.limits import BodyLimits
    from avatarbooth.nodes.body_fitter.render import body_triangles, simulate_depth_frame
    from avatarbooth.nodes.body_fitter.stage import fit_body_shape

    rig = template_rig
    w = np.full(len(rig.face_names), 0.5)
    w[rig.face_names.index("head_size")] = head_size
    verts = np.asarray(bake_identity(rig, w, np.zeros(len(rig.body_names)), 1.75).vertices, np.float64)
    tris = body_triangles(rig)
    truth = float(verts[tris.ravel(), 1].max())
    d, bg = simulate_depth_frame(render_depth(verts, tris, depth_camera), station_plate(depth_camera), noise=False)
    fit = fit_body_shape(d, bg, depth_camera, rig, BodyLimits(), ratios=body_ratios)
    fixed = fit_body_shape(d, bg, depth_camera, rig, BodyLimits(head_vertex_model="fixed"), ratios=body_ratios)
    assert np.isfinite(fit.head_top["flank_recession_m"]) and np.isnan(fixed.head_top["flank_recession_m"])
    assert abs(fit.height_m - truth) < 0.008
    assert abs(fit.height_m - truth) < abs(fixed.height_m - truth)
