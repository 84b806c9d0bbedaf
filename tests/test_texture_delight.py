"""De-lighting: the photo's shading (a first-order light on the face's normals) is taken out of
the face texture, the face's mean colour kept; a flat-lit face is left alone."""
from __future__ import annotations

import numpy as np
import pytest

cv2 = pytest.importorskip("cv2")


@pytest.fixture(scope="module")
def setup():
    from avatarbooth.nodes.texture_builder.plan import build_texture_plan
    from avatarbooth.rig import load_rig

    rig = load_rig()
    return rig, build_texture_plan(rig)


def lit_layout_face(plan, light=(0.08, 0.05, 0.35, 0.55), tone=(120, 150, 200)):
    """A skin-coloured 'photo' already in the layout (its landmarks are p_ref), shaded by a
    first-order light on the layout's normals: (S, S, 3) uint8."""
    S = plan.size
    x0, y0, x1, y1 = plan.box
    n = np.nan_to_num(plan.normals_low_box, nan=0.0)
    shade = light[3] + n @ np.asarray(light[:3])
    full = np.ones((S, S), np.float32) * float(np.median(shade))
    full[y0:y1, x0:x1] = cv2.resize(shade.astype(np.float32), (x1 - x0, y1 - y0), interpolation=cv2.INTER_LINEAR)
    img = np.asarray(tone, np.float32)[None, None] * full[..., None]
    return np.clip(img, 0, 255).astype(np.uint8)


def r2_of(image, plan):
    from avatarbooth.nodes.texture_builder.delight import shading_r2
    from avatarbooth.nodes.texture_builder.tone import low_frequencies

    x0, y0, x1, y1 = plan.box
    return shading_r2(low_frequencies(np.ascontiguousarray(image[y0:y1, x0:x1])), plan.normals_low_box,
                      plan.delight_mask)


def test_the_photo_light_is_taken_out(setup):
    from avatarbooth.nodes.texture_builder.stage import build_face_texture

    rig, plan = setup
    assert plan.normals_low_box is not None and plan.delight_mask.sum() > 100
    photo = lit_layout_face(plan)
    before = build_face_texture(photo, rig.p_ref, rig, plan=plan, delight=False, prefilter=False)
    after = build_face_texture(photo, rig.p_ref, rig, plan=plan, prefilter=False)
    assert after.delight["applied"] and after.delight["r2"] > 0.8
    assert r2_of(before.image, plan) > 0.5          # the light is in the texture
    assert r2_of(after.image, plan) < 0.15          # and out of it
    core = plan.mask > 0.95
    mb, ma = before.image[core].mean(0), after.image[core].mean(0)
    assert np.abs(ma - mb).max() < 0.06 * mb.max()  # the face's mean colour is kept


def test_a_flat_lit_face_is_left_alone(setup):
    from avatarbooth.nodes.texture_builder.stage import build_face_texture

    rig, plan = setup
    photo = lit_layout_face(plan, light=(0.0, 0.0, 0.0, 0.9))
    photo = np.clip(photo.astype(np.int16) + np.random.default_rng(2).integers(-6, 7, photo.shape), 0, 255).astype(np.uint8)
    res = build_face_texture(photo, rig.p_ref, rig, plan=plan, prefilter=False)
    assert not res.delight["applied"]
