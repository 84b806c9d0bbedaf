"""`avatarbooth avatars OUT` reads the exporter's index."""
from __future__ import annotations

import json

from avatarbooth.cli import main


def test_table_lists_each_avatar(tmp_path, capsys):
    index = {"version": 1, "avatars": [
        {"capture_id": "cap-1", "subject": "Ada", "height_m": 1.712, "ipd_mm": 63.04, "glb": "cap-1/avatar.glb"},
        {"capture_id": "cap-2", "subject": "Bo", "height_m": 1.8, "ipd_mm": None, "glb": "cap-2/avatar.glb"},
    ]}
    (tmp_path / "index.json").write_text(json.dumps(index))
    assert main(["avatars", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "Ada" in out and "1.712" in out and "63.0" in out and "cap-2/avatar.glb" in out
    assert "2 avatar(s)" in out
    assert main(["avatars", str(tmp_path), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["avatars"][0]["subject"] == "Ada"


def test_missing_index_is_a_clear_error(tmp_path, capsys):
    assert main(["avatars", str(tmp_path)]) == 1
    assert "no avatar has been exported" in capsys.readouterr().err


def test_a_broken_feature_module_leaves_the_other_commands_working(monkeypatch, capsys):
    import sys
    import types

    from avatarbooth import cli

    broken = types.ModuleType("avatarbooth._broken_for_test")
    monkeypatch.setitem(sys.modules, "avatarbooth._broken_for_test", None)  # import raises ImportError
    monkeypatch.setattr(cli, "COMMAND_MODULES", ["avatarbooth._broken_for_test", "avatarbooth.avatars"])
    parser = cli.build_parser()
    assert "avatars" in parser.format_help()
    assert "avatarbooth._broken_for_test are unavailable" in capsys.readouterr().err
    del broken


def test_face_picture_and_photo_listed_beside_each_avatar(tmp_path, capsys, template_rig):
    """A real export writes face.jpg (the .vrm's thumbnail); the index names it, `avatars` prints
    its path and, given the store, the photo's (the landmark detector's face crop)."""
    import cv2
    import numpy as np

    from avatarbooth.nodes.exporter.export import export_avatar

    rig = template_rig
    out, store = tmp_path / "out", tmp_path / "store"
    files = export_avatar(rig, "cap-7", np.full(len(rig.face_names), 0.5), np.zeros(len(rig.body_names)),
                          1.7, 63.0, rig.reference_texture(), out, extras={"subject": "Ada"})
    face = out / "cap-7" / "face.jpg"
    assert files["face"] == str(face)
    img = cv2.imread(str(face))
    assert img is not None and img.shape == (256, 256, 3)
    (store / "cap-7").mkdir(parents=True)
    cv2.imwrite(str(store / "cap-7" / "landmarks_preview.jpg"), np.zeros((8, 8, 3), np.uint8))
    index = json.loads((out / "index.json").read_text())
    assert index["avatars"][0]["face"] == "cap-7/face.jpg"
    assert main(["avatars", str(out), "--store", str(store)]) == 0
    text = capsys.readouterr().out
    assert str(face) in text and str(store / "cap-7" / "landmarks_preview.jpg") in text
    assert main(["avatars", str(out)]) == 0
    assert str(face) in capsys.readouterr().out
