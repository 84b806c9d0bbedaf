"""The face texture by projection (nodes/texture_builder/projection.py): the texels the best camera
sees take the photo at their own point of the registered head; the inner landmarks still land on
the photo's; texels turned away or hidden keep the landmark warp."""
from __future__ import annotations

import numpy as np
import pytest


@pytest.fixture(scope="module")
def plan():
    from avatarbooth.nodes.texture_builder.plan import texture_plan
    from avatarbooth.rig import load_rig

    return texture_plan(load_rig())


def test_register_similarity_recovers_a_known_similarity():
    from avatarbooth.nodes.texture_builder.projection import register_similarity

    rng = np.random.default_rng(3)
    src = rng.normal(size=(40, 3)) * 0.05
    a = 0.3
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    dst = 1.07 * src @ R.T + np.array([0.02, 1.6, 0.1])
    s, R2, t = register_similarity(src, dst)
    assert s == pytest.approx(1.07, abs=1e-9)
    assert np.allclose(R2, R, atol=1e-9) and np.allclose(t, [0.02, 1.6, 0.1], atol=1e-9)


def test_texels_turned_away_or_hidden_keep_the_warp():
    from avatarbooth.nodes.texture_builder.projection import projection_weight

    cam = np.array([0.0, 0.0, 2.0])
    pts = np.array([[0.0, 0.0, 0.1], [0.05, 0.0, 0.0], [0.0, 0.0, 0.05], [0.3, 0.0, 0.1]])
    nrm = np.array([[0, 0, 1.0], [1.0, 0, 0], [0, 0, 1.0], [0, 0, 1.0]])   # facing, edge-on, facing, facing
    depth = 2.0 - pts[:, 2]
    uv = np.array([[100.0, 100.0], [300.0, 100.0], [101.0, 101.0], [900.0, 100.0]])  # 2 lies behind 0
    w = projection_weight(pts, nrm, cam, depth, uv)
    assert w[0] == pytest.approx(1.0) and w[3] > 0.99
    assert w[1] == 0.0            # the camera sees it edge-on
    assert w[2] == 0.0            # 5 cm behind the surface seen at its pixel


def test_seen_texels_take_the_photo_at_their_own_point_and_the_inner_landmarks_land(plan):
    """A perfect capture: the mid head itself, turned and placed in front of the station's c1 at
    its own size, its landmarks where the detector fires on it. The projection's map is then the
    camera's projection of each texel's head point (the landmark warp's is not: 3-D perspective
    and the detector's offsets), and the inner landmarks' texels map onto the photo's landmarks."""
    from avatarbooth.nodes.landmark_detector.bench import station_calibration
    from avatarbooth.nodes.texture_builder.control_points import augmented_control_points
    from avatarbooth.nodes.texture_builder.projection import projection_grid_map
    from avatarbooth.nodes.texture_builder.warp import warp_map

    surf = plan.surface
    assert surf is not None
    cam = station_calibration().c1
    a = np.radians(4.0)
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    centre = np.nanmean(surf.points.reshape(-1, 3), axis=0)
    t = np.array([0.0, 1.65, 0.0]) - centre @ R.T
    q3 = surf.landmarks @ R.T + t
    offset = cam.project(q3).min(0) - 300.0          # a crop round the face
    to_crop = lambda x: np.asarray(x, np.float64) - offset  # noqa: E731
    crop_points = to_crop(cam.project(q3))
    grid_map, weight, info = projection_grid_map(surf, q3, cam, to_crop, crop_points)
    assert info["rms_mm"] < 0.01 and info["residual_px"] < 0.01 and info["scale"] == pytest.approx(1.0, abs=1e-6)
    seen = (weight > 0.999) & (plan.mask_grid > 0.5)
    assert seen.sum() > 0.35 * (plan.mask_grid > 0.5).sum()
    # nothing is taken from beyond the photo's jaw contour (hair, ears, the background behind
    # the cheek): a face narrower in the photo than the head leaves its sides to the warp
    import cv2

    narrow = crop_points.copy()
    c = narrow[:17].mean(0)
    narrow[:17] = c + 0.8 * (narrow[:17] - c)
    gm_narrow, w_narrow, _ = projection_grid_map(surf, q3, cam, to_crop, narrow)
    hull = cv2.convexHull(np.concatenate([narrow[:17], [[narrow[16, 0], -1e4], [narrow[0, 0], -1e4]]]).astype(np.float32))
    taken = gm_narrow[w_narrow > 0.5]
    assert len(taken) > 0.2 * (plan.mask_grid > 0.5).sum() and (w_narrow < weight - 0.5).sum() > 50
    assert all(cv2.pointPolygonTest(hull, (float(x), float(y)), False) >= 0 for x, y in taken)
    P = surf.points[seen]
    want = to_crop(cam.project(P @ R.T + t))
    assert np.max(np.linalg.norm(grid_map[seen] - want, axis=1)) < 0.01
    # the landmark warp alone puts much of the face elsewhere (px)
    mls, _ = warp_map(plan, augmented_control_points(crop_points))
    assert np.percentile(np.linalg.norm(mls[seen] - want, axis=1), 90) > 3.0
    # the fit's landmark offsets move the head as the exporter's spread moves the avatar: a
    # mouth corner 6 mm farther out moves the texels about its layout point, not the eyes'
    off = np.zeros((68, 2))
    off[48] = [-0.006, 0.0]
    gm2, _, _ = projection_grid_map(surf, q3, cam, to_crop, crop_points, landmark_offsets=off)
    d = np.linalg.norm(gm2 - grid_map, axis=-1)
    iy, ix = np.unravel_index(np.argmax(d), d.shape)
    assert np.linalg.norm(plan.grid[iy, ix] - plan.p_ref[48]) < 4 * plan.grid_step and d.max() > 3.0
    near_eye = np.linalg.norm(plan.grid - plan.p_ref[36:48].mean(0), axis=-1) < 2 * plan.grid_step
    assert d[near_eye & seen].max() < 0.1 * d.max()


def test_landmarks_far_from_the_head_leave_the_warp_alone(plan):
    """Triangulated landmarks that no head matches (a wrong calibration: all 68 on a line far off)
    give no projection weight, not a huge z-buffer or an exception."""
    from avatarbooth.nodes.landmark_detector.bench import station_calibration
    from avatarbooth.nodes.texture_builder.projection import projection_grid_map

    cam = station_calibration().c1
    q3 = np.c_[np.linspace(-50, 50, 68), np.full(68, 1.6), np.full(68, 1.99)]   # 1 cm before the lens, 100 m wide
    crop_points = np.c_[np.linspace(100, 400, 68), np.linspace(100, 500, 68)]
    _, weight, _ = projection_grid_map(plan.surface, q3, cam, lambda x: np.asarray(x, np.float64), crop_points)
    assert np.all(np.isfinite(weight)) and float(weight.max()) < 1e-6


def test_the_fitted_shape_moves_the_projections_head(plan, template_rig):
    """With the face weights the projection's head has the subject's proportions: the mid weights
    give the mid head's map exactly; a longer chin moves the chin's texels and leaves the eyes'."""
    from avatarbooth.nodes.landmark_detector.bench import station_calibration
    from avatarbooth.nodes.texture_builder.projection import projection_grid_map

    surf = plan.surface
    assert surf.deltas is not None and surf.deltas.shape[0] == len(template_rig.face_names)
    cam = station_calibration().c1
    centre = np.nanmean(surf.points.reshape(-1, 3), axis=0)
    t = np.array([0.0, 1.65, 0.0]) - centre
    q3 = surf.landmarks + t
    offset = cam.project(q3).min(0) - 300.0
    to_crop = lambda x: np.asarray(x, np.float64) - offset  # noqa: E731
    crop_points = to_crop(cam.project(q3))
    mid, _, _ = projection_grid_map(surf, q3, cam, to_crop, crop_points)
    same, _, _ = projection_grid_map(surf, q3, cam, to_crop, crop_points, np.full(len(template_rig.face_names), 0.5))
    assert np.allclose(same, mid, atol=1e-4)
    w = np.full(len(template_rig.face_names), 0.5)
    w[list(template_rig.face_names).index("chin_height")] = 1.0
    chin, _, _ = projection_grid_map(surf, q3, cam, to_crop, crop_points, w)
    moved = np.linalg.norm(chin - mid, axis=-1)
    def at(k):
        g = np.linalg.norm(plan.grid - plan.p_ref[k], axis=-1)
        return moved[np.unravel_index(np.argmin(g), g.shape)]
    assert at(8) > 2.0 * at(37) and at(8) > 1.0   # crop px: the chin's texels move, the eye's less
