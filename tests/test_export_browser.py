"""A real consumer: three.js + @pixiv/three-vrm in headless Chromium load the exported .glb and
.vrm from a local server, find the humanoid bones and expressions, and the rendered pixels change
when an arm is posed and a viseme is set. Skips without Chromium or tools/js packages."""
from __future__ import annotations

import numpy as np
import pytest

from avatarbooth.gltf.browser import browser_available, browser_check
from avatarbooth.nodes.exporter.export import export_avatar

pytestmark = [pytest.mark.browser, pytest.mark.timeout(400)]


@pytest.fixture(autouse=True, scope="module")
def _browser_installed():
    """Chromium and tools/js are test requirements (tools/setup.sh installs them): absence fails."""
    ok, why = browser_available()
    assert ok, why


def test_three_vrm_loads_poses_and_animates(tmp_path, template_rig):
    rig = template_rig
    rng = np.random.default_rng(11)
    files = export_avatar(rig, "browser-1", rng.uniform(0.3, 0.7, len(rig.face_names)),
                             rng.uniform(0, 0.5, len(rig.body_names)), 1.72, 63.0,
                             rig.reference_texture(), tmp_path / "out")
    report = browser_check([files["glb"], files["vrm"]], tmp_path / "shots")
    assert "results" in report, report
    glb, vrm = report["results"]
    for r in (glb, vrm):
        assert "error" not in r, r.get("error")
        assert r["skinnedMeshes"] >= 2 and r["boneCount"] == 31
        assert r["morphTargetNames"] == 67 and r["hasVisemeAa"]
        assert abs(r["bbox"]["min"][1]) < 0.01 and 1.72 <= r["bbox"]["max"][1] < 1.9  # helmet on top
        assert r["foregroundPixels"] > 5000
        assert r["armChangedPixels"] > 500, "posing the left upper arm did not change the picture"
        assert r["visemeChangedPixels"] > 100, "the aa viseme did not change the face"
        assert r["ok"]
    assert not glb["isVrm"] and "LeftArm" in glb["boneNames"]
    assert vrm["isVrm"] and vrm["missingBones"] == [] and vrm["missingPresets"] == []
    for e in ("aa", "ih", "ou", "ee", "oh", "blink", "lookLeft", "happy", "viseme_PP", "jawOpen"):
        assert e in vrm["expressions"]
    assert vrm["lookAtType"] == "VRMLookAtExpressionApplier"
    assert sorted(vrm["firstPerson"]) == ["auto", "thirdPersonOnly", "thirdPersonOnly"]
    # the wearer sees no face, eye, mouth or helmet mesh, and a body cut below the head
    print("first person:", vrm["firstPersonSeen"], "hidden:", vrm["firstPersonHidden"],
          vrm["firstPersonTriangles"], "of", vrm["thirdPersonTriangles"], "triangles")
    assert vrm["firstPersonSeen"] and not any(n.startswith(("HeadMesh", "Helmet")) for n in vrm["firstPersonSeen"])
    assert any(n.startswith("HeadMesh") for n in vrm["firstPersonHidden"])
    assert 0 < vrm["firstPersonTriangles"] < vrm["thirdPersonTriangles"]
    # MToon materials (three-vrm's MToonMaterial) only in the .vrm; meta names the avatar; thumbnail
    assert vrm["mtoonMaterials"] == vrm["materials"] >= 3 and glb.get("mtoonMaterials", 0) == 0
    assert vrm["thumbnail"] == [256, 256] and "browser-1" in vrm["metaName"]
    assert vrm["metaAvatarPermission"] == "onlyAuthor"
    for key in ("shotBody", "shotPosed", "shotFace", "shotViseme"):
        assert (tmp_path / "shots").joinpath(vrm[key].split("/")[-1]).stat().st_size > 1000
