"""Synthetic IPD truth: the pupils the synthesizer renders (photo iris → warp → eyeball UVs → 3-D)."""
from __future__ import annotations

import numpy as np
import pytest


@pytest.fixture(scope="module")
def rig():
    from avatarbooth.rig import load_rig

    return load_rig()


@pytest.fixture(scope="module")
def subject_eyes(rig):
    from avatarbooth.synth.textures import eyeball_layout_px
    from avatarbooth.synth.subject import make_subject

    s = make_subject(rig, np.random.default_rng([3, 1]), "female")
    face = rig.face_mesh(s.face_weights)
    return s, face, eyeball_layout_px(rig, face)


def _front_vertex(rig, face, name, k):
    v = np.arange(rig.parts[name].vertices.start, rig.parts[name].vertices.stop)
    c = rig.eye_centers(face)[k]
    return v, v[np.argmax(face[v, 2] - c[2] - 2.0 * np.abs(face[v, 0] - c[0]))]


def test_rendered_pupil_of_a_vertex_texel_is_that_vertex(rig, subject_eyes):
    from avatarbooth.synth.textures import rendered_pupils

    s, face, eye_px = subject_eyes
    px, want = [], []
    for k, name in enumerate(("eye_right", "eye_left")):
        v, j = _front_vertex(rig, face, name, k)
        px.append(eye_px[name][j - v[0]])
        want.append(s.verts[j])
    got = rendered_pupils(rig, face, s.verts, eye_px, np.array(px))
    np.testing.assert_allclose(got, np.array(want), atol=1e-7)
    # a texel no forward-facing eyeball triangle shows: no rendered pupil
    assert rendered_pupils(rig, face, s.verts, eye_px, np.array([[5.0, 5.0], px[1]])) is None


def test_the_renderer_shows_the_pupil_texel_at_the_rendered_pupil(rig, subject_eyes):
    """Rasterize the render mesh's texture coordinates in a full-resolution DSLR and read them at
    the projected rendered pupil: they are the pupil's texture pixel."""
    from avatarbooth.render import Roi, rasterize_attributes
    from avatarbooth.synth.textures import render_mesh, rendered_pupils, texture_atlas
    from avatarbooth.synth.station import station_calibration

    s, face, eye_px = subject_eyes
    size = rig.face_texture_size
    pupils_px = np.stack([rig.p_ref[36:42].mean(0), rig.p_ref[42:48].mean(0)]) + [[3.0, -2.0], [-4.0, 1.5]]
    P = rendered_pupils(rig, face, s.verts, eye_px, pupils_px)
    assert P is not None
    _, atlas_px = texture_atlas(rig, np.zeros((size, size, 3), np.uint8), np.ones(3), eye_px)
    verts, tris, px, _ = render_mesh(rig, s, atlas_px, np.ones(len(s.verts)))
    cam = station_calibration(None).c2
    scale = 4096.0
    for k in range(2):
        p = cam.project(P[k][None])[0]
        x0, y0 = int(p[0]) - 8, int(p[1]) - 8
        attr, depth = rasterize_attributes(cam, verts, tris, np.c_[px / scale, np.zeros(len(px))],
                                           Roi(x0, y0, 17, 17))
        # bilinear read at the projected point
        u, v = p[0] - x0, p[1] - y0
        i, j = int(v), int(u)
        fu, fv = u - j, v - i
        a = attr[i:i + 2, j:j + 2, :2].astype(np.float64) * scale
        got = (a[0, 0] * (1 - fu) * (1 - fv) + a[0, 1] * fu * (1 - fv) + a[1, 0] * (1 - fu) * fv + a[1, 1] * fu * fv)
        np.testing.assert_allclose(got, pupils_px[k], atol=0.3)
        # and the eyeball is what the camera sees there (nothing nearer)
        assert abs(depth[i, j] - cam.to_camera(P[k][None])[0, 2]) < 1e-3


def test_photo_points_map_through_the_texture_warp(rig):
    from avatarbooth.synth.faces import layout_points_of_photo_points, photo_warp_maps, warp_photo_to_layout

    h, w = 300, 260
    yy, xx = np.mgrid[0:h, 0:w]
    photo = np.dstack([xx % 256, yy % 256, np.zeros_like(xx)]).astype(np.uint8)
    rng = np.random.default_rng(2)
    pts = np.asarray(rig.p_ref) * 0.2 + [20, 40] + rng.normal(0, 1.0, (68, 2))
    maps = photo_warp_maps(pts, rig.p_ref, rig.face_texture_size)
    targets = np.stack([pts[36:42].mean(0), pts[42:48].mean(0), pts[30]])
    q = layout_points_of_photo_points(targets, maps)
    assert np.all(np.isfinite(q))
    out = warp_photo_to_layout(photo, pts, rig.p_ref, rig.face_texture_size)
    for k in range(3):
        x, y = np.round(q[k]).astype(int)
        assert np.abs(out[y, x, :2].astype(float) - targets[k]).max() < 1.0
    np.testing.assert_allclose(q[2], rig.p_ref[30], atol=1.0)  # a landmark lands on its layout position


def test_turned_eyes_show_the_pupil_texel_at_the_turned_pupil(rig, subject_eyes):
    """After the eyes turn to fixate a point 2 m ahead (gaze.look, iris_follows_gaze), the
    renderer shows the pupil's texture pixel at the turned pupil of truth.json, and the photo's
    lids painted far from the iris stay where they were."""
    from avatarbooth.render import Roi, rasterize_attributes
    from avatarbooth.synth.textures import eyeball_layout_px, render_mesh, rendered_pupils, texture_atlas
    from avatarbooth.synth.gaze import EyeModel, iris_follows_gaze, look, turned_eyeballs
    from avatarbooth.synth.station import station_calibration

    s, face, eye_px = subject_eyes
    size = rig.face_texture_size
    pupils_px = np.stack([rig.p_ref[36:42].mean(0), rig.p_ref[42:48].mean(0)]) + [[6.0, -2.0], [-7.0, 1.5]]
    P0 = rendered_pupils(rig, face, s.verts, eye_px, pupils_px)
    cal = station_calibration(None)
    s2, P, target, turns = look(rig, s, face, P0, cal, "camera", EyeModel(), np.random.default_rng(1))
    assert np.linalg.norm(P - P0, axis=1).max() > 5e-4  # the eyes did turn
    px2 = iris_follows_gaze(rig, face, eye_px, turns, eyeball_layout_px(rig, face, turned_eyeballs(rig, face, turns)))
    _, atlas_px = texture_atlas(rig, np.zeros((size, size, 3), np.uint8), np.ones(3), px2)
    verts, tris, px, _ = render_mesh(rig, s2, atlas_px, np.ones(len(s2.verts)))
    cam = cal.c2
    scale = 4096.0
    for k in range(2):
        p = cam.project(P[k][None])[0]
        x0, y0 = int(p[0]) - 8, int(p[1]) - 8
        attr, _ = rasterize_attributes(cam, verts, tris, np.c_[px / scale, np.zeros(len(px))], Roi(x0, y0, 17, 17))
        u, v = p[0] - x0, p[1] - y0
        i, j = int(v), int(u)
        fu, fv = u - j, v - i
        a = attr[i:i + 2, j:j + 2, :2].astype(np.float64) * scale
        got = (a[0, 0] * (1 - fu) * (1 - fv) + a[0, 1] * fu * (1 - fv) + a[1, 0] * (1 - fu) * fv + a[1, 1] * fu * fv)
        np.testing.assert_allclose(got, pupils_px[k], atol=0.5)
    # far from the gaze axis (the back and rim of the eyeball) the texture is the layout's own
    for k, name in enumerate(("eye_right", "eye_left")):
        V = (face[rig.parts[name].vertices] - rig.eye_centers(face)[k]) @ np.asarray(turns["turns"][k]).T
        rim = (V @ np.asarray(turns["gaze_unposed"][k])) / np.linalg.norm(V, axis=1) < np.cos(np.radians(50))
        moved = eyeball_layout_px(rig, face, turned_eyeballs(rig, face, turns))[name]
        np.testing.assert_allclose(px2[name][rim], moved[rim])
