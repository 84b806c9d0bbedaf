"""Every exported .glb and .vrm passes the Khronos glTF Validator (npm gltf-validator) with 0
errors and 0 warnings, and `avatarbooth validate --json` reports it."""
from __future__ import annotations

import json
import os
from pathlib import Path
import subprocess
import sys

import numpy as np
import pytest

from avatarbooth.gltf import glb as G

from avatarbooth.gltf.validate import khronos_available, validate_files
from avatarbooth.nodes.exporter.export import export_avatar

@pytest.fixture(autouse=True, scope="module")
def _khronos_validator_installed():
    """The validator is a test requirement (tools/setup.sh installs it): its absence fails."""
    ok, why = khronos_available()
    assert ok, why


@pytest.fixture(scope="module")
def files(tmp_path_factory, template_rig):
    out = tmp_path_factory.mktemp("val")
    paths = []
    rig = template_rig
    rng = np.random.default_rng(1)
    for helmet in (True, False):
        w = rng.uniform(0, 1, len(rig.face_names))
        v = rng.uniform(0, 1, len(rig.body_names))
        files = export_avatar(rig, f"r1-h{int(helmet)}", w, v, 1.62 + 0.2 * helmet, 61.0,
                              rig.reference_texture(), out, helmet=helmet, skin_tone=(70, 120, 190))
        paths += [files["glb"], files["vrm"]]
    return paths


def test_khronos_zero_errors_zero_warnings(files):
    reports = validate_files(files)
    for r in reports:
        k = r["khronos"]
        msgs = [(m["severity"], m["code"], m["pointer"]) for m in k["messages"] if m["severity"] in ("error", "warning")]
        assert k["errors"] == 0 and k["warnings"] == 0, (r["file"], msgs)
        # the only infos: VRMC_vrm / VRMC_materials_mtoon being extensions the validator does not
        # know, and (in the .vrm) the thumbnail image, which only VRMC_vrm.meta references
        infos = {(m["code"], m.get("pointer", "")) for m in k["messages"] if m["severity"] == "info"}
        doc, _ = G.read_glb(Path(r["file"]).read_bytes())
        thumb = ((doc.get("extensions") or {}).get("VRMC_vrm") or {}).get("meta", {}).get("thumbnailImage")
        allowed = {"UNSUPPORTED_EXTENSION"}
        unused = {p for c, p in infos if c == "UNUSED_OBJECT"}
        if thumb is not None:
            assert unused <= {f"/images/{thumb}"}, unused
            allowed.add("UNUSED_OBJECT")
        assert {c for c, _ in infos} <= allowed, infos
        assert all(c["ok"] for c in r["checks"] if c["severity"] == "error"), [c for c in r["checks"] if not c["ok"]]
        assert r["ok"]


def test_validate_command_json(files, tmp_path):
    proc = subprocess.run([sys.executable, "-m", "avatarbooth.cli", "validate", *files[:2], "--json"],
                          capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert out["ok"] and [f["file"] for f in out["files"]] == files[:2]
    # relative paths, as an operator types them, from another working directory (one file: the
    # template rig's avatars take the validator seconds each)
    rel = [os.path.relpath(f, tmp_path) for f in files[:1]]
    proc = subprocess.run([sys.executable, "-m", "avatarbooth.cli", "validate", *rel, "--json"],
                          capture_output=True, text=True, timeout=180, cwd=tmp_path,
                          env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])})
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    out = json.loads(proc.stdout)
    assert out["ok"] and [f["file"] for f in out["files"]] == rel
    assert all(f["khronos"]["errors"] == 0 for f in out["files"])
    # a broken file: exit 1 and the validator's error in the report
    bad = tmp_path / "broken.glb"
    data = bytearray(open(files[0], "rb").read())
    bad.write_bytes(bytes(data[: len(data) // 2]))
    proc = subprocess.run([sys.executable, "-m", "avatarbooth.cli", "validate", str(bad), "--json"],
                          capture_output=True, text=True, timeout=180)
    assert proc.returncode == 1
    rep = json.loads(proc.stdout)["files"][0]
    assert rep["ok"] is False and rep["khronos"]["errors"] > 0


def test_third_party_files_are_valid_gltf_but_not_our_avatars(shared_data):
    """Third-party samples (read in place from ../shared/data): the Khronos validator accepts
    them, our avatar checks reject them (no visemes/ARKit names, no 31-joint CMU skin, no extras)."""
    base = shared_data / "gltf_vrm"
    files = [base / "VRM-Addon-for-Blender_tests_resources/5.2/out/blend/expression_migration.vrm",
             base / "three_js_RobotExpressive_via_adibkn1_robot/RobotExpressive.glb"]
    files = [f for f in files if f.is_file()]
    if not files:
        pytest.skip("gltf_vrm samples absent")
    for r in validate_files(files):
        assert r["khronos"]["errors"] == 0
        failed = {c["check"] for c in r["checks"] if not c["ok"]}
        assert {"morph_target_names", "joint_count", "extras_avatarbooth"} <= failed
        assert r["ok"] is False
