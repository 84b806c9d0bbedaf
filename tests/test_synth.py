"""Synthetic captures: renderer, station, subjects, face photos, capture folders."""
from __future__ import annotations

import json

import numpy as np
import pytest

from avatarbooth.cameras import Camera, intrinsics, look_at
from avatarbooth.render import Roi, render_depth, render_textured, vertex_normals

SCALE = 0.15  # reduced DSLR resolution keeps these tests fast; the default is the real 18 MP


def _camera(size=(640, 480), f=1000.0, pos=(0.1, 1.7, 2.0), target=(0, 1.6, 0)):
    R, t = look_at(np.array(pos, float), np.array(target, float))
    return Camera(size, intrinsics(f, size), np.zeros(5), R, t)


def _square(centre, half=0.01):
    c = np.asarray(centre, float)
    v = c + np.array([[-half, -half, 0], [half, -half, 0], [half, half, 0], [-half, half, 0]])
    return v, np.array([[0, 1, 2], [0, 2, 3]])


# ------------------------------------------------------------------------------ renderer


def test_render_depth_matches_projection_and_depth():
    cam = _camera()
    c = np.array([0.05, 1.62, 0.0])
    v, tri = _square(c)
    d = render_depth(cam, v, tri)
    ys, xs = np.nonzero(np.isfinite(d))
    p = cam.project(c)[0]
    assert abs(xs.mean() - p[0]) < 0.6 and abs(ys.mean() - p[1]) < 0.6
    assert np.nanmax(np.abs(d[np.isfinite(d)] - cam.to_camera(c)[0, 2])) < 2e-3
    # a ROI renders the same pixels as the full image
    roi = Roi(250, 150, 200, 151)
    d_roi = render_depth(cam, v, tri, roi)
    np.testing.assert_allclose(np.nan_to_num(d_roi, posinf=0), np.nan_to_num(d[roi.slices], posinf=0), atol=1e-5)


def test_render_depth_z_buffer_keeps_the_nearer_surface():
    cam = _camera()
    far, tri = _square([0.0, 1.6, -0.5], 0.05)
    near, _ = _square([0.0, 1.6, 0.2], 0.01)
    d = render_depth(cam, np.concatenate([near, far]), np.concatenate([tri, tri + 4]))
    centre = np.round(cam.project([[0.0, 1.6, 0.2]])[0]).astype(int)
    assert abs(d[centre[1], centre[0]] - cam.to_camera([[0.0, 1.6, 0.2]])[0, 2]) < 2e-3
    edge = np.round(cam.project([[0.04, 1.6, -0.5]])[0]).astype(int)
    assert abs(d[edge[1], edge[0]] - cam.to_camera([[0.04, 1.6, -0.5]])[0, 2]) < 3e-3


def test_render_textured_samples_the_texture_and_shades():
    cam = _camera()
    v, tri = _square([0.0, 1.6, 0.0], 0.05)
    tex = np.zeros((64, 64, 3), np.uint8)
    tex[:, :32] = (0, 0, 200)   # left half red (BGR)
    tex[:, 32:] = (200, 0, 0)   # right half blue
    uv = np.array([[0, 63], [63, 63], [63, 0], [0, 0]], float)
    img, mask = render_textured(cam, v, tri, uv, tex, np.full(4, 0.5), background=(10, 20, 30))
    left = np.round(cam.project([[-0.03, 1.6, 0.0]])[0]).astype(int)
    right = np.round(cam.project([[0.03, 1.6, 0.0]])[0]).astype(int)
    assert mask[left[1], left[0]] and mask[right[1], right[0]]
    np.testing.assert_allclose(img[left[1], left[0]], (0, 0, 100), atol=2)
    np.testing.assert_allclose(img[right[1], right[0]], (100, 0, 0), atol=2)
    np.testing.assert_allclose(img[5, 5], (10, 20, 30))


def test_vertex_normals_of_a_square_face_the_camera():
    v, tri = _square([0, 0, 0])
    n = vertex_normals(v, tri)
    np.testing.assert_allclose(n, np.tile([0, 0, 1.0], (4, 1)), atol=1e-9)


# ------------------------------------------------------------------------------ station and depth


def test_station_geometry_is_the_design_station_jittered():
    from avatarbooth.synth.station import DSLR_F_PX, station_calibration

    cal0 = station_calibration(None)
    np.testing.assert_allclose(cal0.c1.center, [0, 1.80, 2.0], atol=1e-9)
    np.testing.assert_allclose(cal0.c2.center, [0, 1.55, 2.0], atol=1e-9)
    np.testing.assert_allclose(cal0.depth.center, [0, 1.0, 1.9], atol=1e-9)
    assert cal0.c1.image_size == (3456, 5184) and cal0.depth.image_size == (512, 424)
    assert abs(DSLR_F_PX - 12786) < 5 and abs(cal0.depth.focal_px - 365) < 1e-9
    # toed in: both optical axes pass near (0, 1.65, 0)
    for cam in (cal0.c1, cal0.c2):
        p = cam.project([[0, 1.65, 0]])[0]
        np.testing.assert_allclose(p, [(3456 - 1) / 2, (5184 - 1) / 2], atol=1e-6)
    cal = station_calibration(np.random.default_rng(5))
    assert np.abs(cal.c1.center - cal0.c1.center).max() < 0.021
    assert np.abs(cal.c1.center - cal0.c1.center).max() > 0
    assert np.abs(cal.depth.R - np.eye(3) * [1, -1, -1]).max() < np.radians(3)


def test_plate_depth_sees_the_wall_and_the_floor():
    from avatarbooth.synth.depth import plate_depth
    from avatarbooth.synth.station import station_calibration

    cam = station_calibration(None).depth
    z = plate_depth(cam, wall_z=-1.6)
    cx, cy = 256, 212
    assert abs(z[cy, cx] - 3.5) < 0.01  # level sensor: the centre ray hits the wall 3.5 m away
    # bottom rows: the floor (1.0 m below the sensor) is closer than the wall
    v = 423
    expected = cam.K[1, 1] * 1.0 / (v - cam.K[1, 2])
    assert abs(z[v, cx] - expected) < 0.01


def test_kinect_noise_grows_with_distance_and_drops_readings():
    from avatarbooth.synth.depth import kinect_noise

    rng = np.random.default_rng(0)
    z = np.full((200, 200), 2.0)
    mm = kinect_noise(z, rng, missing=0.01).astype(float)
    valid = mm > 0
    assert 0.005 < 1 - valid.mean() < 0.02
    assert abs(mm[valid].std() - 1.5 * 4) < 0.6  # σ = 1.5 mm · (2 m)² = 6 mm
    far = kinect_noise(np.full((10, 10), 5.0), rng, 0.0)
    assert (far == 0).all()  # beyond the Kinect's 4.5 m


# ------------------------------------------------------------------------------ subjects and faces


@pytest.fixture(scope="module")
def rig():
    from avatarbooth.rig import load_rig

    return load_rig()


def test_subject_head_is_metric_and_heights_vary(rig):
    from avatarbooth.synth.subject import make_subject

    heights = []
    for i in range(3):
        s = make_subject(rig, np.random.default_rng([7, i]), "male" if i else "female")
        heights.append(s.height_m)
        assert 1.49 < s.height_m < 2.01
        assert 50 < s.ipd_mm < 80
        assert np.all((s.face_weights >= 0) & (s.face_weights <= 1))
        # the shown face is the rig's face (w, v) moved rigidly: same pairwise landmark distances
        a = s.verts[rig.landmark_vertices]
        b = rig.body_mesh(s.face_weights, s.body_weights)[rig.landmark_vertices].astype(float)
        da = np.linalg.norm(a[:, None] - a[None], axis=-1)
        db = np.linalg.norm(b[:, None] - b[None], axis=-1)
        assert np.abs(da - db).max() < 5e-4
        assert abs(s.verts[:, 1][np.concatenate([t.ravel() for t in s.triangles.values()])].min()) < 1e-9
    assert np.ptp(heights) > 0.01


def test_photo_warp_puts_landmarks_on_the_layout():
    from avatarbooth.synth.faces import warp_photo_to_layout

    # a photo whose pixels encode their own coordinates
    h, w = 300, 260
    yy, xx = np.mgrid[0:h, 0:w]
    photo = np.dstack([xx % 256, yy % 256, (xx // 256) * 100 + (yy // 256) * 10]).astype(np.uint8)
    rng = np.random.default_rng(1)
    pts = np.stack([rng.uniform(60, 200, 68), rng.uniform(60, 240, 68)], 1)
    p_ref = pts * 2.0 + [100, 80]
    out = warp_photo_to_layout(photo, pts, p_ref, 1024, grid_step=2)
    for k in range(0, 68, 7):
        x, y = np.round(p_ref[k]).astype(int)
        src = out[y, x].astype(float)
        assert abs(src[0] - pts[k, 0]) < 2.5 and abs(src[1] - pts[k, 1]) < 2.5


def test_astronaut_face_is_found_and_female():
    from avatarbooth.synth.faces import load_face_photos

    (photo,) = load_face_photos(None)
    assert photo.gender == "female" and photo.points.shape == (68, 2)
    d = np.linalg.norm(photo.points[36] - photo.points[45])
    assert 40 < d < 100  # outer eye corners of the 512 px portrait


def test_genders_from_london_style_csv(tmp_path):
    from avatarbooth.synth.faces import _gender_for, read_genders

    (tmp_path / "info.csv").write_text("face_id,face_age,face_gender,face_eth\n001,24,female,white\n004,30,male,white\n")
    g = read_genders(tmp_path)
    assert _gender_for("001_03", g) == "female" and _gender_for("004_03", g) == "male"
    assert _gender_for("999_03", g) == "unknown"


# ------------------------------------------------------------------------------ capture folders


@pytest.fixture(scope="module")
def synth_dir(tmp_path_factory, rig):
    from avatarbooth.synth.commands import synthesize

    out = tmp_path_factory.mktemp("synth")
    rows = synthesize(out, 2, seed=11, dslr_scale=SCALE)
    return out, rows


def test_synth_writes_readable_capture_folders_with_sane_truth(synth_dir, rig):
    from avatarbooth.recording import list_captures, read_capture

    out, rows = synth_dir
    folders = list_captures(out)
    assert [f.name for f in folders] == ["syn-0011-000", "syn-0011-001"]
    for folder in folders:
        cap = read_capture(folder)
        t = cap.truth
        assert set(t) >= {"height_m", "ipd_mm", "gender", "face_weights", "body_weights", "landmarks_3d"}
        assert 1.49 < t["height_m"] < 2.01 and 50 < t["ipd_mm"] < 80 and t["gender"] == "female"
        assert list(t["face_weights"]) == rig.face_names and list(t["body_weights"]) == rig.body_names
        q = np.asarray(t["landmarks_3d"])
        assert q.shape == (68, 3)
        # the face is in front of the mark, at head height, and in view of both cameras
        assert abs(q[:, 0].mean()) < 0.1 and abs(q[:, 2].mean()) < 0.25 and q[:, 1].min() > 1.2
        assert q[:, 1].max() < t["height_m"]
        w, h = cap.calibration.c1.image_size
        assert (w, h) == (round(3456 * SCALE), round(5184 * SCALE))
        for cam in (cap.calibration.c1, cap.calibration.c2):
            p = cam.project(q)
            assert (p >= 0).all() and (p[:, 0] < w).all() and (p[:, 1] < h).all()
        # IPD truth = the far PD: the distance of the eyeballs' centres (their centres of rotation)
        centres = np.asarray(t["eyeball_centres_3d"])
        assert t["ipd_source"] == "rotation_centres"
        assert abs(np.linalg.norm(centres[1] - centres[0]) * 1000 - t["ipd_mm"]) < 1e-3
        assert t["ipd_mm"] == t["ipd_mm_eyeball_centres"]
        pupils = np.asarray(t["pupils_3d"])
        assert np.linalg.norm(pupils[0] - q[36:42].mean(0)) < 0.02
        if t["gaze"] == "camera":
            # the pupils fixate a point between the DSLRs: each on the line from its centre to it,
            # on the eyeball's (faceted) surface, and they converge (closer than the centres)
            target = np.asarray(t["fixation_point_3d"])
            c1, c2 = cap.calibration.c1.center, cap.calibration.c2.center
            assert np.linalg.norm(np.cross(target - c1, c2 - c1)) / np.linalg.norm(c2 - c1) < 1e-6
            face = rig.face_mesh(np.array([t["face_weights"][n] for n in rig.face_names]))
            for k, name in enumerate(("eye_right", "eye_left")):
                ev = face[rig.parts[name].vertices].astype(float)
                radius = np.linalg.norm(ev - rig.eye_centers(face)[k], axis=1).max()
                off = pupils[k] - centres[k]
                assert radius - 5e-4 < np.linalg.norm(off) < radius + 1e-5
                d = (target - centres[k]) / np.linalg.norm(target - centres[k])
                assert np.linalg.norm(np.cross(off / np.linalg.norm(off), d)) < 3e-4  # truth.json rounds to 1 µm
            assert 0.1 < t["ipd_mm"] - t["ipd_mm_pupils_rendered"] < 0.6
            assert abs(t["ipd_mm_pupils_photo"] - t["ipd_mm"]) < 4.0
        else:
            assert t["gaze"] == "photo" and t["ipd_mm_pupils_rendered"] is None
        # depth: a subject in front of the plate, about 1 % missing readings
        d, bg = cap.depth.astype(float), cap.background.astype(float)
        assert d.shape == bg.shape == (424, 512)
        fg = (d > 0) & (bg > 0) & (bg - d > 100)
        assert fg.sum() > 3000
        assert 0.005 < (bg == 0).mean() < 0.03
        # the subject's silhouette spans its height at the mark's distance
        rows_fg = np.nonzero(fg.sum(1) > 2)[0]
        span_m = (rows_fg.max() - rows_fg.min()) * 1.9 / cap.calibration.depth.focal_px
        assert abs(span_m - t["height_m"]) < 0.12
        meta = json.loads((folder / "capture.json").read_text())
        assert meta["capture_id"] == folder.name and meta["subject"]


def test_synth_is_deterministic_for_a_seed(synth_dir, tmp_path):
    from avatarbooth.synth.commands import synthesize

    out, _ = synth_dir
    again = synthesize(tmp_path, 1, seed=11, dslr_scale=SCALE, start=1)
    a, b = out / "syn-0011-001", tmp_path / "syn-0011-001"
    assert again[0]["capture_id"] == "syn-0011-001"
    for name in ("c1.jpg", "c2.jpg", "depth.png", "background.png", "truth.json", "capture.json"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name


def test_rendered_face_is_found_by_dlib(synth_dir):
    import cv2
    import dlib

    out, _ = synth_dir
    img = cv2.imread(str(out / "syn-0011-000" / "c2.jpg"))
    faces = dlib.get_frontal_face_detector()(cv2.cvtColor(img, cv2.COLOR_BGR2RGB), 1)
    assert len(faces) == 1


def test_synth_command_rejects_bad_input(tmp_path, capsys):
    from avatarbooth.cli import main

    assert main(["synth", "--out", str(tmp_path), "--count", "0"]) == 2
    assert "--count" in capsys.readouterr().err
    assert main(["synth", "--out", str(tmp_path), "--faces", str(tmp_path / "nowhere")]) == 1
    assert "no such folder" in capsys.readouterr().err


def test_same_station_shares_one_calibration(tmp_path):
    from avatarbooth.synth.commands import synthesize

    synthesize(tmp_path, 2, seed=4, dslr_scale=0.1, same_station=True)
    a, b = (tmp_path / f"syn-0004-00{i}" / "calibration.json" for i in (0, 1))
    assert a.read_bytes() == b.read_bytes()
