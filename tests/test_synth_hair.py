"""Synthetic subjects wear hair (avatarbooth.synth.hair): chosen from the source photo by the
station's own classifier, fitted by the exporter's code, tinted to the photo's hair colour,
rendered in both DSLR photos; truth.json and `eval captures` carry the hair."""
import json

import cv2
import numpy as np
import pytest

SCALE = 0.2


@pytest.fixture(scope="module")
def rig():
    from avatarbooth.rig import load_rig

    return load_rig()


@pytest.fixture(scope="module")
def astronaut():
    from avatarbooth.synth.faces import load_face_photos

    return load_face_photos(None)[0]


def test_rigid_transform_recovers_a_rotation_and_translation():
    from avatarbooth.synth.hair import rigid_transform
    from avatarbooth.synth.station import rotation_about

    rng = np.random.default_rng(0)
    a = rng.normal(size=(50, 3))
    R = rotation_about(np.array([0.2, 1.0, -0.3]), 0.4)
    t = np.array([0.1, -2.0, 0.5])
    R2, t2, res = rigid_transform(a, a @ R.T + t)
    assert np.allclose(R2, R, atol=1e-9) and np.allclose(t2, t, atol=1e-9) and res < 1e-9
    _, _, res_noisy = rigid_transform(a, a @ R.T + t + rng.normal(0, 0.01, a.shape))
    assert 0.005 < res_noisy < 0.02


def test_hair_choice_follows_the_source_photo_and_the_operator(rig, astronaut):
    from avatarbooth.nodes.texture_builder.hair import measure_hair  # noqa: F401  (the station's classifier)
    from avatarbooth.rig.hair_fit import load_hair
    from avatarbooth.synth.hair import choose_hair, source_photo_hair

    assets = load_hair(rig)
    m = source_photo_hair(astronaut)
    style, cls, rgb, by, _ = choose_hair(astronaut, assets, "auto")
    assert by == "photo" and cls == m.hair_class != "bald"
    assert style == assets.style_for(None, m.hair_class, "female") and rgb == m.hair_rgb
    # her hair is brown: red above blue, not grey
    assert rgb[0] > rgb[2] + 20
    assert choose_hair(astronaut, assets, "none")[:3] == (None, "bald", None)
    style, cls, rgb, by, _ = choose_hair(astronaut, assets, "ponytail01")
    assert (style, cls, by) == ("ponytail01", "short", "operator") and rgb == m.hair_rgb
    assert choose_hair(astronaut, assets, "long01")[1] == "long"
    with pytest.raises(ValueError, match="short01"):
        choose_hair(astronaut, assets, "mohawk")


def test_hair_fits_the_subject_head_without_poke_through(rig, astronaut):
    from avatarbooth.render import vertex_normals
    from scipy.spatial import cKDTree

    from avatarbooth.rig.hair_fit import fit_proxy, load_hair, scalp_fit, scalp_rows, surface_samples
    from avatarbooth.synth.hair import fit_subject_hair
    from avatarbooth.synth.subject import make_subject

    assets = load_hair(rig)
    subject = make_subject(rig, np.random.default_rng(3), "female")
    proxy = assets.proxies["bob01"]
    verts, kept, pushed, res = fit_subject_hair(rig, subject, proxy)
    assert 0 < len(kept) < len(proxy.tris)          # bob01's fringe trimmed
    # the head moved rigidly (head turn, height): the rigid move fits it to a few micrometres
    assert res < 2e-5
    tris = np.concatenate([subject.triangles["body"], subject.triangles["head"]])
    normals = vertex_normals(subject.verts, tris)
    rows = scalp_rows(rig)
    # the scalp the style covers (as the exporter's test): within 1 cm of the style as bound, on
    # the subject's own weights in the rig's frame
    U = np.asarray(rig.body_mesh(subject.face_weights, subject.body_weights), np.float64)
    bound = fit_proxy(proxy, subject.face_weights, subject.body_weights, 0.0, 1.0)
    d, _ = cKDTree(surface_samples(bound, proxy.tris)).query(U[rows])
    covered = d < 0.01
    fit = scalp_fit(subject.verts[rows], normals[rows], verts, proxy.tris, covered)
    assert fit["poke_through"] == 0, fit
    assert fit["gap_p95_mm"] <= 18.0, fit
    # the hair sits on this subject's head (station frame), above its eyes and around it
    assert verts[:, 1].max() > subject.verts[rows, 1].max()
    assert np.linalg.norm(verts.mean(0)[[0, 2]] - subject.verts[rows].mean(0)[[0, 2]]) < 0.05


def test_tinted_texture_has_the_measured_colour_on_average(rig):
    from avatarbooth.gltf.hair import srgb_to_linear
    from avatarbooth.rig.hair_fit import load_hair
    from avatarbooth.synth.hair import tinted_texture

    assets = load_hair(rig)
    p = assets.proxies["short01"]
    rgb = (120, 80, 50)
    tex = tinted_texture(p.png, rgb, assets.texture_mean_linear("short01"), np.ones(3))
    on = tex[..., 3] >= 128
    mean_lin = srgb_to_linear(tex[on][:, :3][:, ::-1] / 255.0).mean(0)
    assert np.allclose(mean_lin, srgb_to_linear(np.array(rgb) / 255.0), rtol=0.2)


@pytest.fixture(scope="module")
def hair_captures(tmp_path_factory):
    from avatarbooth.synth.commands import synthesize

    out = tmp_path_factory.mktemp("hair")
    synthesize(out / "auto", 1, seed=5, dslr_scale=SCALE)
    synthesize(out / "bald", 1, seed=5, dslr_scale=SCALE, hair="none")
    return out


def _crop(folder, name="c1"):
    from avatarbooth.recording import read_capture

    cap = read_capture(folder)
    x, y, w, h = cap.truth["extras"]["render"][name]["roi"]
    img = cv2.imread(str(folder / f"{name}.jpg"))
    return cap, img[y:y + h, x:x + w]


def test_synth_draws_the_hair_in_both_photos_and_records_it(hair_captures):
    from avatarbooth.likeness.metrics import srgb_difference

    (auto,), (bald,) = (sorted((hair_captures / k).glob("syn-*")) for k in ("auto", "bald"))
    cap, img = _crop(auto)
    t = cap.truth["hair"]
    assert t["style"] != "none" and t["chosen_by"] == "photo" and t["class"] != "bald" and t["in_depth"] is False
    assert json.loads((auto / "truth.json").read_text())["hair"]["rgb"] == t["rgb"]
    for name in ("c1", "c2"):
        assert cap.truth["extras"]["render"][name]["hair_pixels"] > 1000
    capb, imgb = _crop(bald)
    assert capb.truth["hair"]["style"] == "none" and capb.truth["hair"]["class"] == "bald"
    assert capb.truth["extras"]["render"]["c1"]["hair_pixels"] == 0
    # the same subject, station and light: the photos differ only where the hair is, and the
    # crown there shows the tinted hair's colour, not the bald scalp's
    h = min(img.shape[0], imgb.shape[0]), min(img.shape[1], imgb.shape[1])
    diff = np.abs(img[:h[0], :h[1]].astype(int) - imgb[:h[0], :h[1]].astype(int)).sum(2) > 40
    ys, xs = np.nonzero(diff)
    assert diff.mean() > 0.05
    crown = img[ys[ys < np.percentile(ys, 20)], xs[ys < np.percentile(ys, 20)]]
    rgb = np.median(crown, axis=0)[::-1]
    assert srgb_difference(rgb, t["rgb"]) < 15.0, (rgb, t["rgb"])
    # the depth map is the head as before (the hair is not in it by default)
    assert np.array_equal(cap.depth, capb.depth)


def test_synth_hair_is_deterministic_for_a_seed(hair_captures, tmp_path):
    from avatarbooth.synth.commands import synthesize

    synthesize(tmp_path, 1, seed=5, dslr_scale=SCALE)
    (a,), (b,) = sorted((hair_captures / "auto").glob("syn-*")), sorted(tmp_path.glob("syn-*"))
    for f in ("c1.jpg", "c2.jpg", "depth.png", "truth.json"):
        assert (a / f).read_bytes() == (b / f).read_bytes(), f


def test_hair_depth_puts_the_opaque_cards_in_the_depth_map(tmp_path, hair_captures):
    from avatarbooth.recording import read_capture
    from avatarbooth.synth.commands import synthesize

    synthesize(tmp_path, 1, seed=5, dslr_scale=SCALE, hair_depth=True)
    cap = read_capture(sorted(tmp_path.glob("syn-*"))[0])
    before = read_capture(sorted((hair_captures / "auto").glob("syn-*"))[0])
    assert cap.truth["hair"]["in_depth"] is True
    # more of the head's surroundings read something, and it is nearer the sensor than the wall
    changed = cap.depth.astype(int) != before.depth.astype(int)
    assert changed.sum() > 20
    assert np.median(cap.depth[changed & (cap.depth > 0)]) < 2500


def test_synth_rejects_an_unknown_hair_style(tmp_path, capsys):
    from avatarbooth.cli import main

    assert main(["synth", "--out", str(tmp_path), "--hair", "mohawk", "--scale", "0.1"]) == 2
    err = capsys.readouterr().err
    assert "--hair 'mohawk'" in err and "short01" in err and "none" in err
    assert not list(tmp_path.glob("syn-*"))


def test_hair_errors_compare_the_station_with_the_truth():
    from types import SimpleNamespace

    from avatarbooth.likeness.metrics import srgb_difference
    from avatarbooth.pipeline.evaluate import hair_errors, summarize_evaluation

    assert srgb_difference((90, 60, 40), (90, 60, 40)) == pytest.approx(0.0, abs=1e-9)
    assert 5 < srgb_difference((90, 60, 40), (60, 40, 30)) < 30
    truth = {"class": "medium", "rgb": [90, 60, 40]}
    ok = hair_errors(truth, SimpleNamespace(hair_class="medium", hair_rgb=[92.0, 61.0, 40.0]))
    assert ok["hair_class_correct"] and ok["hair_colour_de00"] < 2
    wrong = hair_errors(truth, SimpleNamespace(hair_class="short", hair_rgb=[]))
    assert not wrong["hair_class_correct"] and "hair_colour_de00" not in wrong
    assert hair_errors(None, SimpleNamespace(hair_class="short", hair_rgb=[])) == {}
    rows = [{"capture_id": str(i), "status": "exported", "stage": None, "reason": None, **r}
            for i, r in enumerate((ok, wrong))]
    s = summarize_evaluation(rows)
    assert s["hair_class_accuracy"] == 0.5 and s["hair_class_correct"] == "1/2"
    assert s["hair_class_confusions"] == {"medium->short": 1}
    assert s["hair_colour_de00"]["n"] == 1


def test_a_fringe_over_the_eyes_is_trimmed_to_the_brows(rig):
    from avatarbooth.rig.hair_fit import clear_of_eyes, fit_proxy, load_hair

    assets = load_hair(rig)
    w, v = np.full(len(rig.face_names), 0.5), np.zeros(len(rig.body_names))
    lm = np.asarray(rig.body_mesh(w, v), np.float64)[rig.landmark_vertices]
    eye_y = lm[36:48, 1].mean()
    for name, trimmed in (("bob02", True), ("bob01", True), ("short01", False), ("ponytail01", False)):
        p = assets.proxies[name]
        pos = fit_proxy(p, w, v, 0.0, 1.0)
        kept = clear_of_eyes(pos, p.tris, lm)
        assert (len(kept) < len(p.tris)) == trimmed, name
        # nothing left in front of the eyes between the outer corners
        c = pos[kept.ravel()]
        over = ((c[:, 0] > lm[36, 0] + 0.005) & (c[:, 0] < lm[45, 0] - 0.005) & (np.abs(c[:, 1] - eye_y) < 0.01)
                & (c[:, 2] > lm[36, 2]))
        assert not over.any(), name


def test_the_likeness_window_falls_back_on_the_truth_landmarks():
    from avatarbooth.likeness.evaluate import LikenessError, c1_window

    blank = np.full((800, 600, 3), 128, np.uint8)
    with pytest.raises(LikenessError, match="no face"):
        c1_window(blank)
    pts = np.stack([np.linspace(250, 350, 68), np.linspace(300, 420, 68)], 1)
    x0, y0, w, h = c1_window(blank, pts)
    assert w == h > 120 and x0 < 250 and x0 + w > 350 and y0 < 300 and y0 + h > 420


def test_hair_not_measured_under_the_helmet_is_not_a_wrong_reading():
    from types import SimpleNamespace

    from avatarbooth.pipeline.evaluate import hair_errors, summarize_evaluation

    truth = {"class": "medium", "rgb": [90, 60, 40]}
    helmet = hair_errors(truth, SimpleNamespace(hair_class="", hair_rgb=[]))
    assert "hair_class_correct" not in helmet
    ok = hair_errors(truth, SimpleNamespace(hair_class="medium", hair_rgb=[]))
    rows = [{"capture_id": str(i), "status": "exported", "stage": None, "reason": None, **r}
            for i, r in enumerate((helmet, ok))]
    s = summarize_evaluation(rows)
    assert s["hair_class_correct"] == "1/1" and s["hair_unmeasured"] == 1 and s["hair_class_confusions"] == {}


def test_evaluate_is_the_old_name_of_eval_captures(capsys):
    from avatarbooth.cli import main

    with pytest.raises(SystemExit):
        main(["evaluate", "--help"])
    assert capsys.readouterr().out.startswith("usage: avatarbooth eval captures")


def test_a_fringe_is_cut_along_the_box_not_in_a_staircase(rig):
    """cut_clear_of_eyes keeps what clear_of_eyes keeps and the crossing triangles' pieces outside
    the fringe box: nothing of the kept mesh lies inside the box, every triangle clear_of_eyes keeps
    is still there, the kept area grows (the staircase's lost pieces come back), and the cut
    points' UVs and animation deltas are interpolated along their edges."""
    from avatarbooth.rig.hair_fit import (clear_of_eyes, cut_clear_of_eyes, extend_by_cuts, fit_proxy, fringe_box,
                                          load_hair)

    assets = load_hair(rig)
    w, v = np.full(len(rig.face_names), 0.5), np.zeros(len(rig.body_names))
    lm = np.asarray(rig.body_mesh(w, v), np.float64)[rig.landmark_vertices]
    p = assets.proxies["bob02"]
    pos = fit_proxy(p, w, v, 0.0, 1.0)
    # per-vertex attributes linear in the position, so a cut point's must be the same function of its
    # position (the hair's own deltas are None; the eyelashes' would be (K, n, 3))
    lin_uv = pos[:, :2] * 3.0 + 0.25
    lin_anim = np.stack([pos * (k + 1) for k in range(3)], axis=1)          # (n, K, 3): vertex axis first
    new_v, new_t, (new_uv, new_anim), cuts = cut_clear_of_eyes(pos, p.tris, lm, (lin_uv, lin_anim))
    old_t = clear_of_eyes(pos, p.tris, lm)
    n = len(pos)
    assert len(new_v) > n and np.array_equal(new_v[:n], pos) and len(new_uv) == len(new_anim) == len(new_v)
    assert {tuple(t) for t in old_t} <= {tuple(t) for t in new_t}
    lo, hi = fringe_box(lm)
    centres = new_v[new_t].mean(axis=1)
    assert not np.all((centres > lo + 1e-7) & (centres < hi - 1e-7), axis=1).any()

    def area(vv, tt):
        return 0.5 * np.linalg.norm(np.cross(vv[tt[:, 1]] - vv[tt[:, 0]], vv[tt[:, 2]] - vv[tt[:, 0]]), axis=1).sum()

    assert area(new_v, new_t) > area(pos, old_t) * 1.002
    # every cut point lies on a face of the box, its attributes interpolated as its position
    on_face = np.isclose(new_v[n:], lo, atol=1e-9) | np.isclose(new_v[n:], hi, atol=1e-9)
    assert on_face.any(axis=1).all()
    assert np.allclose(new_uv, new_v[:, :2] * 3.0 + 0.25, atol=1e-6)
    assert np.allclose(new_anim, np.stack([new_v * (k + 1) for k in range(3)], axis=1), atol=1e-6)
    assert np.allclose(extend_by_cuts(pos, cuts), new_v)       # the cuts rebuild the cut points
