"""A small synthetic depth-capture generator for the body fitter's tests (and its own checks).

``depth_capture(rig, height_m)`` renders a rig's body into the reference depth camera in front of
an empty station (floor + wall) with Kinect-like noise, flying pixels and missing readings.
"""
from __future__ import annotations

import numpy as np

from avatarbooth.nodes.body_fitter.render import body_triangles, default_depth_camera, render_depth, render_depth_numpy, simulate_depth_frame, station_plate


def depth_capture(rig, height_m: float, v=None, camera=None, seed: int = 0, noise: bool = True,
                  shift=(0.0, 0.0), wall_z: float = -1.2):
    """(depth, background, camera) uint16 mm of the rig's avatar of a person ``height_m`` tall
    with body weights ``v`` on the mark: :func:`body_mesh` (mid face, metric head).

    ``shift`` moves the subject (x, z) metres off the mark.
    """
    camera = camera or default_depth_camera()
    verts = body_mesh(rig, height_m, v)
    verts[:, 0] += shift[0]
    verts[:, 2] += shift[1]
    z = render_depth(verts, body_triangles(rig), camera)
    plate = station_plate(camera, wall_z=wall_z)
    d, bg = simulate_depth_frame(z, plate, np.random.default_rng(seed), noise=noise)
    return d, bg, camera


def body_mesh(rig, height_m: float, v=None) -> np.ndarray:
    """(V, 3) float64 metres: the rig at face weights 0.5 and body weights ``v`` scaled to
    ``height_m`` with the head kept at its metric size, as the exporter bakes an avatar (§5.3.1):
    a person's head does not shrink with their height."""
    from avatarbooth.gltf.identity import bake_identity

    w = np.full(len(rig.face_names), 0.5)
    v = np.zeros(len(rig.body_names)) if v is None else np.asarray(v, float)
    return np.asarray(bake_identity(rig, w, v, height_m).vertices, np.float64)


def true_top(rig, height_m, v=None) -> float:
    """The top of the body :func:`depth_capture` renders (metres)."""
    return float(body_mesh(rig, height_m, v)[body_triangles(rig).ravel(), 1].max())


def test_generator_renders_body_in_front_of_plate(template_rig):
    rig = template_rig
    d, bg, cam = depth_capture(rig, 1.75, noise=False)
    assert d.shape == (424, 512) and d.dtype == np.uint16
    nearer = (bg.astype(int) - d.astype(int)) > 50
    assert 5000 < nearer.sum() < 60000            # a body's worth of pixels
    rows = np.flatnonzero(nearer.any(axis=1))
    # the projected top of the head is where the camera predicts (within a few pixels)
    top = cam.project(np.array([[0.0, true_top(rig, 1.75), -0.01]]))[0, 1]
    assert abs(rows[0] - top) < 6


def test_fast_rasterizer_matches_the_numpy_reference(template_rig):
    rig = template_rig
    cam = default_depth_camera()
    verts = rig.body_mesh(np.zeros(15), np.zeros(4), height_m=1.7).astype(np.float64)
    verts[:, 0] += 0.05                                    # off-centre: exercises the principal point
    tris = body_triangles(rig)
    a, b = render_depth(verts, tris, cam), render_depth_numpy(verts, tris, cam)
    both = (a > 0) & (b > 0)
    assert ((a > 0) ^ (b > 0)).sum() <= 0.002 * (b > 0).sum()
    diff = np.abs(a[both] - b[both])   # screen-linear (numpy) vs perspective-correct (OpenCV) z
    assert np.percentile(diff, 95) < 1e-3 and diff.max() < 1e-2


def test_render_depth_matches_plane_depth():
    cam = default_depth_camera()
    # a square 1 m x 1 m at z = 0 (depth 1.9 m) facing the camera
    verts = np.array([[-0.5, 0.5, 0], [0.5, 0.5, 0], [0.5, 1.5, 0], [-0.5, 1.5, 0]], float)
    tris = np.array([[0, 1, 2], [0, 2, 3]])
    z = render_depth(verts, tris, cam)
    inside = z > 0
    assert np.allclose(z[inside], 1.9, atol=1e-4)
    # 1 m at 1.9 m with f = 365 px spans 192 px
    cols = np.flatnonzero(inside.any(axis=0))
    assert abs((cols[-1] - cols[0] + 1) - 365 / 1.9) <= 2
