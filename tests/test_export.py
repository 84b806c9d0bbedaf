"""Exporter: .glb/.vrm files read back with an independent reader (pygltflib + numpy).

Runs on the template rig (assets/rig), the rig the station exports.
"""
from __future__ import annotations

import importlib
import json
import multiprocessing as mp
import struct
from pathlib import Path

import numpy as np
import pytest

from avatarbooth.gltf import glb as G
from avatarbooth.gltf.names import ANIM_NAMES, VISEMES, cmu_name
from avatarbooth.nodes.exporter.export import (ExportError, MAX_FILE_BYTES, bake_avatar, export_avatar, export_avatar_full,
                                               get_template)
from avatarbooth.nodes.exporter.index import update_index

pygltflib = importlib.import_module("pygltflib")

#: every file exported by this module; the last test runs the Khronos validator over all of them
EXPORTED: list[str] = []


def _export(*args, **kw):
    res = export_avatar_full(*args, **kw)
    EXPORTED.extend([res.files["glb"], res.files["vrm"]])
    return res


@pytest.fixture(scope="module")
def rig(template_rig):
    return template_rig


def _inputs(rig, seed=3):
    rng = np.random.default_rng(seed)
    w = rng.uniform(0.2, 0.8, len(rig.face_names))
    v = rng.uniform(0.0, 0.7, len(rig.body_names))
    tex = rig.reference_texture().copy()
    tex[480:544, 480:544] = (0, 0, 255)  # a mark to find again in the embedded JPEG
    return w, v, tex


@pytest.fixture(scope="module")
def exported(rig, tmp_path_factory):
    out = tmp_path_factory.mktemp("out")
    w, v, tex = _inputs(rig)
    res = _export(rig, "cap-001", w, v, 1.68, 62.5, tex, out, extras={"subject": "Ada"})
    return rig, out, res, w, v


# --- an independent reader --------------------------------------------------------------------

_DT = {5126: np.float32, 5121: np.uint8, 5123: np.uint16, 5125: np.uint32}
_N = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}


def _load(path):
    g = pygltflib.GLTF2().load_binary(str(path))
    return g, g.binary_blob()


def _acc(g, blob, i):
    a = g.accessors[i]
    n, dt = _N[a.type], np.dtype(_DT[a.componentType])
    if a.bufferView is not None:
        bv = g.bufferViews[a.bufferView]
        off = (bv.byteOffset or 0) + (a.byteOffset or 0)
        assert bv.byteStride in (None, n * dt.itemsize)
        out = np.frombuffer(blob, dt, a.count * n, off).reshape(a.count, n).astype(np.float64)
    else:
        out = np.zeros((a.count, n))
    if a.sparse is not None:
        sp = a.sparse
        ib, vb = g.bufferViews[sp.indices.bufferView], g.bufferViews[sp.values.bufferView]
        idx = np.frombuffer(blob, _DT[sp.indices.componentType], sp.count,
                            (ib.byteOffset or 0) + (sp.indices.byteOffset or 0))
        vals = np.frombuffer(blob, dt, sp.count * n, (vb.byteOffset or 0) + (sp.values.byteOffset or 0))
        out[idx.astype(int)] = vals.reshape(-1, n)
    return out


def _world(g):
    n = len(g.nodes)
    parent = {c: i for i, nd in enumerate(g.nodes) for c in (nd.children or [])}
    W = [None] * n

    def get(i):
        if W[i] is None:
            nd = g.nodes[i]
            assert nd.rotation in (None, [0, 0, 0, 1]) and nd.scale in (None, [1, 1, 1]) and nd.matrix is None
            L = np.eye(4)
            L[:3, 3] = nd.translation or [0, 0, 0]
            W[i] = L if i not in parent else get(parent[i]) @ L
        return W[i]

    return np.stack([get(i) for i in range(n)])


def _skinned(g, blob, prim, world, local_rot=None):
    """Vertex positions of a primitive skinned by the file's joints and IBMs (optionally posed)."""
    skin = g.skins[0]
    ibm = _acc(g, blob, skin.inverseBindMatrices).reshape(-1, 4, 4).transpose(0, 2, 1)
    if local_rot is not None:
        world = _posed_world(g, local_rot)
    M = world[skin.joints] @ ibm
    pos = _acc(g, blob, prim.attributes.POSITION)
    j = _acc(g, blob, prim.attributes.JOINTS_0).astype(int)
    w = _acc(g, blob, prim.attributes.WEIGHTS_0)
    Mv = np.einsum("vk,vkab->vab", w, M[j])
    return np.einsum("vab,vb->va", Mv[:, :3, :3], pos) + Mv[:, :3, 3], pos


def _posed_world(g, local_rot):
    n = len(g.nodes)
    parent = {c: i for i, nd in enumerate(g.nodes) for c in (nd.children or [])}
    W = [None] * n

    def get(i):
        if W[i] is None:
            L = np.eye(4)
            L[:3, 3] = g.nodes[i].translation or [0, 0, 0]
            if i in local_rot:
                L[:3, :3] = local_rot[i]
            W[i] = L if i not in parent else get(parent[i]) @ L
        return W[i]

    return np.stack([get(i) for i in range(n)])


def _mesh(g, name):
    for nd in g.nodes:
        if nd.name == name and nd.mesh is not None:
            return g.meshes[nd.mesh]
    return None


# --- tests ------------------------------------------------------------------------------------

def test_files_written_atomically_with_index(exported):
    rig, out, res, *_ = exported
    cap = out / "cap-001"
    assert sorted(p.name for p in cap.iterdir()) == ["avatar.glb", "avatar.json", "avatar.vrm", "face.jpg"]
    for k in ("glb", "vrm", "json"):
        assert Path(res.files[k]).stat().st_size == res.sizes[k] <= MAX_FILE_BYTES
    idx = json.loads((out / "index.json").read_text())
    assert [a["capture_id"] for a in idx["avatars"]] == ["cap-001"]
    assert idx["avatars"][0]["glb"] == "cap-001/avatar.glb" and idx["avatars"][0]["subject"] == "Ada"


def test_extras_and_sidecar(exported):
    rig, out, res, w, v = exported
    g, _ = _load(res.files["glb"])
    extras = g.asset.extras["avatarbooth"]
    side = json.loads(Path(res.files["json"]).read_text())
    for k in ("capture_id", "rig_version", "height_m", "ipd_mm", "face_weights", "body_weights"):
        assert extras[k] == side[k]
    assert extras["capture_id"] == "cap-001" and extras["rig_version"] == rig.version
    assert extras["ipd_mm"] == 62.5 and abs(extras["height_m"] - 1.68) < 1e-4
    assert list(extras["face_weights"]) == list(rig.face_names)
    assert list(extras["body_weights"]) == list(rig.body_names)
    # all face weights but head_size are the fit's; head_size is re-set (§5.3.1)
    k = list(rig.face_names).index("head_size")
    fw = np.array(list(extras["face_weights"].values()))
    assert np.allclose(np.delete(fw, k), np.delete(w, k))
    assert np.allclose(list(extras["body_weights"].values()), v)
    m = side["measurements"]
    assert 1.2 < m["eye_height_m"] < 1.68 and 0.2 < m["shoulder_width_m"] < 0.6
    assert side["subject"] == "Ada"


def test_skin_morph_names_and_textures(exported):
    rig, out, res, *_ = exported
    for path in (res.files["glb"], res.files["vrm"]):
        g, blob = _load(path)
        assert len(g.skins) == 1 and len(g.skins[0].joints) == 31
        assert [g.nodes[j].name for j in g.skins[0].joints] == [cmu_name(n) for n in rig.joint_names]
        head = _mesh(g, "HeadMesh")
        assert head.extras["targetNames"] == list(rig.anim_names)
        assert set(ANIM_NAMES) <= set(head.extras["targetNames"])
        for mesh in g.meshes:
            for prim in mesh.primitives:
                assert getattr(prim.attributes, "JOINTS_1", None) is None
                wts = _acc(g, blob, prim.attributes.WEIGHTS_0)
                assert np.abs(wts.sum(1) - 1).max() < 1e-6 and (wts >= 0).all()
                if prim.targets:
                    assert len(prim.targets) == len(mesh.extras["targetNames"]) == 67
        import cv2

        sizes = {}
        for img in g.images:
            bv = g.bufferViews[img.bufferView]
            data = blob[bv.byteOffset:bv.byteOffset + bv.byteLength]
            im = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
            sizes[img.name] = im.shape[:2]
            if img.name == "face":
                assert np.abs(im[500:524, 500:524].astype(int) - (0, 0, 255)).max() < 40
        expected = {"face": (1024, 1024), "body": (2048, 2048)}
        if path.endswith(".vrm"):
            expected["thumbnail"] = (256, 256)
        assert sizes == expected


def test_bind_pose_skinning_reproduces_baked_mesh(exported):
    rig, out, res, w, v = exported

    baked, _, _ = bake_avatar(rig, w, v, 1.68, get_template(rig))   # the exported mesh: lips shut, unfolded
    g, blob = _load(res.files["glb"])
    world = _world(g)
    tpl = get_template(rig)
    for group in tpl.groups:
        mesh = _mesh(g, group.name)
        for p, prim in zip(group.primitives, mesh.primitives):
            skinned, pos = _skinned(g, blob, prim, world)
            assert np.abs(skinned - pos).max() < 1e-5
            assert np.abs(pos - baked.vertices[p.vidx]).max() < 1e-6
    # joints of the file are the rig's joints for this identity
    J = world[g.skins[0].joints][:, :3, 3]
    assert np.abs(J - rig.joint_positions(baked.vertices)).max() < 1e-5


def test_face_texels_follow_the_geometry_moved_after_the_texture(exported):
    """The closed lips' seam and the unfolding move vertices the face texture was made for in
    their unmoved place: in the file each such vertex of the face material takes the texel of
    its new place in the face layout; every other vertex keeps the rig's."""
    rig, out, res, w, v = exported
    tpl = get_template(rig)
    baked, _, moved = bake_avatar(rig, w, v, 1.68, tpl)
    assert (np.abs(moved).max(1) > 1e-6).sum() > 20        # the lips' seam at least
    g, blob = _load(res.files["glb"])
    group = next(gr for gr in tpl.groups if any(p.material == "face" for p in gr.primitives))
    mesh = _mesh(g, group.name)
    S = rig.face_texture_size
    M = np.asarray(rig.face_mesh(np.full(len(rig.face_names), 0.5)), np.float64)
    cam = tpl.layout_camera
    for p, prim in zip(group.primitives, mesh.primitives):
        if p.material != "face":
            continue
        uv = _acc(g, blob, prim.attributes.TEXCOORD_0)
        rig_uv = np.frombuffer(p.uv, np.float32).reshape(-1, 2).astype(np.float64)
        d = moved[p.vidx]
        still = np.abs(d).max(1) <= 1e-7
        assert still.any() and np.abs(uv[still] - rig_uv[still]).max() < 1e-7
        # where the rig's texel is the layout's view of the vertex, the new one is its new place's
        on_layout = np.linalg.norm(rig_uv * S - 0.5 - cam.project(M[p.vidx]), axis=1) < 0.01
        sel = ~still & on_layout & (np.linalg.norm(d, axis=1) > 2e-4)
        assert sel.sum() > 10
        want = cam.project(M[p.vidx][sel] + d[sel])
        assert np.abs(uv[sel] * S - 0.5 - want).max() < 0.05
        assert np.percentile(np.linalg.norm((uv[sel] - rig_uv[sel]) * S, axis=1), 90) > 0.5


def test_posed_skinning_matches_rig_lbs(exported):
    """A posed arm skinned from the file equals the rig's own linear blend skinning."""
    rig, out, res, w, v = exported

    baked, _, _ = bake_avatar(rig, w, v, 1.68, get_template(rig))   # the exported mesh: lips shut, unfolded
    g, blob = _load(res.files["glb"])
    names = list(rig.joint_names)
    rot = np.tile(np.eye(3), (31, 1, 1))
    a = np.radians(60)
    rot[names.index("LeftArm")] = [[np.cos(a), np.sin(a), 0], [-np.sin(a), np.cos(a), 0], [0, 0, 1]]
    rot[names.index("Spine")] = [[np.cos(0.3), 0, np.sin(0.3)], [0, 1, 0], [-np.sin(0.3), 0, np.cos(0.3)]]
    expect = rig.skin(baked.vertices, baked.joints, rot)
    local = {j: rot[k] for k, j in enumerate(g.skins[0].joints)}
    tpl = get_template(rig)
    moved = 0.0
    for group in tpl.groups:
        mesh = _mesh(g, group.name)
        for p, prim in zip(group.primitives, mesh.primitives):
            skinned, pos = _skinned(g, blob, prim, None, local_rot=local)
            assert np.abs(skinned - expect[p.vidx]).max() < 1e-4
            moved = max(moved, float(np.abs(skinned - pos).max()))
    assert moved > 0.2  # the hand moved by tens of centimetres


def test_height_read_back_within_5mm(exported):
    rig, out, res, *_ = exported
    g, blob = _load(res.files["glb"])
    ys = []
    for name in ("Body", "HeadMesh"):
        for prim in _mesh(g, name).primitives:
            ys.append(_acc(g, blob, prim.attributes.POSITION)[:, 1])
    ys = np.concatenate(ys)
    assert abs((ys.max() - ys.min()) - 1.68) < 0.005
    assert abs(ys.min()) < 1e-4  # soles on the floor
    helmet = _mesh(g, "Helmet")
    top_helmet = max(_acc(g, blob, p.attributes.POSITION)[:, 1].max() for p in helmet.primitives)
    assert top_helmet > ys.max()  # the helmet is taller than the head: height is not measured on it


def test_each_viseme_moves_the_mouth(exported):
    rig, out, res, w, v = exported
    from avatarbooth.gltf.identity import bake_identity

    baked = bake_identity(rig, w, v, 1.68)
    mouth = baked.vertices[rig.landmark_vertices[48:68]].mean(0)
    g, blob = _load(res.files["glb"])
    tpl = get_template(rig)
    names = _mesh(g, "HeadMesh").extras["targetNames"]
    for vis in VISEMES:
        t = names.index(vis)
        disp, where = [], []
        for group in tpl.groups:
            if not group.morph_names:
                continue
            mesh = _mesh(g, group.name)
            for p, prim in zip(group.primitives, mesh.primitives):
                d = _acc(g, blob, prim.targets[t]["POSITION"])
                disp.append(np.linalg.norm(d, axis=1))
                where.append(baked.vertices[p.vidx])
        disp, where = np.concatenate(disp), np.concatenate(where)
        if vis == "viseme_sil":
            continue  # silence is the rest mouth (all-zero on the real rig)
        assert disp.max() > 0.001, vis
        centre = np.average(where, axis=0, weights=disp)
        assert np.linalg.norm(centre - mouth) < 0.05, (vis, centre - mouth)


def test_head_keeps_metric_size(rig, tmp_path):
    """§5.3.1: a shorter avatar keeps the face fit's metric head (landmarks + eyeball centres)."""
    w, v, tex = _inputs(rig, seed=5)
    from avatarbooth.gltf.identity import _head_points, bake_identity, head_scale_mapping

    k = list(rig.face_names).index("head_size")
    w[k] = 0.5
    fit = rig.body_mesh(w, v)                       # the 2.00 m rig the face fit worked on
    eyes_fit = rig.eye_centers(fit)
    P_fit = _head_points(rig, fit)
    scale_of, _ = head_scale_mapping(rig)
    for h in (1.55, 1.75, 1.95):
        b = bake_identity(rig, w, v, h)
        assert not b.head_size_clamped and b.head_size > 0.5
        eyes = rig.eye_centers(b.vertices)
        d_fit = np.linalg.norm(eyes_fit[0] - eyes_fit[1])
        err = abs(np.linalg.norm(eyes[0] - eyes[1]) - d_fit)
        assert err < 0.5 * d_fit * (1 - b.scale) or h > 1.9   # the uncompensated error is d·(1 − s)
        assert err < 0.003
        P = _head_points(rig, b.vertices)
        rms = np.sqrt((((P - P.mean(0)) - (P_fit - P_fit.mean(0))) ** 2).sum(1).mean())
        assert abs(rms - b.head_rms_m) < 1e-5 and rms < 0.004
        # without the compensation the head would shrink with the body
        naive = _head_points(rig, rig.body_mesh(w, v) * (h / b.vertices[:, 1].max() * b.scale))
        nrms = np.sqrt((((naive - naive.mean(0)) * b.scale - (P_fit - P_fit.mean(0))) ** 2).sum(1).mean())
        assert rms < 0.5 * nrms or h > 1.9
        top = b.vertices[get_template(rig).skin_mask, 1].max()
        assert abs(top - h) < 1e-4
        # the rig's weight<->scale mapping variant: scale(w') * s == scale(w_fit)
        m = bake_identity(rig, w, v, h, method="mapping")
        assert abs(scale_of(m.head_size) * m.scale - scale_of(0.5)) < 1e-6


def test_helmet_off_carries_skin_tone(rig, tmp_path):
    w, v, tex = _inputs(rig)
    res = _export(rig, "nohelmet", w, v, 1.8, 64.0, tex, tmp_path, helmet=False, skin_tone=(60, 110, 180))
    g, blob = _load(res.files["glb"])
    assert _mesh(g, "Helmet") is None and "helmet" not in [m.name for m in g.materials]
    import cv2

    img = next(i for i in g.images if i.name == "face")
    bv = g.bufferViews[img.bufferView]
    im = cv2.imdecode(np.frombuffer(blob[bv.byteOffset:bv.byteOffset + bv.byteLength], np.uint8), 1)
    keep = get_template(rig).bare_head_keep
    outside = keep < 0.01
    assert outside.mean() > 0.05
    assert np.abs(np.median(im[outside], axis=0) - (60, 110, 180)).max() < 6
    # eyeballs, teeth and tongue keep their texels (they lie outside the face mask in the layout)
    for part in ("eye_left", "teeth"):
        uv = rig.uv[rig.parts[part].vertices].mean(0) * 1024
        x, y = int(uv[0]), int(uv[1])
        assert keep[y, x] == 1.0
        assert np.abs(im[y - 2:y + 3, x - 2:x + 3].astype(int) - tex[y - 2:y + 3, x - 2:x + 3]).mean() < 12
    side = json.loads(Path(res.files["json"]).read_text())
    assert side["helmet"] is False
    # the VRM first-person annotations no longer mention a helmet node (the bare head's eyebrows,
    # eyelashes and hair of the real rig are annotated instead)
    vg, _ = _load(res.files["vrm"])
    ann = vg.extensions["VRMC_vrm"]["firstPerson"]["meshAnnotations"]
    names = {vg.nodes[a["node"]].name for a in ann}
    assert {"Body", "HeadMesh"} <= names and names - {"Body", "HeadMesh"} <= {"Hair", "Eyebrows", "Eyelashes"}


def test_the_collar_runs_below_the_head(rig, tmp_path):
    """The suit's collar lies below the head part, on the body's triangles alone: the neck's body
    triangles between the ring and the head's lowest vertex are skin (the subject's tone), the ring
    below them orange, the suit below that white. The head's triangles reach below the rig's
    collar at the jaw's corners, and their skin drew tan saw-teeth over the white suit there."""
    import cv2

    from avatarbooth.rig.textures import COLLAR, SUIT

    tone = (60, 110, 180)
    w, v, tex = _inputs(rig)
    res = _export(rig, "collar", w, v, 1.8, 64.0, tex, tmp_path, helmet=False, skin_tone=tone)
    g, blob = _load(res.files["glb"])
    img = next(i for i in g.images if i.name == "body")
    bv = g.bufferViews[img.bufferView]
    im = cv2.imdecode(np.frombuffer(blob[bv.byteOffset:bv.byteOffset + bv.byteLength], np.uint8), 1).astype(int)
    from avatarbooth.rig.raster import rasterize_attribute

    mid = np.asarray(rig.neutral, np.float64) + 0.5 * np.asarray(rig.face_deltas, np.float64).sum(0)
    head_low = mid[rig.parts["head"].vertices, 1].min()
    body = rig.parts["body"]
    tris = np.asarray(body.triangles) - body.vertices.start
    vb = mid[body.vertices]
    near = (np.abs(vb[tris, 0]).max(1) < 0.12) & (np.abs(vb[tris, 1] - head_low).max(1) < 0.05)
    px = np.asarray(rig.uv, np.float64)[body.vertices] * im.shape[0] - 0.5
    yy, cov = rasterize_attribute(px, tris[near], vb[:, 1].astype(np.float32), im.shape[0])
    skin = cov & (yy > head_low + 0.001) & (yy < head_low + 0.006)     # beside the head's lowest vertices
    ring = cov & (yy > head_low - 0.0055) & (yy < head_low - 0.0035)
    suit = cov & (yy > head_low - 0.03) & (yy < head_low - 0.012)
    assert skin.sum() > 200 and ring.sum() > 100 and suit.sum() > 500
    assert np.abs(np.median(im[skin], axis=0) - tone).max() < 12
    assert np.abs(np.median(im[ring], axis=0) - COLLAR).max() < 12
    assert np.abs(np.median(im[suit], axis=0) - SUIT).max() < 12


def test_vrm_extension(exported):
    rig, out, res, *_ = exported
    g, _ = _load(res.files["vrm"])
    assert "VRMC_vrm" in g.extensionsUsed
    vrm = g.extensions["VRMC_vrm"]
    assert vrm["specVersion"] == "1.0"
    bones = {b: g.nodes[x["node"]].name for b, x in vrm["humanoid"]["humanBones"].items()}
    assert bones["hips"] == "Hips" and bones["neck"] == "Neck" and bones["head"] == "Head"
    assert bones["spine"] == "LowerBack" and bones["chest"] == "Spine" and bones["upperChest"] == "Spine1"
    assert bones["leftUpperArm"] == "LeftArm" and bones["rightLowerLeg"] == "RightLeg"
    assert "Neck1" not in bones.values()
    head_node = next(i for i, n in enumerate(g.nodes) if n.name == "HeadMesh" and n.mesh is not None)
    names = g.meshes[g.nodes[head_node].mesh].extras["targetNames"]
    pre = vrm["expressions"]["preset"]

    def bound(expr):
        return sorted(names[b["index"]] for b in pre[expr]["morphTargetBinds"] if b["node"] == head_node)

    assert bound("aa") == ["viseme_aa"] and bound("ih") == ["viseme_I"] and bound("ou") == ["viseme_U"]
    assert bound("ee") == ["viseme_E"] and bound("oh") == ["viseme_O"]
    assert bound("blink") == ["eyeBlinkLeft", "eyeBlinkRight"] and bound("blinkLeft") == ["eyeBlinkLeft"]
    assert bound("lookUp") == ["eyeLookUpLeft", "eyeLookUpRight"]
    assert bound("lookLeft") == ["eyeLookInRight", "eyeLookOutLeft"]
    assert bound("lookRight") == ["eyeLookInLeft", "eyeLookOutRight"]
    assert vrm["lookAt"]["type"] == "expression"
    off = vrm["lookAt"]["offsetFromHeadBone"]
    assert 0.02 < off[1] < 0.2 and off[2] > 0.02  # eyes above and in front of the head joint
    fp = {g.nodes[a["node"]].name: a["type"] for a in vrm["firstPerson"]["meshAnnotations"]}
    assert fp == {"Body": "auto", "HeadMesh": "thirdPersonOnly", "Helmet": "thirdPersonOnly"}
    # the head mesh holds the face skin, both eyes, teeth and tongue: hidden from the wearer
    head_mats = {g.materials[p.material].name for p in g.meshes[g.nodes[head_node].mesh].primitives}
    assert head_mats == {"face", "eye"}
    # no node name is both a mesh's and a bone's; CMU finger names
    mesh_names = {n.name for n in g.nodes if n.mesh is not None}
    bone_names = {n.name for n in g.nodes if n.mesh is None}
    assert not mesh_names & bone_names
    assert {"LeftHandIndex1", "RightHandIndex1"} <= bone_names
    assert not any("HandFinger" in n for n in bone_names)
    assert bones["leftIndexProximal"] == "LeftHandIndex1" and bones["rightIndexProximal"] == "RightHandIndex1"
    # MToon in the .vrm, PBR only in the .glb
    assert "VRMC_materials_mtoon" in g.extensionsUsed
    for m in g.materials:
        mt = m.extensions["VRMC_materials_mtoon"]
        assert mt["specVersion"] == "1.0" and len(mt["shadeColorFactor"]) == 3
    # the skin's shade: one for the face and the body (else the materials part at the neck), and
    # faint, as the face texture already holds the photo's own shading of its features
    shades = {m.name: m.extensions["VRMC_materials_mtoon"]["shadeColorFactor"] for m in g.materials}
    assert shades["face"] == shades["body"], shades
    assert min(shades["face"]) >= 0.85, shades["face"]
    gg, _ = _load(res.files["glb"])
    assert not any(m.extensions for m in gg.materials) and "VRMC_materials_mtoon" not in (gg.extensionsUsed or [])
    # the thumbnail: a face image only the .vrm carries, the same bytes as face.jpg
    vg_doc, vbin = G.read_glb(Path(res.files["vrm"]).read_bytes())
    ti = vrm["meta"]["thumbnailImage"]
    im = vg_doc["images"][ti]
    bv = vg_doc["bufferViews"][im["bufferView"]]
    thumb = vbin[bv["byteOffset"]:bv["byteOffset"] + bv["byteLength"]]
    assert im["mimeType"] == "image/jpeg" and thumb == Path(res.files["face"]).read_bytes()
    assert len(gg.images) == len(g.images) - 1
    meta = vrm["meta"]
    assert meta["licenseUrl"] == "https://vrm.dev/licenses/1.0/"
    assert meta["avatarPermission"] == "onlyAuthor" and meta["allowRedistribution"] is False
    assert meta["commercialUsage"] == "personalNonProfit" and meta["modification"] == "prohibited"
    assert vrm["expressions"]["custom"]["viseme_PP"]["morphTargetBinds"]


def test_own_checks_pass_and_catch_breakage(exported):
    rig, out, res, *_ = exported
    from avatarbooth.gltf.validate import avatar_checks

    for k in ("glb", "vrm"):
        checks = avatar_checks(Path(res.files[k]).read_bytes(), expect_vrm=k == "vrm")
        assert all(c["ok"] for c in checks if c["severity"] == "error"), [c for c in checks if not c["ok"]]
        if k == "vrm":
            # the rig's gaze units move the eyes the way their ARKit names say
            assert {c["check"]: c["ok"] for c in checks}["vrm_gaze_directions"] is True
    # a file whose targetNames were dropped, and one without extras, fail our checks
    from avatarbooth.gltf import glb as G

    doc, binary = G.read_glb(Path(res.files["glb"]).read_bytes())
    for m in doc["meshes"]:
        m.pop("extras", None)
    doc["asset"].pop("extras")
    bad = {c["check"]: c["ok"] for c in avatar_checks(G.pack_glb(doc, binary))}
    assert bad["morph_target_names"] is False and bad["extras_avatarbooth"] is False
    assert avatar_checks(b"not a glb")[0]["ok"] is False


@pytest.mark.parametrize("case", ["texture_size", "weights_names", "weights_nan", "height"])
def test_bad_input_names_the_capture(case, tmp_path, rig):
    w, v, tex = _inputs(rig)
    kw = dict(face_weights=w, body_weights=v, height_m=1.7, face_texture=tex)
    if case == "texture_size":
        kw["face_texture"] = tex[:512, :512]
    elif case == "weights_names":
        kw["face_weights"] = {"no_such_shape": 0.5}
    elif case == "weights_nan":
        kw["body_weights"] = np.array([0.1, np.nan, 0.2, 0.3])
    else:
        kw["height_m"] = 4.0
    with pytest.raises(ExportError, match="capture bad-7"):
        export_avatar(rig, "bad-7", ipd_mm=63.0, out_dir=tmp_path, **kw)
    assert not (tmp_path / "bad-7").exists() or not any((tmp_path / "bad-7").iterdir())


@pytest.mark.parametrize("argv, says", [
    (["--face-weights", "{not json"], "--face-weights"),
    (["--body-weights", "[0.1, 0.2]"], "body weights have 2 values"),
    (["--face-texture", "/no/such/texture.png"], "cannot read face texture"),
])
def test_export_command_bad_input_is_one_clear_line(argv, says, tmp_path, capsys):
    from avatarbooth.cli import main

    assert main(["stage", "export", "--out", str(tmp_path)] + argv) == 1
    err = capsys.readouterr().err
    assert says in err and "Traceback" not in err
    assert not (tmp_path / "demo").exists()


def test_out_dir_may_be_the_capture_folder(tmp_path, rig):
    w, v, tex = _inputs(rig)
    files = _export(rig, "c9", w, v, 1.7, 63.0, tex, tmp_path / "c9").files
    assert Path(files["glb"]) == tmp_path / "c9" / "avatar.glb"
    assert json.loads((tmp_path / "index.json").read_text())["avatars"][0]["capture_id"] == "c9"


def _index_worker(args):
    root, i = args
    cap = Path(root) / f"cap{i:02d}"
    cap.mkdir()
    (cap / "avatar.glb").write_bytes(b"x")
    (cap / "avatar.vrm").write_bytes(b"x")
    (cap / "avatar.json").write_text(json.dumps({"capture_id": cap.name, "exported_at": f"t{i:02d}"}))
    for _ in range(5):   # half the workers refresh their own entry, half rebuild the whole index
        update_index(root, cap.name if i % 2 else None)
    return i


def test_index_safe_under_concurrent_exporters(tmp_path):
    with mp.get_context("fork").Pool(4) as pool:
        assert sorted(pool.map(_index_worker, [(str(tmp_path), i) for i in range(12)], chunksize=1)) == list(range(12))
    idx = json.loads((tmp_path / "index.json").read_text())
    assert [a["capture_id"] for a in idx["avatars"]] == [f"cap{i:02d}" for i in range(12)]
    assert not [p for p in tmp_path.iterdir() if ".tmp" in p.name]
    # a forgotten capture drops out of the index on the next (incremental) update
    import shutil

    shutil.rmtree(tmp_path / "cap03")
    idx = update_index(tmp_path, "cap05")
    assert [a["capture_id"] for a in idx["avatars"]] == [f"cap{i:02d}" for i in range(12) if i != 3]


def test_glb_container_is_well_formed(exported):
    rig, out, res, *_ = exported
    data = Path(res.files["glb"]).read_bytes()
    magic, version, length = struct.unpack_from("<III", data)
    assert (magic, version, length) == (0x46546C67, 2, len(data))
    jlen, jtype = struct.unpack_from("<II", data, 12)
    assert jtype == 0x4E4F534A and jlen % 4 == 0
    blen, btype = struct.unpack_from("<II", data, 20 + jlen)
    assert btype == 0x004E4942 and 28 + jlen + blen == len(data)


def test_every_file_exported_here_passes_khronos():
    from avatarbooth.gltf.validate import khronos_available, validate_files

    ok, why = khronos_available()
    assert ok, why
    assert len(EXPORTED) >= 6
    for r in validate_files(EXPORTED):
        assert r["khronos"]["errors"] == 0 and r["khronos"]["warnings"] == 0, r["khronos"]["messages"][:5]
        assert r["ok"], [c for c in r["checks"] if not c["ok"]]


def test_morph_normals_are_unit_after_the_morph(exported):
    rig, out, res, *_ = exported
    g, blob = _load(res.files["glb"])
    head = _mesh(g, "HeadMesh")
    t = head.extras["targetNames"].index("viseme_aa")
    prim = head.primitives[0]
    n = _acc(g, blob, prim.attributes.NORMAL)
    dn = _acc(g, blob, prim.targets[t]["NORMAL"])
    dp = _acc(g, blob, prim.targets[t]["POSITION"])
    moved = np.abs(dp).max(1) > 0           # the sparse set of this target
    assert moved.sum() > 10 and np.abs(dn[moved]).max() > 1e-3
    # the static deltas were made on a mid identity: close to unit on this one (shaders renormalise)
    dev = np.abs(np.linalg.norm(n + dn, axis=1)[moved] - 1)
    assert np.percentile(dev, 95) < 0.05 and dev.max() < 0.3
    assert np.abs(dn[~moved]).max() == 0


def test_the_index_lists_one_avatar_per_line(tmp_path):
    """index.json is one JSON document with one avatar per line (readable, diffable, and written by
    json's C encoder: an indent made the index update the export's slowest step with many avatars)."""
    from avatarbooth.nodes.exporter.index import index_json

    idx = {"version": 1, "updated_at": "2026-12-22T10:00:00Z",
           "avatars": [{"capture_id": f"c{i}", "subject": "Zoë Ó", "glb": f"c{i}/avatar.glb"} for i in range(3)]}
    text = index_json(idx).decode("ascii")
    assert json.loads(text) == idx
    lines = text.splitlines()
    assert [json.loads(ln.rstrip(","))["capture_id"] for ln in lines[2:5]] == ["c0", "c1", "c2"]
    assert json.loads(index_json(dict(idx, avatars=[]))) == dict(idx, avatars=[])
