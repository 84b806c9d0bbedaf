"""eval-likeness: the descriptor distance, ranks, shape NME and colour seam on known inputs, and
(slow) the whole command on two synthetic captures rendered by three-vrm in headless Chromium."""
from __future__ import annotations

import json

import numpy as np
import pytest

cv2 = pytest.importorskip("cv2")

from avatarbooth.likeness import metrics


def test_ranks_count_the_subjects_nearer_than_the_true_one():
    d = np.array([[0.3, 0.5, 0.6], [0.2, 0.4, 0.7], [0.9, 0.8, 0.1]])
    assert metrics.ranks(d).tolist() == [1, 2, 1]


def test_shape_nme_is_zero_under_a_similarity_and_grows_with_a_stretch():
    rng = np.random.default_rng(0)
    p = rng.uniform(0, 100, (68, 2))
    a = np.radians(20)
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    q = 1.7 * p @ R.T + [30, -5]
    assert metrics.shape_nme(q, p) < 1e-9
    wide = p * [1.2, 1.0]
    assert metrics.shape_nme(wide, p) > 0.02


def _id_image(size=200, r=60):
    """An id render: a face disc (B = 128, R = mask) inside a skin disc (face material, mask 0)."""
    idm = np.zeros((size, size, 3), np.uint8)
    cv2.circle(idm, (size // 2, size // 2), r + 30, (128, 255, 0), -1)
    mask = np.zeros((size, size), np.uint8)
    cv2.circle(mask, (size // 2, size // 2), r, 255, -1)
    idm[..., 2] = mask
    return idm


def test_colour_seam_sees_a_step_and_not_a_continuous_skin():
    idm = _id_image()
    inside = idm[..., 2] > 0
    flat = np.full(idm.shape, (120, 150, 200), np.uint8)
    step = flat.copy()
    step[inside] = (80, 100, 140)
    assert metrics.colour_seam(flat, idm)["mean"] < 0.5
    seam = metrics.colour_seam(step, idm)
    assert seam["mean"] > 10 and seam["sectors"] >= 20
    assert metrics.face_colour_difference(step, flat, idm) > 10


def test_descriptor_is_dlibs_and_tells_people_apart():
    skdata = pytest.importorskip("skimage.data")
    astronaut = cv2.cvtColor(skdata.astronaut(), cv2.COLOR_RGB2BGR)
    a = metrics.read_face(astronaut)
    b = metrics.read_face(cv2.resize(astronaut, None, fx=0.8, fy=0.8))
    assert a.detected and a.descriptor.shape == (128,) and a.landmarks.shape == (68, 2)
    assert np.linalg.norm(a.descriptor - b.descriptor) < 0.2       # the same person, rescaled
    assert metrics.read_face(np.full((200, 200, 3), 128, np.uint8)) is None


@pytest.mark.slow
def test_eval_likeness_command_on_synthetic_captures(tmp_path, capsys):
    from avatarbooth.cli import main
    from avatarbooth.gltf.browser import browser_available

    ok, why = browser_available()
    assert ok, why
    caps = tmp_path / "caps"
    assert main(["synth", "--out", str(caps), "--count", "2", "--seed", "3", "--scale", "0.5"]) == 0
    capsys.readouterr()
    out = tmp_path / "lk"
    assert main(["eval", "likeness", str(caps), "--out", str(out), "--no-helmet", "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["count"] == 2 and (out / "contact_sheet.png").is_file()
    sheet = cv2.imread(str(out / "contact_sheet.png"))
    assert sheet.shape[0] == 2 * 256 and sheet.shape[1] == 4 * 256
    for row in rep["subjects"]:
        assert "render_error" not in row
        assert 0.0 < row["avatar"]["distance"] < 1.2 and row["avatar"]["rank"] in (1, 2)
        assert row["c1"]["detected"] and row["seam_de"] is not None and row["face_colour_de"] is not None
    assert set(rep["summary"]["met"]) >= {"distance_mean", "verified_all", "rank1_all", "shape_nme_mean"}


def test_bad_folder_is_a_clear_message(tmp_path, capsys):
    from avatarbooth.cli import main

    assert main(["eval", "likeness", str(tmp_path / "missing"), "--out", str(tmp_path / "o")]) == 1
    assert "no such folder of captures" in capsys.readouterr().err
    assert main(["eval", "likeness", str(tmp_path), "--out", str(tmp_path / "o")]) == 1
    assert "make them with `avatarbooth synth" in capsys.readouterr().err


def _two_quads_glb(path):
    """A glTF of two 10 cm quads seen by the station's c1: a single-sided "face" quad, and 5 cm
    in front of it a double-sided "hair" card turned away from the camera (its back face seen,
    as the back of a hair card is)."""
    import pygltflib

    def quad(z, facing_camera):
        x0, x1, y0, y1 = -0.05, 0.05, 1.75, 1.85
        p = np.array([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]], np.float32)
        idx = np.array([0, 1, 2, 0, 2, 3] if facing_camera else [0, 2, 1, 0, 3, 2], np.uint16)
        return p, idx

    blob, views, accessors, meshes = b"", [], [], []
    for k, (z, facing) in enumerate(((0.0, True), (0.05, False))):
        p, idx = quad(z, facing)
        uv = np.array([[0.45, 0.45], [0.55, 0.45], [0.55, 0.55], [0.45, 0.55]], np.float32)
        prims = {}
        for name, arr, target in (("POSITION", p, 34962), ("TEXCOORD_0", uv, 34962), ("indices", idx, 34963)):
            views.append(pygltflib.BufferView(buffer=0, byteOffset=len(blob), byteLength=arr.nbytes, target=target))
            kind = {"POSITION": "VEC3", "TEXCOORD_0": "VEC2", "indices": "SCALAR"}[name]
            acc = pygltflib.Accessor(bufferView=len(views) - 1, componentType=5123 if name == "indices" else 5126,
                                     count=len(arr), type=kind)
            if name == "POSITION":
                acc.min, acc.max = p.min(0).tolist(), p.max(0).tolist()
            accessors.append(acc)
            prims[name] = len(accessors) - 1
            blob += arr.tobytes() + b"\0" * (-arr.nbytes % 4)
        meshes.append(pygltflib.Mesh(primitives=[pygltflib.Primitive(
            attributes=pygltflib.Attributes(POSITION=prims["POSITION"], TEXCOORD_0=prims["TEXCOORD_0"]),
            indices=prims["indices"], material=k)]))
    g = pygltflib.GLTF2(
        scene=0, scenes=[pygltflib.Scene(nodes=[0, 1])], nodes=[pygltflib.Node(name="Head", mesh=0), pygltflib.Node(mesh=1)],
        meshes=meshes, accessors=accessors, bufferViews=views, buffers=[pygltflib.Buffer(byteLength=len(blob))],
        materials=[pygltflib.Material(name="face"), pygltflib.Material(name="hair", doubleSided=True)])
    g.set_binary_blob(blob)
    g.save_binary(str(path))


def test_the_id_pass_hides_the_face_where_the_render_does(tmp_path, template_rig):
    """The id pass draws each material on the sides the avatar's material is drawn: the back of a
    double-sided hair card in front of the face is hair in the id render as in the render (on its
    front side only, the id pass showed the face behind it, and the seam took hair for skin)."""
    from avatarbooth.gltf.browser import browser_available
    from avatarbooth.likeness.render import OTHER_ID_BLUE, RenderJob, render_avatars
    from avatarbooth.nodes.landmark_detector.bench import station_calibration

    ok, why = browser_available()
    assert ok, why
    _two_quads_glb(tmp_path / "quads.glb")
    cam = station_calibration().c1
    c = cam.project(np.array([[0.0, 1.8, 0.0]]))[0]
    window = (int(c[0]) - 200, int(c[1]) - 200, 400, 400)
    (res,) = render_avatars([RenderJob(tmp_path / "quads.glb", cam, window, (200, 200))], template_rig, tmp_path / "out")
    assert "error" not in res
    centre = res["id"][95:105, 95:105].reshape(-1, 3).astype(int)
    assert np.all(np.abs(centre[:, 0] - OTHER_ID_BLUE) <= 8), centre[:3]   # the hair card, not the face behind it
    front = res["front"][95:105, 95:105].reshape(-1, 3).astype(int)
    assert np.ptp(front, axis=0).max() < 40 and front.mean() > 5          # the card is drawn in the render too
