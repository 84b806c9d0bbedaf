"""Landmark detector: backends, stereo landmarks, best camera, QA, bad input, node, CLI.

Photos are the public-domain astronaut (scikit-image) rendered as a flat picture at head height
into a quarter-resolution station (864×1296, f = 3197 px) so the tests stay fast.
"""
from __future__ import annotations

import importlib
import json
import subprocess
import sys

import numpy as np
import pytest

importlib.import_module("dlib")
skimage_data = importlib.import_module("skimage.data")

from avatarbooth.nodes.landmark_detector.node import LandmarkDetector
from avatarbooth.nodes.landmark_detector.preview import PREVIEW_FILE, PREVIEW_HEIGHT_PX, draw_landmark_preview, preview_path
from avatarbooth.nodes.landmark_detector.stereo import DEFAULT_BACKEND, backend_for, detect_stereo_landmarks
from avatarbooth.nodes.landmark_detector import backends, geometry, mediapipe_backend
from avatarbooth.nodes.landmark_detector.bench import station_calibration  # noqa: E402
from avatarbooth.nodes.landmark_detector.synthetic import planar_face_photos, scaled_calibration  # noqa: E402


def _have_mediapipe() -> bool:
    try:
        mediapipe_backend.mediapipe_model_dir()
        return True
    except backends.LandmarkError:
        return False


BACKENDS = ["dlib"] + (["mediapipe"] if _have_mediapipe() else [])


@pytest.fixture(scope="module")
def cal():
    return scaled_calibration(station_calibration(), 4)


@pytest.fixture(scope="module")
def pair(cal):
    return planar_face_photos(cal)


@pytest.fixture(scope="module")
def astronaut():
    return np.ascontiguousarray(skimage_data.astronaut()[..., ::-1])


# ------------------------------------------------------------------ backends

@pytest.mark.parametrize("name", BACKENDS)
def test_backend_finds_astronaut_face(name, astronaut):
    faces = backends.get_backend(name).detect(astronaut)
    assert len(faces) == 1
    p = faces[0].points
    assert p.shape == (68, 2)
    # the astronaut's face: eyes above the mouth, subject's right eye (36–41) on the image left
    assert p[36:42, 0].mean() < p[42:48, 0].mean()
    assert p[36:48, 1].mean() < p[48:68, 1].mean() < p[8, 1]
    assert 170 < p[:, 0].min() and p[:, 0].max() < 285 and 80 < p[:, 1].min() and p[:, 1].max() < 190


def test_backends_agree_on_astronaut(astronaut):
    a = backends.get_backend("dlib").detect(astronaut)[0].points
    b = backends.get_backend("mediapipe").detect(astronaut)[0].points
    from avatarbooth.nodes.landmark_detector.evaluate import nme

    assert nme(b, a) < 0.12  # the 468→68 mapping lands on the same features


def test_dlib_reduced_detection_full_resolution_prediction(astronaut):
    """Upscaled ×10: detection runs at 1/8, the points (predicted at full size) match ×10 the originals."""
    import cv2

    big = cv2.resize(astronaut, (5120, 5120), interpolation=cv2.INTER_CUBIC)
    t: dict = {}
    faces = backends.get_backend("dlib").detect(big, t)
    assert t["detect_factor"] == 8
    small = backends.get_backend("dlib").detect(astronaut)[0].points
    err = np.linalg.norm((faces[0].points + 0.5) / 10.0 - 0.5 - small, axis=1)
    assert np.median(err) < 2.0


def test_mapping_table_is_68_points_within_the_mesh():
    idx = [i for m in mediapipe_backend.MEDIAPIPE_TO_IBUG68 for i in m]
    assert len(mediapipe_backend.MEDIAPIPE_TO_IBUG68) == 68 and max(idx) < 468 and min(idx) >= 0
    mesh = np.arange(468 * 2, dtype=float).reshape(468, 2)
    assert mediapipe_backend.mediapipe_to_ibug68(mesh).shape == (68, 2)


def test_ssd_anchors_count():
    a = mediapipe_backend.ssd_anchors()
    assert a.shape == (896, 2) and a.min() > 0 and a.max() < 1


# ------------------------------------------------------------------ decoding errors

def test_decode_errors_name_the_photo(pair):
    with pytest.raises(backends.LandmarkError, match="c1.jpg: the file is empty"):
        backends.decode_image(b"", "c1.jpg")
    with pytest.raises(backends.LandmarkError, match="c2.jpg: the JPEG is truncated"):
        backends.decode_image(pair[1][: len(pair[1]) // 2], "c2.jpg")
    with pytest.raises(backends.LandmarkError, match="c1.jpg: not a readable"):
        backends.decode_image(b"\xff\xd8" + b"garbage" * 100 + b"\xff\xd9", "c1.jpg")
    with pytest.raises(backends.LandmarkError, match="not a JPEG"):
        backends.decode_image(b"hello world", "c1.jpg")


# ------------------------------------------------------------------ stereo

@pytest.mark.parametrize("name", BACKENDS)
def test_stereo_landmarks_triangulate_onto_the_picture_plane(name, pair, cal):
    r = detect_stereo_landmarks(pair[0], pair[1], cal, name)
    assert r.points_2d.shape == (2, 68, 2) and r.landmarks_3d.shape == (68, 3) and r.reprojection_px.shape == (68,)
    # the picture stands at z = 0.10 m, its face centre at 1.65 m
    assert abs(np.median(r.landmarks_3d[:, 2]) - 0.10) < 0.01
    assert abs(r.landmarks_3d[27:36, 1].mean() - 1.65) < 0.05
    assert np.median(r.reprojection_px) < 1.5
    # crop: full resolution pixels of the best camera, offset consistent
    b = 0 if r.best_camera == "c1" else 1
    assert np.allclose(r.crop_points + r.crop_offset, r.points_2d[b])
    x0, y0 = r.crop_offset
    assert r.crop.dtype == np.uint8 and r.crop.ndim == 3
    assert np.all(r.crop_points >= 0) and np.all(r.crop_points < [r.crop.shape[1], r.crop.shape[0]])
    checks = {q["check"]: q for q in r.qa}
    assert set(checks) >= {"one_face", "eyes_open", "yaw", "pitch", "roll", "mouth_closed", "face_size", "sharpness"}
    for q in r.qa:
        assert set(q) == {"check", "ok", "value", "limit", "advice"}
        assert bool(q["advice"]) == (not q["ok"])
    # a flat picture has no nose: its face plane reads as pitched down by the nose offset (at
    # quarter resolution 1 px is 5 mm of depth, ≈ 6° over the 4.5 cm from eyes to nose base)
    assert abs(r.head_pose_deg["pitch"] + geometry.FACE_PLANE_PITCH_OFFSET_DEG) < 12
    assert abs(r.head_pose_deg["yaw"]) < 5 and abs(r.head_pose_deg["roll"]) < 6


def test_pupils_are_found_and_triangulated(pair, cal):
    r = detect_stereo_landmarks(pair[0], pair[1], cal, "dlib")
    assert r.pupils_2d.shape == (2, 2, 2) and r.pupils_3d.shape == (2, 3)
    for k in (0, 1):
        for eye, s in ((0, 36), (1, 42)):
            e = r.points_2d[k, s:s + 6]
            assert e[:, 0].min() < r.pupils_2d[k, eye, 0] < e[:, 0].max()  # between the eye corners
            assert abs(r.pupils_2d[k, eye, 1] - e[:, 1].mean()) < 0.5 * np.ptp(e[:, 0])
    assert np.all(np.abs(r.pupils_3d[:, 2] - 0.10) < 0.01)  # on the picture plane
    assert r.pupils_3d[0, 0] < r.pupils_3d[1, 0]  # subject's right pupil at -x
    d = r.pupils_dict()
    assert d["ipd_mm"] == pytest.approx(1000 * np.linalg.norm(r.pupils_3d[0] - r.pupils_3d[1]), abs=1e-3)


def test_best_camera_follows_the_head_pose():
    """Fig. 8: the camera whose viewpoint is closest to the face direction, not the face position."""
    from avatarbooth.nodes.landmark_detector.synthetic import rotation_from_euler_deg

    cal = station_calibration()
    centers = {"c1": cal.c1.center, "c2": cal.c2.center}
    q = np.zeros((68, 3))
    base = {36: [-0.045, 0.0, 0.0], 45: [0.045, 0.0, 0.0], 33: [0.0, -0.045, 0.02]}
    for pitch, expect in ((12.0, "c1"), (-12.0, "c2")):
        R = rotation_from_euler_deg(0, pitch, 0)
        for i, v in base.items():
            q[i] = R @ np.array(v) + [0, 1.50, 0]  # a short subject: the face sits nearer c2's height
        # the nose base 2 cm in front of and 4.5 cm below the eye corners tilts the plane by 24°;
        # tilted up, even a short subject is textured from the top camera
        assert geometry.best_camera(q, centers, 24.0)[0] == expect


def test_pitch_offset_matches_the_rig():
    """A frontal rig face (w = 0.5) has pitch 0 once the face-plane offset is applied."""
    from avatarbooth.rig import load_rig

    rig = load_rig()
    q = np.asarray(rig.face_landmarks(np.full(len(rig.face_names), 0.5)), float)
    yaw, pitch, roll = geometry.yaw_pitch_roll(geometry.face_frame(q))
    assert abs(pitch) < 3 and abs(yaw) < 1 and abs(roll) < 1


def test_qa_limits_come_from_the_parameters(pair, cal):
    r = detect_stereo_landmarks(pair[0], pair[1], cal, "dlib", limits={"max_roll_deg": 0.5, "min_face_px": 1e4})
    checks = {q["check"]: q for q in r.qa}
    assert checks["roll"]["limit"] == 0.5 and not checks["roll"]["ok"] and "tilted sideways" in checks["roll"]["advice"]
    assert not checks["face_size"]["ok"] and checks["face_size"]["limit"] == 1e4


def test_eye_and_mouth_measures():
    import cv2  # noqa: F401

    p = np.zeros((68, 2))
    for s, cx in ((36, 0.0), (42, 10.0)):
        p[s:s + 6] = [[cx - 2, 0], [cx - 1, -1], [cx + 1, -1], [cx + 2, 0], [cx + 1, 1], [cx - 1, 1]]
    r, l = geometry.eye_opening(p)
    assert r == pytest.approx(0.5) and l == pytest.approx(0.5)
    p[[37, 38, 43, 44]] += [0, 2]  # lids closed
    assert max(geometry.eye_opening(p)) == pytest.approx(0.0)
    p[48], p[54] = [0, 10], [20, 10]
    p[61:64] = [[5, 10], [10, 10], [15, 10]]
    p[65:68] = [[15, 14], [10, 14], [5, 14]]
    assert geometry.mouth_opening(p) == pytest.approx(0.2)


# ------------------------------------------------------------------ bad input

def test_no_face_fails_naming_the_photo(pair, cal):
    import cv2

    blank = cv2.imencode(".jpg", np.full((1296, 864, 3), 128, np.uint8))[1].tobytes()
    with pytest.raises(backends.LandmarkError, match="no face found in c2.jpg"):
        detect_stereo_landmarks(pair[0], blank, cal, "dlib")


def test_two_large_faces_fail(cal):
    import skimage.data

    face = skimage.data.astronaut()[:, 125:325, ::-1]  # the face centre at x = 100 of this strip
    c1, c2 = planar_face_photos(cal, copies=2, texture=np.ascontiguousarray(face), face_px=(100.0, 132.0))
    with pytest.raises(backends.LandmarkError, match="two faces in c1.jpg"):
        detect_stereo_landmarks(c1, c2, cal, "dlib")


def test_small_second_face_is_only_advice(cal):
    import cv2
    import skimage.data

    tex = skimage.data.astronaut()[..., ::-1].copy()
    tex[232:512, 232:512] = cv2.resize(tex, (280, 280), interpolation=cv2.INTER_AREA)  # a bystander, ≈30 % of the area
    c1, c2 = planar_face_photos(cal, texture=tex)
    r = detect_stereo_landmarks(c1, c2, cal, "dlib")
    one = {q["check"]: q for q in r.qa}["one_face"]
    assert one["value"] == 2 and not one["ok"] and "more face" in one["advice"]
    assert abs(np.median(r.landmarks_3d[:, 2]) - 0.10) < 0.01  # the subject (largest face) was measured


def test_face_too_small_fails(pair, cal):
    with pytest.raises(backends.LandmarkError, match="face too small in c1.jpg"):
        detect_stereo_landmarks(pair[0], pair[1], cal, "dlib", limits={"hard_min_face_px": 1e4})


def test_truncated_and_corrupt_jpeg_fail(pair, cal):
    with pytest.raises(backends.LandmarkError, match="c1.jpg: the JPEG is truncated"):
        detect_stereo_landmarks(pair[0][:5000], pair[1], cal, "dlib")
    with pytest.raises(backends.LandmarkError, match="c2.jpg: not a readable"):
        detect_stereo_landmarks(pair[0], b"\xff\xd8not a jpeg\xff\xd9", cal, "dlib")


def test_calibration_size_mismatch_fails(pair, cal):
    bad = scaled_calibration(station_calibration(), 2)
    with pytest.raises(backends.LandmarkError, match=r"c1.jpg: the photo is 864×1296 but the calibration expects 1728×2592"):
        detect_stereo_landmarks(pair[0], pair[1], bad, "dlib")


def test_bad_calibration_fails_naming_the_field(pair, cal):
    d = cal.to_dict()
    del d["cameras"]["c2"]["K"]
    with pytest.raises(backends.LandmarkError, match=r"calibration.cameras.c2.K is missing"):
        detect_stereo_landmarks(pair[0], pair[1], d, "dlib")


def test_licence_clean_selects_mediapipe():
    assert backend_for({"licence_clean": True}) == "mediapipe"
    assert backend_for({}) == DEFAULT_BACKEND == "dlib"
    assert backend_for({"backend": "mediapipe"}) == "mediapipe"


# ------------------------------------------------------------------ node

def test_node_turns_stereo_pair_into_face_landmarks(pair, cal):
    importlib.import_module("avatarbooth.runtime.testing")
    from avatarbooth.messages import StereoPair
    from avatarbooth.runtime import StageFailure
    from avatarbooth.runtime.testing import InlineNode

    runner = InlineNode(LandmarkDetector, {"backend": "dlib", "qa": {"max_yaw_deg": 20}})
    try:
        out = runner.run({"StereoPair": StereoPair(c1_jpeg=pair[0], c2_jpeg=pair[1], calibration=cal.to_dict())})
        assert len(out) == 1 and out[0].schema == "FaceLandmarks"
        m = out[0]
        assert m.points_2d.shape == (2, 68, 2) and m.landmarks_3d.shape == (68, 3)
        assert m.best_camera in ("c1", "c2") and m.crop.shape[2] == 3 and len(m.crop_offset) == 2
        assert {q["check"]: q for q in m.qa}["yaw"]["limit"] == 20
        # bad input fails this capture with a reason naming the photo; the node keeps serving
        with pytest.raises(StageFailure, match="c2.jpg"):
            runner.run({"StereoPair": StereoPair(c1_jpeg=pair[0], c2_jpeg=pair[1][:1000], calibration=cal.to_dict())})
        again = runner.run({"StereoPair": StereoPair(c1_jpeg=pair[0], c2_jpeg=pair[1], calibration=cal.to_dict())})
        assert np.allclose(again[0].landmarks_3d, m.landmarks_3d)
    finally:
        runner.close()


# ------------------------------------------------------------------ commands

def _cli(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "avatarbooth.cli", *args], capture_output=True, text=True, timeout=timeout)


def test_landmarks_command_json(tmp_path, astronaut):
    import cv2

    img = tmp_path / "astronaut.jpg"
    cv2.imwrite(str(img), astronaut)
    blank = tmp_path / "blank.jpg"
    cv2.imwrite(str(blank), np.zeros((200, 200, 3), np.uint8))
    r = _cli("stage", "landmarks", str(img), str(blank), "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    a, b = out["images"]
    assert a["image"] == str(img) and len(a["faces"]) == 1
    f = a["faces"][0]
    assert len(f["box"]) == 4 and len(f["points"]) == 68 and len(f["points"][0]) == 2 and "score" in f
    assert "timings_ms" in a
    assert b["faces"] == [] and "no face" in b["error"]


def test_landmarks_command_bad_file(tmp_path):
    bad = tmp_path / "broken.jpg"
    bad.write_bytes(b"\xff\xd8\xff\xe0" + b"\0" * 100)
    r = _cli("stage", "landmarks", str(bad), "--json")
    assert r.returncode == 1
    assert str(bad) in json.loads(r.stdout)["images"][0]["error"]


def test_licences_command():
    r = _cli("licences", "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    names = " ".join(i["name"] for i in out["items"])
    assert "68-point" in names and "gender-v1.onnx" in names and "MakeHuman" in names and "Face Units" in names
    dlib68 = next(i for i in out["items"] if "68-point" in i["name"])
    assert dlib68["commercial_use"] is False and "300-W" in dlib68["licence"]
    assert out["warnings"] and not out["commercial_use_ok"]
    clean = json.loads(_cli("licences", "--licence-clean", "--json").stdout)
    cnames = " ".join(i["name"] for i in clean["items"])
    assert "MediaPipe" in cnames and "68-point" not in cnames and clean["commercial_use_ok"]
    assert all(i["commercial_use"] for i in clean["items"])


# ------------------------------------------------------------------ evaluation data (skipped without it)

def test_nme_on_annotated_photos(shared_data):
    from avatarbooth.nodes.landmark_detector.evaluate import evaluate_backends

    root = shared_data / "faces_68pt"
    if not root.is_dir():
        pytest.skip("faces_68pt not present")
    r = evaluate_backends(root, tuple(BACKENDS))
    assert r["n_images"] >= 5
    assert r["mean_nme"]["dlib"] <= 0.05
    assert r["best"] == DEFAULT_BACKEND  # the default is the measured most accurate backend
    # no miss on the frontal photos: where dlib's HOG finds nothing or its shape model fails,
    # MediaPipe's boxes and mesh take over (breakingbad.jpg: side light, glasses)
    assert r["misses"]["dlib"] == []
    bb = [row for row in r["images"] if row["image"].endswith("breakingbad.jpg")]
    assert not bb or bb[0]["nme"]["dlib"] < 0.2


def test_misses_are_listed_with_a_picture(tmp_path):
    import cv2

    from avatarbooth.nodes.landmark_detector.evaluate import evaluate_backends

    data = tmp_path / "photos"
    data.mkdir()
    cv2.imwrite(str(data / "blank.png"), np.full((300, 300, 3), 128, np.uint8))
    pts = np.stack([np.linspace(100, 200, 68), np.linspace(120, 220, 68)], 1) + 1.0
    (data / "blank.pts").write_text("version: 1\nn_points: 68\n{\n" + "\n".join(f"{x} {y}" for x, y in pts) + "\n}\n")
    r = evaluate_backends(data, ("dlib",), tmp_path / "misses")
    (miss,) = r["misses"]["dlib"]
    assert miss["nme"] is None and miss["image"].endswith("blank.png")
    pic = cv2.imread(miss["picture"])
    assert pic.shape == (300, 300, 3)
    assert (np.abs(pic.astype(int) - [0, 200, 0]).sum(2) < 120).sum() > 68  # the annotation is drawn in green


def test_pts_reader_is_one_based(tmp_path):
    from avatarbooth.nodes.landmark_detector.evaluate import read_pts

    pts = tmp_path / "a.pts"
    pts.write_text("version: 1\nn_points: 68\n{\n" + "\n".join(f"{i + 1} {i + 2}" for i in range(68)) + "\n}\n")
    p = read_pts(pts)
    assert p.shape == (68, 2) and p[0].tolist() == [0.0, 1.0]


# ------------------------------------------------------------------ landmark preview (operator console)

def test_landmark_preview_draws_the_points_and_names_failing_checks():
    cv2 = importlib.import_module("cv2")
    crop = np.full((800, 600, 3), 60, np.uint8)
    t = np.linspace(0, 2 * np.pi, 68, endpoint=False)
    pts = np.c_[300 + 200 * np.cos(t), 400 + 250 * np.sin(t)]
    plain = draw_landmark_preview(crop, pts, [{"check": "yaw", "ok": True}])
    img = cv2.imdecode(np.frombuffer(plain, np.uint8), cv2.IMREAD_COLOR)
    assert plain[:2] == b"\xff\xd8" and img.shape == (480, 360, 3)
    # every point is drawn green where it belongs (scaled by 480 / 800), the background stays grey
    for x, y in np.round(pts * 0.6).astype(int):
        b, g, r = img[y, x].astype(int)
        assert g > 180 and g > r + 60 and g > b + 60, (x, y, img[y, x])
    assert np.abs(img[240, 180].astype(int) - 60).max() < 10
    # a failing check puts a reddish caption strip at the bottom; passing checks do not
    bad = draw_landmark_preview(crop, pts, [{"check": "face_size", "ok": False}, {"check": "yaw", "ok": True}])
    img2 = cv2.imdecode(np.frombuffer(bad, np.uint8), cv2.IMREAD_COLOR)
    assert img2[-6:, :40, 2].mean() > img2[-6:, :40, 1].mean() + 30
    assert abs(int(img[-6:, :40, 2].mean()) - int(img[-6:, :40, 1].mean())) < 10
    with pytest.raises(ValueError, match="crop"):
        draw_landmark_preview(np.zeros((10, 10), np.uint8), pts)


def test_node_writes_the_landmark_preview_into_the_store(pair, cal, tmp_path):
    importlib.import_module("avatarbooth.runtime.testing")
    import cv2
    from avatarbooth.messages import StereoPair
    from avatarbooth.runtime.testing import InlineNode

    store = tmp_path / "store"
    runner = InlineNode(LandmarkDetector, {"backend": "dlib", "store": str(store)})
    try:
        out = runner.run({"StereoPair": StereoPair(c1_jpeg=pair[0], c2_jpeg=pair[1], calibration=cal.to_dict())},
                         capture_id="cap-7")
        path = store / "cap-7" / PREVIEW_FILE
        img = cv2.imread(str(path))
        assert img is not None and img.shape[0] == PREVIEW_HEIGHT_PX
        assert out[0].timings_ms["preview_ms"] >= 0
        # written once the points were known, while the pupils were found; they are in the message
        assert out[0].timings_ms["preview_written_ms"] >= out[0].timings_ms["landmarks_ms"]
        assert out[0].pupils is not None
        assert not list((store / "cap-7").glob(".*tmp*"))   # written atomically: no temporary left
    finally:
        runner.close()
    # no store configured: nothing written, nothing fails
    runner = InlineNode(LandmarkDetector, {"backend": "dlib"})
    try:
        out = runner.run({"StereoPair": StereoPair(c1_jpeg=pair[0], c2_jpeg=pair[1], calibration=cal.to_dict())},
                         capture_id="cap-8")
        assert "preview_ms" not in out[0].timings_ms and not (store / "cap-8").exists()
    finally:
        runner.close()
    assert preview_path(str(store), "../x") is None and preview_path(None, "cap") is None
