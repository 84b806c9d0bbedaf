"""`avatarbooth validate`: the Khronos glTF Validator plus our own checks of an exported avatar.

The Khronos validator (npm `gltf-validator`, run by Node.js through tools/js/validate.mjs)
checks glTF 2.0 conformance; it does not check the VRMC_vrm extension or what avatar consumers
rely on, so `avatar_checks` adds: morph target names present (the 15 visemes and 52 ARKit units),
the skin's joint count, at most 4 influences per vertex with weights summing to 1,
asset.extras.avatarbooth present, and for .vrm files the VRM 1.0 structure (required humanoid
bones, expression binds pointing at real morph targets, lookAt, firstPerson, meta, distinct
mesh and bone names, MToon materials, a thumbnail), and, given the rig, the geometry check
(`geometry.exported_geometry_check`: no triangle turned > 60° from the template's, no edge
> 3× its template length).
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np

from avatarbooth.progress import track

from . import glb as G
from .names import ANIM_NAMES, VRM_REQUIRED_BONES

EXTRAS_KEYS = ("capture_id", "rig_version", "height_m", "ipd_mm", "face_weights", "body_weights")
SEVERITY = {0: "error", 1: "warning", 2: "info", 3: "hint"}


def js_tools_dir() -> Path:
    """tools/js of the checkout (or $AVATARBOOTH_JS_TOOLS)."""
    env = os.environ.get("AVATARBOOTH_JS_TOOLS")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[2] / "tools" / "js"


def khronos_available() -> tuple[bool, str]:
    """(True, "") when Node.js and tools/js's gltf-validator are installed, else (False, what to do)."""
    tools = js_tools_dir()
    if shutil.which("node") is None:
        return False, "Node.js (node) is not on PATH; install Node.js 20"
    if not (tools / "node_modules" / "gltf-validator").is_dir():
        return False, f"npm packages are not installed; run: npm ci --prefix {tools}"
    return True, ""


def run_khronos(files, timeout_s: float = 180.0) -> dict:
    """{file: summary} from the Khronos validator; raises RuntimeError when it cannot run."""
    ok, why = khronos_available()
    if not ok:
        raise RuntimeError(why)
    tools = js_tools_dir()
    # the script runs in tools/js, so hand it absolute paths; report under the caller's names
    given = {os.path.abspath(str(f)): str(f) for f in files}
    proc = subprocess.run(["node", str(tools / "validate.mjs"), *given], cwd=tools,
                          capture_output=True, text=True, timeout=timeout_s)
    if proc.returncode != 0:
        raise RuntimeError(f"gltf-validator failed (exit {proc.returncode}): {proc.stderr.strip()[:500]}")
    data = json.loads(proc.stdout)
    out = {}
    for r in data["reports"]:
        r["file"] = given.get(r["file"], r["file"])
        if "error" in r:
            out[r["file"]] = {"errors": 1, "warnings": 0, "infos": 0, "hints": 0, "version": data["validatorVersion"],
                              "messages": [{"code": "VALIDATOR_REJECTED", "severity": "error", "message": r["error"]}]}
            continue
        iss = r["report"]["issues"]
        out[r["file"]] = {
            "version": data["validatorVersion"],
            "errors": iss["numErrors"], "warnings": iss["numWarnings"], "infos": iss["numInfos"],
            "hints": iss["numHints"],
            "messages": [{"code": m["code"], "severity": SEVERITY.get(m["severity"], str(m["severity"])),
                          "message": m["message"], "pointer": m.get("pointer", "")} for m in iss["messages"]],
        }
    return out


def _check(checks, name, ok, detail="", severity="error"):
    """A check result; a failed check of severity "warning" is reported but does not fail the file."""
    checks.append({"check": name, "ok": bool(ok), "detail": detail, "severity": severity})


def avatar_checks(data: bytes, *, expect_vrm: bool | None = None) -> list[dict]:
    """Our own checks of an avatarbooth .glb/.vrm (list of {check, ok, detail})."""
    checks: list[dict] = []
    try:
        doc, binary = G.read_glb(data)
    except (G.GlbError, ValueError) as exc:
        _check(checks, "glb_readable", False, str(exc))
        return checks
    _check(checks, "glb_readable", True)
    try:
        _content_checks(checks, doc, binary, expect_vrm)
    except (KeyError, IndexError, TypeError, ValueError) as exc:
        _check(checks, "content_readable", False, f"{type(exc).__name__}: {exc}")
    return checks


def _content_checks(checks, doc, binary, expect_vrm):
    meshes = doc.get("meshes", [])
    # morph target names
    names_seen = set()
    bad_names = []
    for i, m in enumerate(meshes):
        n_targets = {len(p.get("targets", [])) for p in m.get("primitives", [])}
        tn = (m.get("extras") or {}).get("targetNames")
        if n_targets != {0}:
            if not isinstance(tn, list) or {len(tn)} != n_targets:
                bad_names.append(f"mesh {i} ({m.get('name')}): targetNames {None if tn is None else len(tn)} "
                                 f"for {sorted(n_targets)} targets")
            else:
                names_seen.update(tn)
    missing = [n for n in ANIM_NAMES if n not in names_seen]
    _check(checks, "morph_target_names", not bad_names and not missing,
           "; ".join(bad_names) + (f" missing {len(missing)}: {missing[:6]}" if missing else ""))
    # skin
    skins = doc.get("skins", [])
    joints_ok = len(skins) >= 1 and all(len(s.get("joints", [])) == 31 for s in skins)
    _check(checks, "joint_count", joints_ok, f"skins joints {[len(s.get('joints', [])) for s in skins]}, expected 31")
    worst, extra_sets, n_vertices = 0.0, [], 0
    for i, m in enumerate(meshes):
        for k, p in enumerate(m.get("primitives", [])):
            a = p.get("attributes", {})
            if "JOINTS_1" in a or "WEIGHTS_1" in a:
                extra_sets.append(f"mesh {i} primitive {k}")
            if "WEIGHTS_0" in a:
                wts = G.read_accessor(doc, binary, a["WEIGHTS_0"]).astype(np.float64)
                n_vertices += len(wts)
                if len(wts):
                    worst = max(worst, float(np.abs(wts.sum(1) - 1).max()))
                if (wts < 0).any():
                    worst = max(worst, 1.0)
            elif "POSITION" in a and skins:
                extra_sets.append(f"mesh {i} primitive {k} has no WEIGHTS_0")
    _check(checks, "weights_sum_to_1", n_vertices > 0 and worst < 1e-5 and not extra_sets,
           f"max |Σw − 1| = {worst:.2e} over {n_vertices} vertices" + (f"; {extra_sets}" if extra_sets else ""))
    # extras
    ex = ((doc.get("asset") or {}).get("extras") or {}).get("avatarbooth")
    missing_keys = [k for k in EXTRAS_KEYS if not isinstance(ex, dict) or k not in ex]
    _check(checks, "extras_avatarbooth", not missing_keys, f"missing {missing_keys}" if missing_keys else "")
    # VRM
    vrm = (doc.get("extensions") or {}).get("VRMC_vrm")
    if expect_vrm or vrm is not None:
        _check(checks, "vrm_present", vrm is not None and "VRMC_vrm" in doc.get("extensionsUsed", []),
               "extensions.VRMC_vrm and extensionsUsed")
        if vrm is not None:
            checks.extend(vrm_checks(doc, vrm))
            checks.extend(gaze_checks(doc, binary, vrm))


def vrm_checks(doc: dict, vrm: dict) -> list[dict]:
    """Checks of the VRMC_vrm extension the Khronos validator skips: spec version, humanoid bone
    map, expression presets bound to morphs, lookAt type, firstPerson, meta permissions."""
    checks: list[dict] = []
    nodes = doc.get("nodes", [])
    meshes = doc.get("meshes", [])
    _check(checks, "vrm_spec_version", vrm.get("specVersion") == "1.0", str(vrm.get("specVersion")))
    bones = (vrm.get("humanoid") or {}).get("humanBones", {})
    missing = [b for b in VRM_REQUIRED_BONES if b not in bones]
    bad = [b for b, v in bones.items() if not (0 <= v.get("node", -1) < len(nodes))]
    used = [v.get("node") for v in bones.values()]
    _check(checks, "vrm_humanoid", not missing and not bad and len(set(used)) == len(used),
           f"missing {missing}, bad nodes {bad}" if (missing or bad) else f"{len(bones)} bones")
    problems = []
    ex = vrm.get("expressions") or {}
    for group in ("preset", "custom"):
        for name, e in (ex.get(group) or {}).items():
            for b in e.get("morphTargetBinds", []):
                n = b.get("node", -1)
                mesh = nodes[n].get("mesh") if 0 <= n < len(nodes) else None
                if mesh is None:
                    problems.append(f"{name}: node {n} has no mesh")
                    continue
                nt = len(meshes[mesh]["primitives"][0].get("targets", []))
                if not (0 <= b.get("index", -1) < nt) or not (0 <= b.get("weight", -1) <= 1):
                    problems.append(f"{name}: bind {b}")
    needed = ["aa", "ih", "ou", "ee", "oh", "blink", "blinkLeft", "blinkRight", "lookUp", "lookDown",
              "lookLeft", "lookRight"]
    unbound = [n for n in needed if not (ex.get("preset") or {}).get(n, {}).get("morphTargetBinds")]
    _check(checks, "vrm_expressions", not problems and not unbound,
           "; ".join(problems[:5]) + (f" unbound presets {unbound}" if unbound else ""))
    la = vrm.get("lookAt") or {}
    _check(checks, "vrm_look_at", la.get("type") == "expression", f"type {la.get('type')}")
    fp = (vrm.get("firstPerson") or {}).get("meshAnnotations", [])
    third = [a["node"] for a in fp if a.get("type") == "thirdPersonOnly"]
    head_named = [i for i, nd in enumerate(nodes) if nd.get("name") in ("Head", "HeadMesh") and "mesh" in nd]
    _check(checks, "vrm_first_person", bool(third) and bool(head_named) and all(h in third for h in head_named),
           f"thirdPersonOnly nodes {third}")
    mesh_names = {nd.get("name") for nd in nodes if "mesh" in nd}
    bone_names = {nd.get("name") for nd in nodes if "mesh" not in nd}
    clash = sorted(n for n in mesh_names & bone_names if n)
    _check(checks, "distinct_mesh_bone_names", not clash, f"names used by a mesh and a bone: {clash}" if clash else "")
    mats = doc.get("materials", [])
    no_mtoon = [m.get("name") for m in mats if "VRMC_materials_mtoon" not in (m.get("extensions") or {})]
    _check(checks, "vrm_mtoon", bool(mats) and not no_mtoon
           and "VRMC_materials_mtoon" in doc.get("extensionsUsed", []),
           f"materials without VRMC_materials_mtoon: {no_mtoon}" if no_mtoon else "")
    thumb = (vrm.get("meta") or {}).get("thumbnailImage")
    _check(checks, "vrm_thumbnail", isinstance(thumb, int) and 0 <= thumb < len(doc.get("images", [])),
           f"meta.thumbnailImage {thumb}")
    meta = vrm.get("meta") or {}
    _check(checks, "vrm_meta", bool(meta.get("name")) and bool(meta.get("authors"))
           and meta.get("licenseUrl") == "https://vrm.dev/licenses/1.0/", f"avatarPermission {meta.get('avatarPermission')}")
    return checks


def gaze_checks(doc: dict, binary: bytes, vrm: dict) -> list[dict]:
    """Do lookUp/Down/Left/Right move the pupils that way? (warning-level semantic check)

    For each look preset, the bound morph deltas (× bind weight) are summed on the primitives
    whose material is named "eye"; the front (+Z-most 15 %) vertices of each eyeball must move
    up for lookUp, down for lookDown, toward +X (the avatar's left) for lookLeft and toward −X
    for lookRight.
    """
    checks: list[dict] = []
    nodes, meshes = doc.get("nodes", []), doc.get("meshes", [])
    mats = [m.get("name") for m in doc.get("materials", [])]
    want = {"lookUp": (1, +1), "lookDown": (1, -1), "lookLeft": (0, +1), "lookRight": (0, -1)}
    preset = (vrm.get("expressions") or {}).get("preset") or {}
    bad, seen = [], False
    for expr, (axis, sign) in want.items():
        moves = []
        for b in (preset.get(expr) or {}).get("morphTargetBinds", []):
            mesh = meshes[nodes[b["node"]]["mesh"]]
            for prim in mesh["primitives"]:
                if prim.get("material") is None or mats[prim["material"]] != "eye" or not prim.get("targets"):
                    continue
                pos = G.read_accessor(doc, binary, prim["attributes"]["POSITION"]).astype(np.float64)
                d = G.read_accessor(doc, binary, prim["targets"][b["index"]]["POSITION"]) * b["weight"]
                for side in (pos[:, 0] > 0, pos[:, 0] <= 0):
                    if side.sum() < 4:
                        continue
                    z = pos[side, 2]
                    front = z >= np.quantile(z, 0.85)
                    moves.append(float(d[side][front, axis].mean()))
        if not moves:
            continue
        seen = True
        total = float(np.sum(moves))
        if not total * sign > 0:
            bad.append(f"{expr} moves the pupils {'+-'[total < 0]}{'XY'[axis]} ({total * 1e3:+.2f} mm)")
    if seen:
        _check(checks, "vrm_gaze_directions", not bad, "; ".join(bad), severity="warning")
    return checks


def geometry_checks(data: bytes, rig, template=None) -> list[dict]:
    """The geometry check of one exported file against `rig` (one check; see `geometry`)."""
    from .geometry import exported_geometry_check

    checks: list[dict] = []
    try:
        doc, binary = G.read_glb(data)
        res = exported_geometry_check(doc, binary, rig, template=template)
    except (G.GlbError, KeyError, IndexError, TypeError, ValueError) as exc:
        _check(checks, "geometry", False, f"{type(exc).__name__}: {exc}", severity="warning")
        return checks
    # a flipped or stretched triangle is an error (the exporter damps the face shapes where they
    # fold and names what it cannot unfold); a file it cannot check (another rig) only warns
    if res["folded"]:
        _check(checks, "geometry", False, res["detail"] + " — re-export it with this version "
               "(the exporter unfolds the face shapes) or re-fit the face", severity="error")
    else:
        _check(checks, "geometry", res["ok"], res["detail"], severity="warning")
    return checks


def validate_files(files, *, khronos: bool = True, rig=None) -> list[dict]:
    """[{file, ok, khronos: summary | None, checks: [...]}] for each file; with `rig` (the rig
    the files were exported with) the geometry check as well."""
    files = [str(f) for f in files]
    for f in files:
        if not os.path.isfile(f):
            raise RuntimeError(f"{f}: no such file")
    kh = run_khronos(files) if khronos else {}
    out, tpl = [], None
    for f in track(files, "validate"):
        data = Path(f).read_bytes()
        checks = avatar_checks(data, expect_vrm=f.lower().endswith(".vrm"))
        if rig is not None:
            if tpl is None:
                from .template import ExportTemplate

                tpl = ExportTemplate(rig, with_normal_targets=False)
            checks += geometry_checks(data, rig, tpl)
        k = kh.get(f)
        ok = all(c["ok"] for c in checks if c["severity"] == "error") and (k is None or k["errors"] == 0)
        out.append({"file": f, "ok": ok, "bytes": len(data), "khronos": k, "checks": checks})
    return out
