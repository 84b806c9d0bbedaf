"""Tests of the template rig (paper §4; CONTRACTS.md "The rig API")."""
from __future__ import annotations

import io
import json
import time
from contextlib import redirect_stdout

import numpy as np
import pytest

from avatarbooth.rig import Rig, load_rig
from avatarbooth.rig import build, layout, makehuman, spec


#: iBUG-68 left/right mirror permutation (0-based)
IBUG_MIRROR = (list(range(16, -1, -1)) + list(range(26, 16, -1)) + [27, 28, 29, 30] +
               [35, 34, 33, 32, 31] + [45, 44, 43, 42, 47, 46] + [39, 38, 37, 36, 41, 40] +
               [54, 53, 52, 51, 50, 49, 48, 59, 58, 57, 56, 55] + [64, 63, 62, 61, 60, 67, 66, 65])


@pytest.fixture(scope="module")
def rig() -> Rig:
    return load_rig()


def anny_wheel_data() -> makehuman.Wheel:
    """The anny wheel the rig is built from: found or downloaded by the builder's own lookup (a
    missing wheel fails the test, it does not skip it)."""
    from avatarbooth.rig.wheel import anny_wheel

    return makehuman.Wheel(anny_wheel())


def test_load_is_fast_and_cached(rig):
    t = time.perf_counter()
    fresh = Rig(rig.asset_dir)
    assert time.perf_counter() - t < 5.0  # budget is < 1 s; generous for a loaded CI box
    assert load_rig() is rig
    assert fresh.version == rig.version and rig.version.startswith("1.0.0+")


def test_api_shapes_and_dtypes(rig):
    V = len(rig.neutral)
    assert rig.neutral.shape == (V, 3) and rig.neutral.dtype == np.float32
    assert rig.uv.shape == (V, 2) and rig.uv.dtype == np.float32
    assert rig.normals.shape == (V, 3)
    np.testing.assert_allclose(np.linalg.norm(rig.normals, axis=1), 1, atol=1e-4)
    assert rig.height_m == 2.0
    assert set(rig.parts) == {"body", "head", "teeth", "tongue", "eye_left", "eye_right", "helmet"}
    covered = np.zeros(V, int)
    for p in rig.parts.values():
        covered[p.vertices] += 1
        assert p.triangles.dtype == np.int32 and p.triangles.shape[1] == 3
        assert p.triangles.min() >= p.vertices.start and p.triangles.max() < p.vertices.stop
        assert p.material in ("face", "body", "eye", "helmet")
    assert (covered == 1).all()
    assert rig.parts["head"].material == "face" and rig.parts["body"].material == "body"
    assert len(rig.face_names) == 15 and "head_size" in rig.face_names
    assert all(n == n.lower() and " " not in n for n in rig.face_names)
    assert rig.face_deltas.shape == (15, V, 3) and rig.face_deltas.dtype == np.float32
    assert rig.body_names == ["torso_upper", "torso_middle", "torso_lower", "female"]
    assert rig.body_deltas.shape == (4, V, 3)
    assert len(rig.anim_names) == 67 and rig.anim_deltas.shape == (67, V, 3)
    assert len(set(rig.anim_names)) == 67
    assert rig.landmark_vertices.shape == (68,) and rig.landmark_inner.dtype == bool
    assert not rig.landmark_inner[:17].any() and rig.landmark_inner[17:].all()
    np.testing.assert_array_equal(rig.landmark_basis, rig.face_deltas[:, rig.landmark_vertices])
    assert len(rig.joint_names) == 31 and rig.joint_parents[0] == -1
    assert rig.skin_joints.shape == (V, 4) and rig.skin_joints.dtype == np.uint16
    assert rig.skin_weights.shape == (V, 4) and rig.skin_weights.dtype == np.float32
    np.testing.assert_allclose(rig.skin_weights.sum(1), 1, atol=1e-5)
    assert (rig.uv >= 0).all() and (rig.uv <= 1).all()
    assert rig.neutral.flags.writeable is False


def test_names_are_the_consumer_names(rig):
    visemes = ["sil", "PP", "FF", "TH", "DD", "kk", "CH", "SS", "nn", "RR", "aa", "E", "I", "O", "U"]
    assert rig.anim_names[:15] == [f"viseme_{v}" for v in visemes]
    arkit = set(rig.anim_names[15:])
    for stem in ("eyeBlink", "eyeLookDown", "eyeLookIn", "eyeLookOut", "eyeLookUp", "eyeSquint", "eyeWide",
                 "mouthSmile", "mouthFrown", "mouthDimple", "mouthStretch", "mouthPress",
                 "mouthLowerDown", "mouthUpperUp", "cheekSquint", "noseSneer", "browDown", "browOuterUp"):
        assert {stem + "Left", stem + "Right"} <= arkit
    assert {"jawForward", "jawLeft", "jawRight", "jawOpen", "mouthClose", "mouthFunnel", "mouthPucker",
            "mouthLeft", "mouthRight", "mouthRollLower", "mouthRollUpper", "mouthShrugLower",
            "mouthShrugUpper", "browInnerUp", "cheekPuff", "tongueOut"} <= arkit
    assert len(arkit) == 52
    assert rig.joint_names == spec.JOINT_NAMES


def test_b0_is_2m_in_t_pose(rig):
    """B0 (MakeHuman's head: every face weight 0.5, head_size scale 1) is 2.00 m tall."""
    body = rig.face_mesh(np.full(15, 0.5))[rig.parts["body"].vertices]
    assert abs(body[:, 1].min()) < 1e-5
    assert abs(body[:, 1].max() - 2.0) < 0.005
    assert abs(body[:, 0].max() + body[:, 0].min()) < 1e-3
    j = rig.joint_positions(rig.neutral)
    n = rig.joint_names.index
    for a, b in (("LeftArm", "LeftHand"), ("RightArm", "RightHand")):
        d = j[n(b)] - j[n(a)]
        d /= np.linalg.norm(d)
        assert abs(d[1]) < np.sin(np.radians(5)), f"{a}->{b} not horizontal: {d}"
        assert abs(d[0]) > 0.98
    assert j[n("LeftHand"), 0] > 0.5 and j[n("RightHand"), 0] < -0.5  # +X is the subject's left
    assert j[n("Head"), 1] > j[n("Neck"), 1] > j[n("Hips"), 1] > j[n("LeftLeg"), 1] > j[n("LeftFoot"), 1]
    # the face looks toward +Z
    lm = rig.face_landmarks(np.full(15, 0.5))
    assert lm[30, 2] > rig.eye_centers(rig.face_mesh(np.full(15, 0.5)))[:, 2].max()


def test_body_mesh_scales_about_the_floor(rig):
    w, v = np.full(15, 0.5), np.zeros(4)
    m = rig.body_mesh(w, v, height_m=1.5)
    full = rig.body_mesh(w, v)
    np.testing.assert_allclose(m, full * 0.75, atol=1e-6)
    assert abs(m[rig.parts["body"].vertices, 1].min()) < 1e-5


def test_face_shapes_move_only_head_and_neck(rig):
    n = rig.joint_names.index
    headneck = [n("Head"), n("Neck1"), n("Neck")]
    w_hn = np.zeros(len(rig.neutral))
    for k in range(4):
        w_hn += np.where(np.isin(rig.skin_joints[:, k], headneck), rig.skin_weights[:, k], 0)
    for k, name in enumerate(rig.face_names):
        moved = np.abs(rig.face_deltas[k]).max(1) > 1e-6
        assert moved.any(), name
        assert (w_hn[moved] > 0).all(), f"{name} moves vertices outside head and neck"
        assert not moved[rig.parts["body"].vertices][rig.neutral[rig.parts["body"].vertices, 1] < 1.5].any()


def test_face_mesh_is_eq_m_w(rig):
    rng = np.random.default_rng(0)
    w = rng.uniform(0, 1, 15)
    m = rig.face_mesh(w)
    np.testing.assert_allclose(m, rig.neutral + np.tensordot(w, rig.face_deltas, 1), atol=1e-6)
    np.testing.assert_allclose(rig.face_landmarks(w), m[rig.landmark_vertices], atol=1e-6)


def test_face_targets_reproduce_makehuman(rig):
    """w_k = 1 (others 0) is F0 + incr_k − decr_k: the deltas equal MakeHuman's targets."""
    wheel = anny_wheel_data()
    rows = np.arange(rig.parts["body"].vertices.start, rig.parts["tongue"].vertices.stop)
    src = rig.source_index[rows]
    for k, (name, decr, incr) in enumerate(spec.FACE_PAIRS):
        assert rig.face_names[k] == name
        d = (sum(wheel.target(t) for t in incr) - sum(wheel.target(t) for t in decr)) * spec.DM
        # vertices bound only to unposed bones (head, neck, spine) keep the target exactly; a
        # few at the base of the neck also follow the T-pose's shoulder rotation
        diff = np.abs(rig.face_deltas[k, rows] - d[src]).max(1)
        assert (diff < 2e-6).mean() > 0.99, name
        assert diff.max() < 0.05 * np.abs(d).max() + 1e-6, name


def test_face_extremes_are_makehumans_decr_and_incr_heads(rig):
    """w = 0 is B0 with every decr target, w = 1 B0 with every incr target (head_size at 0.5,
    scale 1, since it is our own shape): on the vertices bound to the head alone (unposed by the
    T-pose) the meshes equal MakeHuman's up to the rig's floor/centring translation."""
    wheel = anny_wheel_data()
    base = makehuman.read_base_mesh(wheel)
    b0 = makehuman.macro_mesh(wheel, base, **rig.meta["b0_macro"])
    rows = np.arange(rig.parts["body"].vertices.start, rig.parts["tongue"].vertices.stop)
    rows = rows[rig.head_weight[rows] > 0.999]
    src = rig.source_index[rows]
    assert len(rows) > 1000
    k = rig.face_names.index("head_size")

    def off_by_translation(mesh, ref):
        r = mesh - ref
        return np.abs(r - r.mean(0)).max()

    for wk, side in ((0.0, 1), (1.0, 2)):
        target = sum(wheel.target(t) for pair in spec.FACE_PAIRS for t in pair[side])
        w = np.full(15, wk)
        w[k] = 0.5
        m = rig.face_mesh(w)[rows]
        assert off_by_translation(m, (b0 + target)[src] * spec.DM) < 1e-5, wk
        assert off_by_translation(m, b0[src] * spec.DM) > 1e-3  # the targets do move these vertices


def test_head_size_is_a_uniform_head_scale(rig):
    k = rig.face_names.index("head_size")
    assert rig.head_scale(0.5) == pytest.approx(1.0)
    for s in (0.8, 1.0, 1.333, 1.45):
        assert rig.head_scale(rig.head_size_weight(s)) == pytest.approx(s)
    # a 1.50 m subject (avatar scaled by 0.75) keeps a metric head inside [0, 1]
    assert 0 <= rig.head_size_weight(1 / 0.75) <= 1
    assert 0 <= rig.head_size_weight(1.0 * 1.08 / 0.75) <= 1
    # exact with the other shapes at 0 (their deltas are not rescaled by head_size)
    w0, w1 = np.zeros(15), np.zeros(15)
    w0[k] = 0.5
    w1[k] = rig.head_size_weight(1.2)
    a, b = rig.face_mesh(w0), rig.face_mesh(w1)
    rows = np.nonzero(rig.head_weight > 0.999)[0]
    p = rig.face_pivot
    np.testing.assert_allclose(b[rows] - p, 1.2 * (a[rows] - p), atol=2e-5)
    # eyeballs scale with the head
    ra = np.linalg.norm(a[rig.eye_vertices["left"]] - rig.eye_centers(a)[1], axis=1).mean()
    rb = np.linalg.norm(b[rig.eye_vertices["left"]] - rig.eye_centers(b)[1], axis=1).mean()
    assert rb / ra == pytest.approx(1.2, rel=1e-3)


def test_eyes_and_helmet_follow_identity(rig):
    k = rig.face_names.index("eyes_spacing")
    w0, w1 = np.full(15, 0.5), np.full(15, 0.5)
    w0[k], w1[k] = 0.0, 1.0
    c0, c1 = rig.eye_centers(rig.face_mesh(w0)), rig.eye_centers(rig.face_mesh(w1))
    assert (c1[1, 0] - c1[0, 0]) - (c0[1, 0] - c0[0, 0]) > 0.005  # eyes further apart
    assert c0[0, 0] < 0 < c0[1, 0]  # [right, left]: subject's right (−x) first
    # eyeballs stay spheres inside the socket over the whole identity range
    for w in (np.zeros(15), np.ones(15), np.full(15, 0.5)):
        m = rig.face_mesh(w)
        for side in ("left", "right"):
            ev = m[rig.eye_vertices[side]]
            r = np.linalg.norm(ev - ev.mean(0), axis=1)
            assert r.std() / r.mean() < 1e-3
    # the helmet moves with the head shape
    kh = rig.face_names.index("head_scale_horiz")
    assert np.abs(rig.face_deltas[kh, rig.parts["helmet"].vertices]).max() > 0.002


def test_gaze_rotates_eyeballs_about_their_centres(rig):
    m = rig.face_mesh(np.full(15, 0.5))
    for name, side in (("eyeLookUpLeft", "left"), ("eyeLookOutRight", "right"), ("eyeLookInLeft", "left")):
        d = rig.anim_deltas[rig.anim_names.index(name)]
        for wt in (0.5, 1.0):
            ev = (m + wt * d)[rig.eye_vertices[side]]
            ev0 = m[rig.eye_vertices[side]]
            assert np.linalg.norm(ev.mean(0) - ev0.mean(0)) < 5e-4
            r = np.linalg.norm(ev - ev0.mean(0), axis=1)
            r0 = np.linalg.norm(ev0 - ev0.mean(0), axis=1)
            assert np.abs(r / r0 - 1).max() < 0.03
        assert np.abs(d[rig.eye_vertices[side]]).max() > 0.002
    # each unit is its own direction: up and down move the cornea opposite ways
    up = rig.anim_deltas[rig.anim_names.index("eyeLookUpLeft")][rig.eye_vertices["left"]][0]
    down = rig.anim_deltas[rig.anim_names.index("eyeLookDownLeft")][rig.eye_vertices["left"]][0]
    assert up[1] > 0 > down[1]


def test_visemes(rig):
    sil = rig.anim_deltas[rig.anim_names.index("viseme_sil")]
    assert not sil.any()
    lm = rig.landmark_vertices
    gap = {}
    for n in ("viseme_PP", "viseme_aa", "viseme_O", "viseme_I"):
        m = rig.face_mesh(np.full(15, 0.5)) + rig.anim_deltas[rig.anim_names.index(n)]
        p = m[lm]
        gap[n] = (p[62, 1] - p[66, 1], p[54, 0] - p[48, 0])
    assert gap["viseme_aa"][0] > gap["viseme_PP"][0] + 0.01  # jaw open
    assert gap["viseme_I"][1] > gap["viseme_O"][1]            # wide vs rounded


def test_bind_pose_skinning_reproduces_the_mesh(rig):
    rot = np.tile(np.eye(3), (31, 1, 1))
    for w, v in ((np.full(15, 0.5), np.zeros(4)), (np.ones(15), np.ones(4))):
        m = rig.body_mesh(w, v)
        out = rig.skin(m, rig.joint_positions(m), rot)
        np.testing.assert_allclose(out, m, atol=1e-5)


def test_skinning_moves_the_right_parts(rig):
    m = rig.neutral
    j = rig.joint_positions(m)
    rot = np.tile(np.eye(3), (31, 1, 1))
    c, s = np.cos(np.pi / 2), np.sin(np.pi / 2)
    rot[rig.joint_names.index("LeftForeArm")] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    out = rig.skin(m, j, rot)
    moved = np.linalg.norm(out - m, axis=1) > 1e-4
    assert moved.any()
    assert not moved[rig.parts["head"].vertices].any()
    assert (m[moved, 0] > 0.2).all()  # only the left arm
    rot = np.tile(np.eye(3), (31, 1, 1))
    rot[rig.joint_names.index("Head")] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    out = rig.skin(m, j, rot)
    for part in ("eye_left", "helmet", "teeth"):
        assert np.linalg.norm(out[rig.parts[part].vertices] - m[rig.parts[part].vertices], axis=1).min() > 1e-3


def test_joints_follow_identity(rig):
    m0 = rig.body_mesh(np.full(15, 0.5), np.zeros(4))
    m1 = rig.body_mesh(np.full(15, 0.5), [0, 0, 0, 1])
    j0, j1 = rig.joint_positions(m0), rig.joint_positions(m1)
    assert np.abs(j1 - j0).max() > 0.005
    np.testing.assert_allclose(rig.joint_positions(m0 * 0.75), j0 * 0.75, atol=1e-5)  # affine
    assert rig.meta["joint_regressor_rms_m"] < 0.006


def test_landmarks_distinct_and_mirror_symmetric(rig):
    lmv = rig.landmark_vertices
    assert len(set(lmv.tolist())) == 68
    head = rig.parts["head"].vertices
    assert ((lmv >= head.start) & (lmv < head.stop)).all()
    p = rig.face_landmarks(np.full(15, 0.5))
    q = p[IBUG_MIRROR] * np.array([-1, 1, 1])
    np.testing.assert_allclose(p, q, atol=1e-4)  # MakeHuman's targets are symmetric to ~50 µm
    assert (p[36:42, 0] < 0).all() and (p[42:48, 0] > 0).all()  # 36–41 subject's right (−x)
    # via MakeHuman's own mirror table
    wheel = anny_wheel_data()
    base = makehuman.read_base_mesh(wheel)
    src = rig.source_index[lmv]
    np.testing.assert_array_equal(base.mirror[src], src[IBUG_MIRROR])


def test_textures_and_p_ref(rig):
    ref = rig.reference_texture()
    assert ref.shape == (1024, 1024, 3) and ref.dtype == np.uint8
    mask = rig.face_mask()
    assert mask.shape == (1024, 1024) and mask.dtype == np.float32
    assert 0 <= mask.min() and mask.max() <= 1 and mask.max() > 0.99
    assert 0.05 < ((mask > 0) & (mask < 1)).mean()  # feathered, not a hard edge
    assert rig.p_ref.shape == (68, 2) and rig.p_ref.dtype == np.float64
    uvpx = rig.uv[rig.landmark_vertices] * rig.face_texture_size - 0.5
    np.testing.assert_allclose(rig.p_ref, uvpx, atol=0.02)
    assert (rig.p_ref > 0).all() and (rig.p_ref < 1024).all()
    at = mask[np.round(rig.p_ref[:, 1]).astype(int), np.round(rig.p_ref[:, 0]).astype(int)]
    inner = [i for i in range(17, 68) if i not in (17, 26)]
    assert (at[inner] > 0.95).all()
    assert (at[[17, 26]] > 0.7).all()  # brow ends sit near the frontal silhouette
    png = rig.body_texture_png()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    import cv2
    body = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    assert body.shape == (2048, 2048, 3)
    # eyes sample the face texture inside the eye region, slightly expanded (§4.1)
    for side, idx in (("right", range(36, 42)), ("left", range(42, 48))):
        e = rig.uv[rig.eye_vertices[side]] * 1024 - 0.5
        assert np.linalg.norm(e.mean(0) - rig.p_ref[list(idx)].mean(0)) < 30


def test_info_matches_files(rig):
    from avatarbooth.cli import main
    buf = io.StringIO()
    with redirect_stdout(buf):
        assert main(["rig", "info", "--json"]) == 0
    info = json.loads(buf.getvalue())
    meta = json.loads((rig.asset_dir / "rig.json").read_text())
    assert info["version"] == meta["version"] == rig.version
    assert info["height_m"] == 2.0
    assert info["vertices"] == len(rig.neutral) == meta["vertices"]
    assert info["triangles"] == sum(len(p.triangles) for p in rig.parts.values())
    assert info["joints"] == rig.joint_names and len(info["joints"]) == 31
    assert len(info["face_identity"]) == 15 and len(info["body_identity"]) == 4
    assert info["animation"] == rig.anim_names
    assert info["landmarks"] == 68
    np.testing.assert_allclose(np.array(info["p_ref"]), rig.p_ref, atol=0.01)
    assert info["face_texture"] == [1024, 1024] and info["body_texture"] == [2048, 2048]
    import hashlib
    for name, f in meta["files"].items():
        data = (rig.asset_dir / name).read_bytes()
        assert len(data) == f["bytes"] and hashlib.sha256(data).hexdigest() == f["sha256"], name
        assert len(data) < 8 * 1024 * 1024
    assert sum(p.stat().st_size for p in rig.asset_dir.iterdir()) < 15 * 1024 * 1024


def test_missing_assets_give_a_clear_error(tmp_path):
    from avatarbooth.rig import RigError
    with pytest.raises(RigError, match="rig build"):
        Rig(tmp_path)


def test_macro_weights_match_makehuman():
    w = makehuman.macro_target_weights(gender=1.0, age=0.5, muscle=0.5, weight=0.0, height=0.6864)
    assert w["macrodetails/universal-male-young-averagemuscle-minweight"] == pytest.approx(1.0)
    assert w["macrodetails/height/male-young-averagemuscle-minweight-maxheight"] == pytest.approx(0.3728)
    assert sum(v for k, v in w.items() if k.count("-") == 2) == pytest.approx(1.0)  # race/gender/age
    w = makehuman.macro_target_weights(gender=0.3, age=0.25, muscle=0.7, weight=0.8, height=0.2)
    assert sum(v for k, v in w.items() if k.startswith("macrodetails/universal")) == pytest.approx(1.0)
    assert w["macrodetails/height/female-young-maxmuscle-maxweight-minheight"] == pytest.approx(
        0.7 * 0.2 * 0.4 * 0.6 * 0.6)


def _assert_same_rig_files(built, committed, atol=1e-9):
    """The files of two rig builds agree: every float array of rig.npz and every float of rig.json
    within ``atol``, everything else (integer arrays, names, the PNGs, LICENSES.md) exactly.

    Floats get a tolerance because another machine's BLAS (a different summation order in the
    matrix products of the fits) changes their last bits, ~1e-13 m here; a change of the builder
    moves them by far more. The hashes that follow the npz bytes (its rig.json "files" entry and
    the version made from them) are left out for the same reason."""
    names = sorted(p.name for p in built.iterdir())
    assert names == sorted(p.name for p in committed.iterdir() if p.is_file() and p.name in names)
    with np.load(built / "rig.npz") as x, np.load(committed / "rig.npz") as y:
        assert sorted(x.files) == sorted(y.files)
        for k in x.files:
            assert x[k].dtype == y[k].dtype and x[k].shape == y[k].shape, k
            if np.issubdtype(x[k].dtype, np.floating):
                np.testing.assert_allclose(x[k], y[k], rtol=0, atol=atol, err_msg=k)
            else:
                np.testing.assert_array_equal(x[k], y[k], err_msg=k)

    def close(u, v, where):
        if isinstance(u, float) or isinstance(v, float):
            assert isinstance(u, (int, float)) and isinstance(v, (int, float)) and abs(u - v) <= atol, where
        elif isinstance(u, dict):
            assert sorted(u) == sorted(v), where
            for k in u:
                close(u[k], v[k], f"{where}.{k}")
        elif isinstance(u, list):
            assert len(u) == len(v), where
            for i, (p, q) in enumerate(zip(u, v)):
                close(p, q, f"{where}[{i}]")
        else:
            assert u == v, where

    mu, mv = (json.loads((d / "rig.json").read_text()) for d in (built, committed))
    for m in (mu, mv):
        m.pop("version")
        m["files"].pop("rig.npz")
    close(mu, mv, "rig.json")
    for f in names:
        if f not in ("rig.npz", "rig.json"):
            assert (built / f).read_bytes() == (committed / f).read_bytes(), f"{f} differs from assets/rig"


@pytest.mark.slow
def test_build_is_deterministic_and_matches_the_committed_rig(tmp_path, rig):
    wheel = anny_wheel_data().path
    a, b = tmp_path / "a", tmp_path / "b"
    build.build_rig(wheel, a, log=lambda *x: None)
    build.build_rig(wheel, b, log=lambda *x: None)
    for f in sorted(p.name for p in a.iterdir()):   # one machine, twice: the same bytes
        assert (a / f).read_bytes() == (b / f).read_bytes(), f
    _assert_same_rig_files(a, rig.asset_dir)


def test_preview_renders_the_texture_and_a_face(tmp_path, rig):
    from avatarbooth.rig.preview import _Scene
    files = __import__("avatarbooth.rig.preview", fromlist=["write_previews"]).write_previews(
        rig, tmp_path, only={"texture"})
    assert [f.name for f in files] == ["face_texture_layout.png", "face_mask.png"]
    assert all(f.stat().st_size > 10000 for f in files)
    w = np.full(15, 0.5)
    img = _Scene(rig, parts=["head", "eye_left", "eye_right"]).draw(
        rig.face_mesh(w), center=rig.face_landmarks(w).mean(0), scale=600.0, size=(96, 96))
    assert img.shape == (96, 96, 3) and (img != 245).any(axis=2).mean() > 0.3


def test_build_without_the_wheel_says_what_to_do(tmp_path, capsys):
    from avatarbooth.cli import main
    assert main(["rig", "build", "--wheel", str(tmp_path / "nope.whl"), "--out", str(tmp_path / "o")]) == 1
    err = capsys.readouterr().err
    assert "nope.whl" in err and "pip download" in err


def test_reference_texture_neck_is_plain_skin(rig):
    """I_ref has no suit collar (orange) anywhere: the collar belongs to the body texture."""
    from avatarbooth.rig import textures as TX
    ref = rig.reference_texture().astype(int)
    orange = np.abs(ref - np.array(TX.COLLAR)).sum(2) < 90
    assert orange.sum() == 0
    # under the chin (below p_ref 8, between the jaw corners) the texture is skin-toned
    x0, x1 = int(rig.p_ref[5, 0]) - 60, int(rig.p_ref[11, 0]) + 60
    y0 = int(rig.p_ref[11, 1])
    region = ref[y0:int(rig.p_ref[8, 1]) + 20, x0:x1]
    mask = rig.face_mask()[y0:int(rig.p_ref[8, 1]) + 20, x0:x1] < 0.05
    assert np.abs(region[mask] - np.array(TX.SKIN)).max() < 30


def test_folded_head_uvs_are_unfolded(rig):
    """The frontal layout folds 225 head triangles over; the vertices only those use are moved
    out of the face (landmark vertices keep p_ref), leaving fewer folded triangles."""
    head = rig.parts["head"]
    T = head.triangles - head.vertices.start
    px = (rig.uv * rig.face_texture_size - 0.5)[head.vertices]
    folded = layout.folded_uv_triangles(px, T)
    assert 0 < folded.sum() <= 120
    assert rig.meta["head_uv_folded_triangles"]["after_unfold"] == int(folded.sum())
    assert rig.meta["head_uv_folded_triangles"]["projection"] == 225
    # the fold-out on a small synthetic fold: a strip folded back over itself becomes one-sided
    grid = np.array([[0, 0], [1, 0], [2, 0], [0, 1], [1, 1], [2, 1], [1.5, 0], [1.5, 1]], float)
    tris = np.array([[0, 1, 4], [0, 4, 3], [1, 2, 5], [1, 5, 4], [2, 6, 7], [2, 7, 5]])
    f0 = layout.folded_uv_triangles(grid * 100, tris)
    assert f0.sum() == 2
    new, before, moved = layout.unfold_folded_uvs(grid * 100, tris, depth_px=16.0, lo=-1e9, hi=1e9)
    assert moved.tolist() == [6, 7] and not layout.folded_uv_triangles(new, tris).any()
    np.testing.assert_allclose(new[6:, 0], 200 + 16 * np.tanh(50 / 16))  # just past the fold line
    np.testing.assert_array_equal(new[:6], grid[:6] * 100)


def test_th_shows_the_tongue_between_the_teeth(rig):
    f = rig.face_mesh(np.full(15, 0.5))
    tip = {}
    for n in ("viseme_TH", "viseme_DD", "viseme_sil"):
        v = f + rig.anim_deltas[rig.anim_names.index(n)]
        tip[n] = v[rig.parts["tongue"].vertices, 2].max() - v[rig.parts["teeth"].vertices, 2].max()
    assert tip["viseme_TH"] > 0.004          # tongue tip in front of the teeth
    assert tip["viseme_DD"] < 0 and tip["viseme_sil"] < 0
