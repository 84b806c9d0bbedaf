"""The face sits on the avatar (Fig. 16 extension): the face fades into the skin tone over a
feathered band (no colour seam at the mask's edge), an open or smiling mouth's inside is painted
with lip colour, the body texture's skin takes the subject's tone, and QA still advises a retake
on an open mouth."""
from __future__ import annotations

import numpy as np
import pytest

cv2 = pytest.importorskip("cv2")

from avatarbooth.likeness.metrics import colour_seam
from avatarbooth.nodes.texture_builder.node import _drawn_face
from avatarbooth.nodes.texture_builder.plan import build_texture_plan
from avatarbooth.nodes.texture_builder.stage import build_face_texture
from avatarbooth.nodes.texture_builder.tone import (FADE_FRACTION, body_skin_mask, edge_ramp, mouth_needs_fill,
                                                    tone_body_texture)
from tests.test_texture_builder import ASTRONAUT_POINTS


@pytest.fixture(scope="module")
def rig(template_rig):
    return template_rig


def texture_id(rig) -> np.ndarray:
    """The texture-space form of eval-likeness's id render (BGR)."""
    from avatarbooth.likeness.render import face_id_texture

    return np.ascontiguousarray(face_id_texture(rig)[..., ::-1])


def shaded_face(p_ref, size: int = 400, tone=(120, 150, 200), edge_gain: float = 0.75):
    """A drawn face whose skin darkens toward the face's outline (a photo's shading)."""
    img, pts = _drawn_face(p_ref, size)
    img[(img == (120, 150, 200)).all(-1)] = tone
    c = pts[27:36].mean(0)
    r = np.linalg.norm(pts[0:17] - c, axis=1).mean()
    yy, xx = np.mgrid[0:size, 0:size]
    d = np.hypot(xx - c[0], yy - c[1]) / r
    g = np.clip(1.0 - (1.0 - edge_gain) * np.clip((d - 0.6) / 0.4, 0, 1), edge_gain, 1.0)
    return np.clip(img * g[..., None], 0, 255).astype(np.uint8), pts


def test_fade_ramp_is_one_at_the_edge_and_zero_inside():
    m = np.zeros((200, 200), np.float32)
    cv2.circle(m, (100, 100), 60, 1.0, -1)
    r = edge_ramp(m, 20)
    assert r[100, 100] == pytest.approx(0.0) and r[100, 10] == pytest.approx(1.0)
    assert r[100, 41] > 0.95 and 0.2 < r[100, 50] < 0.8     # 1 px and 10 px inside the edge


def test_feathered_band_removes_the_colour_seam(rig):
    crop, pts = shaded_face(rig.p_ref, edge_gain=0.65)
    seams = {}
    idm = texture_id(rig)     # the same bands either side of the face for both textures
    for feather in (0.0, FADE_FRACTION):
        plan = build_texture_plan(rig, fade=feather)
        tex = build_face_texture(crop, pts, rig, plan=plan).image
        seams[feather] = colour_seam(tex, idm)["mean"]
    assert seams[0.0] > 5.0                          # the photo's darker face edge against the skin tone
    assert seams[FADE_FRACTION] < 0.8 * seams[0.0]   # faded toward the tone over the band


def test_smiling_mouth_is_painted_with_lip_colour(rig):
    skdata = pytest.importorskip("skimage.data")
    img = cv2.cvtColor(skdata.astronaut(), cv2.COLOR_RGB2BGR)
    x0, y0 = 120, 20
    crop, pts = np.ascontiguousarray(img[y0:260, x0:340]), ASTRONAUT_POINTS - [x0, y0]
    assert mouth_needs_fill(pts)                       # she smiles, teeth showing
    plan = build_texture_plan(rig)
    inner = plan.inner_mouth > 0.5
    lips = plan.lips
    x0, y0, x1, y1 = plan.mouth_box

    def teeth_fraction(tex):
        lab = cv2.cvtColor(np.ascontiguousarray(tex[y0:y1, x0:x1]), cv2.COLOR_BGR2LAB).astype(np.float32)
        lip_l = np.median(lab[lips][:, 0])
        return float(np.mean(lab[inner][:, 0] > lip_l + 25))

    painted = build_face_texture(crop, pts, rig, plan=plan, mouth_fill=False).image
    filled = build_face_texture(crop, pts, rig, plan=plan)
    assert teeth_fraction(painted) > 0.2
    assert filled.mouth_filled and teeth_fraction(filled.image) < 0.02   # only the feathered rim


def test_closed_mouth_is_left_alone(rig):
    crop, pts = _drawn_face(rig.p_ref)
    assert not mouth_needs_fill(pts)
    assert not build_face_texture(crop, pts, rig).mouth_filled


def test_open_mouth_still_gets_retake_advice():
    from avatarbooth.nodes.landmark_detector.geometry import DEFAULT_LIMITS, qa_checks

    pts = ASTRONAUT_POINTS.copy()
    pts[[65, 66, 67], 1] += 8.0                        # drop the lower inner lip: mouth open
    q = np.column_stack([pts[:, 0], -pts[:, 1], np.zeros(68)]) * 1e-3
    checks = {c["check"]: c for c in qa_checks(pts, q, {"c1": 1, "c2": 1}, 0.0, 100.0, np.zeros(68), {})}
    assert not checks["mouth_closed"]["ok"]
    assert "neutral expression" in checks["mouth_closed"]["advice"]
    assert checks["mouth_closed"]["value"] > DEFAULT_LIMITS["max_mouth_opening"]


def test_body_texture_skin_takes_the_subject_tone():
    from avatarbooth.rig.textures import SKIN

    body = np.full((64, 64, 3), (226, 228, 232), np.uint8)   # suit
    body[10:30, 10:30] = SKIN
    skin = body_skin_mask(body, SKIN).astype(np.uint8)
    tone = (80, 110, 160)
    out = tone_body_texture(body, skin, SKIN, tone)
    np.testing.assert_allclose(out[20, 20], tone, atol=1)
    np.testing.assert_array_equal(out[50, 50], body[50, 50])  # the suit keeps its colour


def _with_drawn_brow(rig):
    """The rig with a dark brow drawn into I_ref where the subject's face never goes."""
    import copy

    ref = np.array(rig.reference_texture())
    cv2.line(ref, (300, 20), (400, 20), (40, 50, 70), 12)   # above the forehead, beyond the mask
    drawn = copy.copy(rig)
    drawn.reference_texture = ref.copy
    return drawn


def test_template_features_do_not_show_beside_the_face(template_rig):
    rig = _with_drawn_brow(template_rig)
    plan = build_texture_plan(rig)
    assert plan.mask[20, 350] < 0.01                       # the drawn brow lies outside the face
    colour = (90, 120, 170)
    img, pts = _drawn_face(rig.p_ref)
    img[(img == (120, 150, 200)).all(-1)] = colour
    tex = build_face_texture(img, pts, rig, plan=plan).image
    np.testing.assert_allclose(tex[20, 350], tex[20, 280], atol=3)   # skin of the subject's tone
    paper = build_face_texture(img, pts, rig, plan=plan, skin_blend=0.0).image
    assert np.abs(paper[20, 350].astype(int) - tex[20, 280]).max() > 30   # Eq. 1 alone keeps it


def test_a_fringe_painted_on_the_forehead_becomes_skin(rig):
    """The photo's fringe reaching down over the forehead (deeper than the hairline band along the
    mask's edge) is taken for hair and left to the skin tone: the avatar's own hair draws the
    fringe, and where its cards are cut clear of the brows the forehead shows skin, not the
    photo's hair; the brows below stay the photo's."""
    from avatarbooth.nodes.texture_builder.skin import hairline_band

    plan = build_texture_plan(rig)
    p = np.asarray(rig.p_ref, np.float64)
    size = rig.face_texture_size
    band = hairline_band(plan.mask, p, size)
    brow_top = float(p[17:27, 1].min())
    y = int(round(brow_top - 0.08 * size))                 # mid forehead, deeper than the band along the edge
    x = int(round(p[27, 0]))
    assert plan.mask[y, x] > 0.99 and band[y, x] > 0.9
    assert band[int(round(p[19, 1])), int(round(p[19, 0]))] < 0.05   # not the brows
    img, pts = _drawn_face(rig.p_ref)
    # a dark brown fringe over the crop's forehead, ending just above the brows
    top = int(round(pts[17:27, 1].min() - 6))
    cv2.rectangle(img, (int(pts[17, 0]), 0), (int(pts[26, 0]), top), (30, 45, 70), -1)
    tex = build_face_texture(img, pts, rig, plan=plan).image
    skin = tex[int(round(p[33, 1])) - 30, int(round(p[31, 0]))].astype(int)   # the cheek beside the nose
    assert np.abs(tex[y, x].astype(int) - skin).max() < 25
    paper = build_face_texture(img, pts, rig, plan=plan, skin_blend=0.0).image
    assert np.abs(paper[y, x].astype(int) - (30, 45, 70)).max() < 25   # Eq. 1 alone keeps the fringe
