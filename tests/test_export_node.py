"""The exporter node: FaceShape + FaceTexture + BodyShape → files + AvatarReady, and bad
input fails the capture with a reason naming it while the node keeps serving."""
from __future__ import annotations

import importlib
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

runtime = importlib.import_module("avatarbooth.runtime")
from avatarbooth.messages import BodyShape, FaceShape, FaceTexture  # noqa: E402
from avatarbooth.runtime import StageFailure  # noqa: E402
from avatarbooth.runtime.testing import InlineNode  # noqa: E402

from avatarbooth.nodes.exporter.node import Exporter


def _msgs(rig, size=1024, face_names=None):
    names = face_names or rig.face_names
    face = FaceShape(weights={n: 0.5 for n in names}, rotation=np.eye(3), translation=np.zeros(3), ipd_mm=63.5,
                     rms_mm=1.2, iterations=4)
    tex = rig.reference_texture()
    if size != 1024:
        tex = cv2.resize(tex, (size, size))
    ok, png = cv2.imencode(".png", tex)
    texture = FaceTexture(png=png.tobytes(), camera="c1", size=size, skin_tone=[70.0, 120.0, 190.0])
    body = BodyShape(height_m=1.77, height_method="silhouette",
                     weights={"torso_upper": 0.2, "torso_middle": 0.3, "torso_lower": 0.1, "female": 0.0},
                     gender={"label": "male", "p_female": 0.1})
    return {"FaceShape": face, "FaceTexture": texture, "BodyShape": body}


@pytest.fixture(scope="module")
def node(tmp_path_factory, template_rig):
    out = tmp_path_factory.mktemp("node-out")
    store = tmp_path_factory.mktemp("store")
    (store / "cap-n1").mkdir()
    (store / "cap-n1" / "capture.json").write_text(json.dumps({"capture_id": "cap-n1", "subject": "Ada"}))
    n = InlineNode(Exporter, {"out_dir": str(out), "rig": template_rig, "store": str(store)})
    yield n, out
    n.close()


def test_node_exports_and_reports(node):
    n, out = node
    rig = n.node.rig
    [ready] = n.run(_msgs(rig), capture_id="cap-n1")
    assert ready.schema == "AvatarReady"
    assert set(ready.files) == {"glb", "vrm", "json"} and all(Path(p).is_file() for p in ready.files.values())
    assert abs(ready.height_m - 1.77) < 1e-4 and ready.ipd_mm == 63.5 and ready.subject == "Ada"
    side = json.loads(Path(ready.files["json"]).read_text())
    assert side["capture_id"] == "cap-n1" and side["extras"]["height_method"] == "silhouette"
    idx = json.loads((out / "index.json").read_text())
    assert "cap-n1" in [a["capture_id"] for a in idx["avatars"]]


def test_node_helmet_param(tmp_path, template_rig):
    rig = template_rig
    n = InlineNode(Exporter, {"out": str(tmp_path), "rig": rig, "helmet": "false"})
    [ready] = n.run(_msgs(rig), capture_id="cap-bare")
    assert json.loads(Path(ready.files["json"]).read_text())["helmet"] is False


@pytest.mark.parametrize("case", ["texture_size", "face_names", "body_names"])
def test_bad_input_fails_the_capture_and_node_keeps_serving(node, case):
    n, out = node
    rig = n.node.rig
    if case == "texture_size":
        msgs = _msgs(rig, size=512)
    elif case == "face_names":
        msgs = _msgs(rig, face_names=[f"x{i}" for i in range(15)])
    else:
        msgs = _msgs(rig)
        msgs["BodyShape"] = BodyShape(height_m=1.7, weights={"torso_upper": 0.1})
    with pytest.raises(StageFailure, match="capture cap-bad"):
        n.run(msgs, capture_id="cap-bad")
    [ready] = n.run(_msgs(rig), capture_id="cap-after")   # still serving
    assert Path(ready.files["glb"]).is_file()


def test_missing_or_mismatched_part_names_the_capture(node):
    """The runtime joins by capture id; should a part still be absent, or carry another capture's
    envelope, process() fails that capture naming it (and the node serves the next)."""
    from avatarbooth.messages import make_envelope
    from avatarbooth.runtime.node import Context

    n, out = node
    msgs = _msgs(n.node.rig)
    partial = {k: v for k, v in msgs.items() if k != "FaceTexture"}
    with pytest.raises(StageFailure, match="capture cap-miss: exporter is missing FaceTexture"):
        n.node.process(partial, Context("cap-miss"))
    envs = {s: make_envelope(m, "cap-mix", producer="test") for s, m in msgs.items()}
    envs["BodyShape"] = make_envelope(msgs["BodyShape"], "cap-other", producer="test")
    with pytest.raises(StageFailure, match="capture cap-mix: BodyShape belongs to capture cap-other"):
        n.node.process(msgs, Context("cap-mix", envelopes=envs))
    assert not (out / "cap-miss").exists() and not (out / "cap-mix").exists()
    [ready] = n.run(_msgs(n.node.rig), capture_id="cap-after-mix")
    assert Path(ready.files["glb"]).is_file()


def test_node_helmet_override_per_capture(node):
    n, out = node
    [ready] = n.run(_msgs(n.node.rig), capture_id="cap-ovr", overrides={"helmet": False})
    assert json.loads(Path(ready.files["json"]).read_text())["helmet"] is False


def test_subject_from_the_store_catalogue(tmp_path):
    store_mod = importlib.import_module("avatarbooth.store")
    from avatarbooth.nodes.exporter.node import _exporter_subject

    cat = store_mod.Catalogue(tmp_path / "catalogue.sqlite")
    cat.add_capture("cap-cat", "Grace Hopper")
    cat.close()
    assert _exporter_subject(str(tmp_path), "cap-cat") == "Grace Hopper"
    assert _exporter_subject(str(tmp_path), "no-such") == ""


def test_texture_as_pixels_exports_the_same_avatar_as_its_png(tmp_path, template_rig):
    """FaceTexture's ``image`` (what the texture builder sends) and the same pixels as a PNG give
    byte-identical glb and vrm files: the pixels are used as they arrive, nothing is decoded."""
    rig = template_rig
    files = {}
    for kind in ("png", "image"):
        msgs = _msgs(rig)
        if kind == "image":
            t = msgs["FaceTexture"]
            msgs["FaceTexture"] = FaceTexture(image=rig.reference_texture(), camera=t.camera, size=t.size,
                                              skin_tone=t.skin_tone)
            assert msgs["FaceTexture"].png == b""
        n = InlineNode(Exporter, {"out": str(tmp_path / kind), "rig": rig})
        try:
            [ready] = n.run(msgs, capture_id="cap-tex")
        finally:
            n.close()
        files[kind] = {k: Path(ready.files[k]).read_bytes() for k in ("glb", "vrm")}
    assert files["image"] == files["png"]


def test_texture_of_the_wrong_shape_fails_the_capture(node):
    n, _ = node
    msgs = _msgs(n.node.rig)
    msgs["FaceTexture"] = FaceTexture(image=np.zeros((512, 512, 3), np.uint8), camera="c1", size=1024)
    with pytest.raises(StageFailure, match="capture cap-shape: face texture is uint8 \\(512, 512, 3\\)"):
        n.run(msgs, capture_id="cap-shape")
