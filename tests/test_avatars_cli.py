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
