"""Texture builder (paper §5.1): control points, MLS warp, Eq. 1 composite, highlight removal,
bad input, node, commands, on the template rig's face layout (p_ref, I_ref, I_mask of assets/rig)."""
from __future__ import annotations

import importlib
import json

import numpy as np
import pytest

cv2 = importlib.import_module("cv2")

from avatarbooth.messages.codec import roundtrip
from avatarbooth.nodes.texture_builder.checks import check_texture_inputs
from avatarbooth.nodes.texture_builder.commands import _crop_like_detector
from avatarbooth.nodes.texture_builder.control_points import N_CONTROL_POINTS, SEGMENTS, augmented_control_points
from avatarbooth.nodes.texture_builder.errors import TextureError
from avatarbooth.nodes.texture_builder.evaluation import detect_texture_landmarks, evaluate_texture_alignment
from avatarbooth.nodes.texture_builder.grid import coarse_grid_positions, grid_range_for_box, upsample_grid_box, upsample_grid_map
from avatarbooth.nodes.texture_builder.highlights import remove_eye_highlights
from avatarbooth.nodes.texture_builder.mls import MLSOperator, MLS_KINDS, mls_deform_points
from avatarbooth.nodes.texture_builder.node import TextureBuilder, _drawn_face
from avatarbooth.nodes.texture_builder.plan import build_texture_plan, texture_plan
from avatarbooth.nodes.texture_builder.png import encode_png
from avatarbooth.nodes.texture_builder.skin import skin_likeness
from avatarbooth.nodes.texture_builder.stage import build_face_texture
from avatarbooth.nodes.texture_builder.warp import warp_map

#: dlib's 68 points on scikit-image's astronaut (512², public domain), rounded to pixels
ASTRONAUT_POINTS = np.array([
    [179, 104], [179, 116], [180, 128], [181, 139], [185, 151], [191, 160], [200, 169], [209, 176], [221, 178],
    [232, 177], [243, 171], [253, 164], [260, 154], [265, 144], [268, 132], [270, 121], [272, 109], [186, 94],
    [192, 88], [200, 87], [208, 89], [216, 92], [236, 94], [244, 91], [252, 91], [260, 92], [265, 98], [226, 102],
    [225, 111], [225, 119], [225, 127], [214, 131], [219, 133], [224, 134], [229, 133], [234, 132], [195, 101],
    [200, 98], [207, 98], [212, 104], [206, 104], [200, 104], [237, 105], [243, 100], [250, 100], [255, 104],
    [250, 106], [244, 106], [200, 139], [209, 139], [218, 139], [223, 141], [230, 140], [237, 140], [245, 141],
    [237, 151], [229, 155], [222, 155], [216, 154], [208, 149], [203, 140], [218, 143], [223, 144], [229, 143],
    [243, 142], [229, 150], [223, 150], [217, 149]], float)


@pytest.fixture(scope="module")
def rig(template_rig):
    return template_rig


@pytest.fixture(scope="module")
def plan(rig):
    return texture_plan(rig)


@pytest.fixture(scope="module")
def astronaut():
    skdata = importlib.import_module("skimage.data")
    img = cv2.cvtColor(skdata.astronaut(), cv2.COLOR_RGB2BGR)
    x0, y0, x1, y1 = 120, 20, 340, 260  # a crop like the landmark detector's
    return np.ascontiguousarray(img[y0:y1, x0:x1]), ASTRONAUT_POINTS - [x0, y0]


def synthetic_face(p_ref, size=400, colour=(120, 150, 200)):
    """A crop with a flat skin colour and dark features drawn at a similarity of the layout's p_ref."""
    img, pts = _drawn_face(p_ref, size)
    img[(img == (120, 150, 200)).all(-1)] = colour
    return img, pts


class _QuarterLayout:
    """The rig's face layout at a quarter of its size (256²): p_ref, I_ref and I_mask scaled, for
    the slow exact-MLS path."""

    face_texture_size = 256

    def __init__(self, rig):
        self.version = f"{rig.version}/4"
        self.p_ref = np.asarray(rig.p_ref) / 4
        self._ref = cv2.resize(rig.reference_texture(), (256, 256), interpolation=cv2.INTER_AREA)
        self._mask = np.clip(cv2.resize(rig.face_mask(), (256, 256), interpolation=cv2.INTER_AREA), 0, 1)

    def reference_texture(self):
        return self._ref.copy()

    def face_mask(self):
        return self._mask.copy()


# ------------------------------------------------------------------ control points

def test_control_points_are_the_papers_178(rig):
    assert N_CONTROL_POINTS == 178 == 68 + 110
    lm = rig.p_ref
    cp = augmented_control_points(lm)
    assert cp.shape == (178, 2)
    np.testing.assert_array_equal(cp[:68], lm)
    # no inserted point belongs to the inner lip 60–67
    assert SEGMENTS.max() < 60
    # closed contours: eyes and outer lip close back on their first point
    segs = {tuple(s) for s in SEGMENTS}
    assert (41, 36) in segs and (47, 42) in segs and (59, 48) in segs
    assert (16, 0) not in segs and (21, 17) not in segs and (30, 27) not in segs
    # the two inserted points of a segment sit at 1/3 and 2/3
    k = list(map(tuple, SEGMENTS)).index((17, 18))
    np.testing.assert_allclose(cp[68 + 2 * k], lm[17] + (lm[18] - lm[17]) / 3)
    np.testing.assert_allclose(cp[69 + 2 * k], lm[17] + 2 * (lm[18] - lm[17]) / 3)


# ------------------------------------------------------------------ MLS

@pytest.mark.parametrize("kind", MLS_KINDS)
def test_mls_operator_matches_closed_form_and_interpolates(kind, rig):
    rng = np.random.default_rng(1)
    p = augmented_control_points(rig.p_ref)
    q = 0.4 * p + rng.normal(0, 4, p.shape) + [30, 20]
    v = rng.uniform(0, 1024, (300, 2))
    direct = mls_deform_points(v, p, q, kind)
    op = MLSOperator.build(v, p, kind).apply(q)
    np.testing.assert_allclose(op, direct, atol=1e-8 if kind == "affine" else 2e-3)
    # identity and interpolation of the control points (f(p_i) = q_i)
    np.testing.assert_allclose(mls_deform_points(v, p, p, kind), v, atol=1e-6)
    np.testing.assert_allclose(mls_deform_points(p[::7], p, q, kind), q[::7], atol=1e-3)


def test_mls_reproduces_global_transforms(rig):
    rng = np.random.default_rng(2)
    p = augmented_control_points(rig.p_ref)
    v = rng.uniform(0, 1024, (200, 2))
    A = np.array([[0.5, 0.1], [-0.05, 0.6]])
    np.testing.assert_allclose(mls_deform_points(v, p, p @ A.T + [5, 7], "affine"), v @ A.T + [5, 7], atol=1e-6)
    c, s = np.cos(0.3), np.sin(0.3)
    R = np.array([[c, -s], [s, c]])
    np.testing.assert_allclose(mls_deform_points(v, p, 0.7 * p @ R.T + 3, "similarity"), 0.7 * v @ R.T + 3, atol=1e-6)
    np.testing.assert_allclose(mls_deform_points(v, p, p @ R.T - 9, "rigid"), v @ R.T - 9, atol=1e-6)


def test_box_upsampling_equals_the_full_grid():
    rng = np.random.default_rng(5)
    full = rng.normal(size=(130, 130, 2)).astype(np.float32)
    for box in [(259, 8, 766, 881), (0, 0, 1024, 1024), (3, 17, 40, 1021), (1000, 1000, 1024, 1024)]:
        kr = grid_range_for_box(box, 1024, 8)
        sub = full[kr[1]:kr[3], kr[0]:kr[2]]
        x0, y0, x1, y1 = box
        np.testing.assert_allclose(upsample_grid_box(sub, kr, box, 8),
                                   upsample_grid_map(full, 1024, 8)[y0:y1, x0:x1], atol=1e-5)


def test_grid_layout_upsamples_exactly_bilinear():
    grid = coarse_grid_positions(1024, 8)
    assert grid.shape == (130, 130, 2)
    up = upsample_grid_map(grid.astype(np.float32), 1024, 8)
    # a linear function is reproduced at every texture pixel: the grid is placed for cv2.resize
    x = np.arange(1024, dtype=np.float32)
    np.testing.assert_allclose(up[..., 0], np.broadcast_to(x, (1024, 1024)), atol=1e-3)
    np.testing.assert_allclose(up[..., 1], np.broadcast_to(x[:, None], (1024, 1024)), atol=1e-3)


@pytest.mark.parametrize("kind", ["affine", "similarity"])
def test_grid_warp_matches_exact_mls(rig, astronaut, kind):
    """The 8 px grid warp vs exact per-pixel MLS on 40 000 texture pixels: mean ≤ 0.1 px, in
    crop pixels and also in texture pixels (the astronaut's crop is 0.15 crop px per texture px).
    (Rigid MLS is not smooth enough for an 8 px grid — 0.28 crop px; use grid_step 2–4 for it.)"""
    crop, pts = astronaut
    pl = texture_plan(rig, kind)
    q = check_texture_inputs(crop, pts, pl.control_ref)
    _, fmap = warp_map(pl, q)
    x0, y0, x1, y1 = pl.box
    rng = np.random.default_rng(3)
    idx = rng.choice(fmap.shape[0] * fmap.shape[1], 40000, replace=False)
    yx = np.stack([idx // fmap.shape[1], idx % fmap.shape[1]], 1)
    exact = mls_deform_points(yx[:, ::-1].astype(float) + [x0, y0], pl.control_ref, q, kind)
    err = np.linalg.norm(fmap[yx[:, 0], yx[:, 1]] - exact, axis=1)
    in_mask = pl.mask_box[yx[:, 0], yx[:, 1]] > 0.5
    crop_px_per_texture_px = np.linalg.norm(q[36] - q[45]) / np.linalg.norm(pl.control_ref[36] - pl.control_ref[45])
    assert err.mean() <= 0.1 and err[in_mask].mean() <= 0.1
    assert err.mean() / crop_px_per_texture_px <= 0.1
    assert err[in_mask].mean() / crop_px_per_texture_px <= 0.1


def test_exact_option_builds_same_texture(rig, astronaut, plan):
    crop, pts = astronaut
    small = _QuarterLayout(rig)
    fast = build_face_texture(crop, pts, small, remove_highlights=False).image
    exact = build_face_texture(crop, pts, small, remove_highlights=False, exact=True).image
    assert np.abs(fast.astype(int) - exact.astype(int)).mean() < 1.0


# ------------------------------------------------------------------ composite, skin tone

def test_composite_is_eq1_without_skin_blend(rig, plan, astronaut):
    crop, pts = astronaut
    res = build_face_texture(crop, pts, rig, skin_blend=0.0, remove_highlights=False, mouth_fill=False, debug=True)
    warped = res.debug["warped"].astype(np.float64)
    m = res.debug["mask"][..., None].astype(np.float64)
    expect = m * warped + (1 - m) * rig.reference_texture()
    assert np.abs(res.image - expect).max() <= 1.0
    outside = plan.mask == 0
    np.testing.assert_array_equal(res.image[outside], rig.reference_texture()[outside])


def test_skin_tone_is_sampled_and_outside_blends_to_it(rig, plan):
    colour = np.array([90, 120, 170])
    crop, pts = synthetic_face(rig.p_ref, colour=tuple(int(c) for c in colour))
    res = build_face_texture(crop, pts, rig)
    np.testing.assert_allclose(res.skin_tone, colour, atol=2)
    assert res.image.shape == (1024, 1024, 3) and res.image.dtype == np.uint8
    outside = plan.mask < 0.01
    ref = rig.reference_texture()
    # I_ref outside the mask is mostly skin (plus the eye, teeth and tongue patches): that skin now
    # has the subject's colour -> no seam
    assert np.abs(np.median(res.image[outside], axis=0) - colour).max() < 3
    ring = (plan.mask > 0.2) & (plan.mask < 0.8)
    assert np.abs(np.median(res.image[ring], axis=0) - colour).max() < 6
    # the paper's Eq. 1 alone leaves the foreign skin
    assert np.abs(np.median(ref[outside], axis=0) - colour).max() > 10
    res0 = build_face_texture(crop, pts, rig, skin_blend=0.0)
    assert np.abs(res0.image[outside].astype(int) - ref[outside]).mean() < 1


def test_the_photos_hair_at_the_faces_edge_becomes_skin(rig, plan):
    """Dark hair over the top of the forehead in the photo (left in the texture, it showed as dark
    smudges where the avatar's hair cards do not reach) is taken for skin in the hairline band; the
    brows keep their dark."""
    import dataclasses

    colour = (90, 120, 170)
    crop, pts = synthetic_face(rig.p_ref, colour=colour)
    brow_y = pts[17:27, 1].min()
    hair_rows = int(brow_y - 0.45 * (pts[33, 1] - pts[27, 1]))
    crop[:hair_rows] = (30, 35, 45)                    # dark hair above the forehead
    res = build_face_texture(crop, pts, rig)
    bare = build_face_texture(crop, pts, rig, plan=dataclasses.replace(plan, hairline_box=None))
    x0, y0, x1, y1 = plan.box
    band = np.zeros(plan.mask.shape, bool)
    band[y0:y1, x0:x1] = plan.hairline_box > 0.8
    hair = band & (bare.image.astype(int).sum(-1) < 300)   # the texels the hair reached
    assert hair.sum() > 500 and res.hair_removed > 0.005
    assert np.abs(np.median(res.image[hair], axis=0) - colour).max() < 15      # skin now
    assert np.abs(np.median(bare.image[hair], axis=0) - colour).max() > 40     # hair without it
    brows = np.zeros(plan.mask.shape, np.uint8)
    cv2.fillConvexPoly(brows, np.round(cv2.convexHull(rig.p_ref[17:22].astype(np.float32))).astype(np.int32), 1)
    brows = brows.astype(bool)
    assert np.abs(res.image[brows].astype(int) - bare.image[brows]).max() <= 2          # brows untouched


def test_the_dark_edge_at_the_cheeks_sides_becomes_skin_and_a_chin_beard_stays(rig, plan):
    """The photo's dark silhouette edge beside the cheeks, down to the lower lip, is taken for skin
    (cut at the nose's tip, it drew a dark streak down the avatar's cheek); a beard on the chin,
    below the lower lip, is the subject's and stays."""
    import dataclasses

    colour = (90, 120, 170)
    crop, pts = synthetic_face(rig.p_ref, colour=colour)
    side = int(pts[2, 0] + 0.06 * (pts[16, 0] - pts[0, 0]))
    crop[int(pts[33, 1]):int(pts[57, 1]), :side] = (30, 35, 45)          # dark beside the left cheek
    chin = (slice(int(pts[57, 1]) + 4, int(pts[8, 1])), slice(int(pts[6, 0]), int(pts[10, 0])))
    crop[chin] = (40, 45, 55)                                             # a beard on the chin
    res = build_face_texture(crop, pts, rig)
    bare = build_face_texture(crop, pts, rig, plan=dataclasses.replace(plan, hairline_box=None))
    from avatarbooth.nodes.texture_builder.tone import edge_ramp

    near_edge = (edge_ramp(plan.mask, 0.05 * plan.size) > 0.8) & (plan.mask > 0.5)   # the mask's edge, inside
    p = rig.p_ref
    rows = np.zeros(plan.mask.shape, bool)
    rows[int(p[33, 1]):int(p[57, 1]) - 8] = True
    dark = bare.image.astype(int).sum(-1) < 300
    streak = near_edge & rows & dark
    assert streak.sum() > 200
    assert np.abs(np.median(res.image[streak], axis=0) - colour).max() < 15          # skin now
    beard = np.zeros(plan.mask.shape, bool)
    beard[int(p[57, 1]) + 16:int(p[8, 1]) - 8, int(p[7, 0]):int(p[9, 0])] = True
    beard &= dark & (plan.mask > 0.95)
    assert beard.sum() > 200
    assert np.abs(res.image[beard].astype(int) - bare.image[beard]).max() <= 2          # the beard stays


def test_skin_likeness_spares_teeth_and_eye_whites():
    tone = np.array([150.0, 170.0, 205.0])
    img = np.zeros((1, 3, 3), np.uint8)
    img[0, 0] = tone
    img[0, 1] = (235, 240, 240)  # teeth / sclera
    img[0, 2] = (60, 60, 150)    # lip / mouth
    s = skin_likeness(img, tone)[0]
    assert s[0] > 0.95 and s[1] < 0.3 and s[2] < 0.3


# ------------------------------------------------------------------ highlights

def _iris_centres(p_ref):
    return [p_ref[36:42].mean(0), p_ref[42:48].mean(0)]


def test_highlights_put_on_the_eyes_are_removed_and_the_rest_is_unchanged(rig, plan, astronaut):
    crop, pts = astronaut
    clean = build_face_texture(crop, pts, rig, remove_highlights=False).image
    clean, _ = remove_eye_highlights(clean.copy(), plan.eyes)  # the photo's own glints out first
    spotted = clean.copy()
    discs = np.zeros(clean.shape[:2], np.uint8)
    for c in _iris_centres(rig.p_ref):
        cv2.circle(discs, tuple(np.round(c + [4, -3]).astype(int)), 6, 1, -1)
    spotted[discs > 0] = 255
    out, mask = remove_eye_highlights(spotted.copy(), plan.eyes)
    sel = discs > 0
    assert (mask[sel] > 0).all(), "every highlight pixel is in the mask"
    assert out[sel].max(axis=1).max() < 215, "no white left where the highlights were"
    assert np.abs(out[sel].astype(int) - clean[sel].astype(int)).mean() < 25, "filled like the iris around it"
    np.testing.assert_array_equal(out[mask == 0], spotted[mask == 0])  # the rest of the eye is untouched
    # the mask stays near the highlights (dilation only), it does not take the eye white
    grown = cv2.dilate(discs, np.ones((2 * plan.eyes[0].dilate + 5,) * 2, np.uint8))
    assert (mask[grown == 0] > 0).sum() < 0.1 * sel.sum()


def test_no_highlight_no_change(rig, plan):
    crop, pts = synthetic_face(rig.p_ref)
    base = build_face_texture(crop, pts, rig, remove_highlights=False).image
    out, mask = remove_eye_highlights(base.copy(), plan.eyes)
    assert not mask.any()
    np.testing.assert_array_equal(out, base)


# ------------------------------------------------------------------ bad input

@pytest.mark.parametrize("case, words", [
    ("outside", "outside"),
    ("small", "too small"),
    ("collapsed", "degenerate"),
    ("collinear", "degenerate"),
    ("mirrored", "mirrored"),
    ("nan", "NaN"),
    ("grey", "uint8 BGR"),
    ("shape", "(68, 2)"),
    ("folded", "degenerate"),
])
def test_bad_input_is_a_clear_error(rig, astronaut, case, words):
    crop, pts = astronaut
    pts = pts.copy()
    if case == "outside":
        pts[8, 1] = crop.shape[0] + 40
    elif case == "small":
        crop, pts = crop[:40, :40], pts * 0.1
    elif case == "collapsed":
        pts[:] = pts[30]
    elif case == "collinear":
        pts[:, 1] = 100.0
    elif case == "mirrored":
        pts[:, 0] = crop.shape[1] - 1 - pts[:, 0]
    elif case == "nan":
        pts[3] = np.nan
    elif case == "grey":
        crop = crop[..., 0]
    elif case == "shape":
        pts = pts[:60]
    elif case == "folded":
        pts[17:27] = pts[17:27] + [0, 25]               # brows pulled below the eyes
        pts[48:68] = pts[48:68] - [0, 30]               # mouth above the nose tip
    with pytest.raises(TextureError, match=words if case != "shape" else r"\(68, 2\)"):
        build_face_texture(crop, pts, rig)


def test_bad_rig_layout_is_a_clear_error(rig):
    import copy

    bad = copy.copy(rig)
    bad.p_ref = rig.p_ref.copy()
    bad.p_ref[:, 1] = 500.0
    with pytest.raises(TextureError, match="p_ref"):
        build_texture_plan(bad)


# ------------------------------------------------------------------ alignment on real faces

def _alignment(rig, crop, pts):
    """The landmark detector's points on the built texture vs p_ref, % of the texture width: inner
    points (17–67) and all 68. The rig's jaw points lie on the head's 3-D silhouette, where I_mask
    fades into I_ref, so the detector finds the jaw 3–4.5 % off; the inner points show the warp."""
    importlib.import_module("dlib")
    ev = evaluate_texture_alignment(crop, pts, rig)
    assert ev["found"], "the landmark detector finds the face on the texture"
    return ev["inner_pct_width"], ev["mean_pct_width"]


def test_landmarks_on_the_texture_fall_on_p_ref_astronaut(rig, astronaut):
    crop, pts = astronaut
    inner, every = _alignment(rig, crop, pts)
    assert inner <= 1.5 and every <= 2.5


def test_landmarks_on_the_texture_fall_on_p_ref_london(rig, shared_data):
    files = sorted((shared_data / "faces_london").glob("*.jpg"))[:4]
    if not files:
        pytest.skip("no London faces")
    for f in files:
        img = cv2.imread(str(f))
        pts = detect_texture_landmarks(img)
        assert pts is not None, f
        crop, cpts = _crop_like_detector(img, pts)
        inner, every = _alignment(rig, crop, cpts)
        assert inner <= 1.5 and every <= 2.5, (f.name, inner, every)


# ------------------------------------------------------------------ png, node, commands

def test_png_is_srgb_tagged_and_lossless(astronaut, rig):
    crop, pts = astronaut
    img = build_face_texture(crop, pts, rig).image
    data = encode_png(img)
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and data[37:41] == b"sRGB"
    back = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    np.testing.assert_array_equal(back, img)


def _landmarks_message(crop, pts):
    messages = importlib.import_module("avatarbooth.messages")
    return messages.FaceLandmarks(
        points_2d=np.zeros((2, 68, 2), np.float32), landmarks_3d=np.zeros((68, 3)),
        reprojection_px=np.zeros(68, np.float32), best_camera="c2", qa=[], crop=crop,
        crop_offset=[0, 0], crop_points=pts.astype(np.float32), calibration={}, backend="dlib")


def test_node_builds_a_face_texture_and_keeps_serving(astronaut, rig):
    testing = importlib.import_module("avatarbooth.runtime.testing")
    from avatarbooth.runtime import StageFailure

    crop, pts = astronaut
    node = testing.InlineNode(TextureBuilder, params={})
    try:
        bad = pts.copy()
        bad[8, 1] = crop.shape[0] + 50
        with pytest.raises(StageFailure, match="outside"):
            node.run({"FaceLandmarks": _landmarks_message(crop, bad)})
        (out,) = node.run({"FaceLandmarks": _landmarks_message(crop, pts)})
        assert out.schema == "FaceTexture" and out.camera == "c2" and out.size == 1024
        # the pixels themselves travel (no PNG encoded here, none decoded by the exporter): exactly
        # the stage function's image, and unchanged by a trip through the codec
        assert out.png == b"" and out.image.shape == (1024, 1024, 3) and out.image.dtype == np.uint8
        expected = build_face_texture(crop, pts, rig).image
        np.testing.assert_array_equal(out.image, expected)
        np.testing.assert_array_equal(roundtrip(out).image, expected)
        assert len(out.skin_tone) == 3 and "texture" in out.timings_ms
        (generic,) = node.run({"FaceLandmarks": _landmarks_message(crop, pts)}, overrides={"generic_face": True})
        np.testing.assert_array_equal(generic.image, rig.reference_texture())
    finally:
        node.close()


def test_bench_command_reports_budget_and_paper(capsys):
    importlib.import_module("skimage.data")
    importlib.import_module("dlib")
    from avatarbooth.cli import main

    assert main(["bench", "texture", "--repeat", "2", "--warmup", "1", "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["budget_ms"] == 80.0 and rep["paper_ms"]["texture"] == 1540.0
    assert set(rep["stats_ms"]) >= {"warp", "composite", "inpaint", "texture", "png"}


def test_texture_command_rejects_a_missing_capture(tmp_path, capsys):
    from avatarbooth.cli import main

    assert main(["stage", "texture", str(tmp_path / "nope"), "--out", str(tmp_path / "f.png"), "--json"]) == 1
    err = capsys.readouterr().err
    assert "nope" in err and "\n" == err[-1] and err.count("\n") == 1


@pytest.mark.slow
def test_texture_command_on_a_synthetic_capture(tmp_path, capsys, rig):
    """`avatarbooth synth` (astronaut face, small photos) → `avatarbooth stage texture --debug --json`."""
    importlib.import_module("avatarbooth.synth")
    importlib.import_module("avatarbooth.nodes.landmark_detector")
    from avatarbooth.cli import main

    assert main(["synth", "--out", str(tmp_path / "caps"), "--count", "1", "--scale", "0.3", "--json"]) == 0
    folder = json.loads(capsys.readouterr().out)["captures"][0]["folder"]
    out = tmp_path / "face.png"
    assert main(["stage", "texture", folder, "--out", str(out), "--debug", str(tmp_path / "dbg"), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["camera"] in ("c1", "c2") and rep["size"] == 1024 and out.is_file()
    assert {"warp", "composite", "inpaint", "texture", "png"} <= set(rep["timings_ms"])
    for name in ("warped.png", "mask.png", "highlight_mask.png", "points_source.png", "points_result.png"):
        assert (tmp_path / "dbg" / name).is_file()
    img = cv2.imread(str(out))
    found = detect_texture_landmarks(img)
    assert found is not None
    d = np.linalg.norm(found - rig.p_ref, axis=1) / 1024   # as in _alignment: inner points, all 68
    assert d[17:].mean() <= 0.015 and d.mean() <= 0.025


def test_node_measures_the_hair_only_for_a_bare_head(astronaut):
    """With the helmet (the default, as the exporter's) no hair is measured: no "hair" timing, no
    hair fields; a capture's ``helmet: false`` override or the node's own setting measures them.
    The launch files give both stages one setting."""
    import yaml

    from pathlib import Path

    testing = importlib.import_module("avatarbooth.runtime.testing")
    crop, pts = astronaut
    msg = _landmarks_message(crop, pts)
    node = testing.InlineNode(TextureBuilder, params={})
    try:
        (helmet,) = node.run({"FaceLandmarks": msg})
        assert "hair" not in helmet.timings_ms
        assert helmet.hair_class == "" and list(helmet.iris_rgb) == [] and list(helmet.hair_rgb) == []
        (bare,) = node.run({"FaceLandmarks": msg}, overrides={"helmet": False})
        assert "hair" in bare.timings_ms and bare.hair_class in ("bald", "short", "medium", "long", "volume")
        assert len(bare.eyebrow_rgb) == 3
        np.testing.assert_array_equal(bare.image, helmet.image)
    finally:
        node.close()
    node = testing.InlineNode(TextureBuilder, params={"helmet": "false"})
    try:
        (bare,) = node.run({"FaceLandmarks": msg})
        assert "hair" in bare.timings_ms
    finally:
        node.close()
    for name in ("station.yaml", "replay.yaml"):
        graph = yaml.safe_load((Path(__file__).parents[1] / "launch" / name).read_text())
        params = {n["name"]: n.get("params") or {} for n in graph["nodes"]}
        assert params["texture_builder"]["helmet"] is params["exporter"]["helmet"] is True, name
