"""The Kinect v2 / Azure Kinect class depth-sensor model of the synthesizer."""
import numpy as np

from avatarbooth.synth.depth_noise import flying_band, hole_mask, multipath_bias, tilted_camera
from avatarbooth.synth.station import station_calibration


def test_holes_lie_on_the_subject():
    where = np.zeros((100, 100), bool)
    where[30:70, 30:70] = True
    h = hole_mask(where.shape, where, np.random.default_rng(1), 6)
    assert 6 * 12 < h.sum() < 6 * 220
    ys, xs = np.nonzero(h)
    assert ys.min() >= 30 - 8 and ys.max() < 70 + 8 and xs.min() >= 30 - 8


def test_flying_pixels_mix_fore_and_background_at_the_edge():
    scene = np.full((60, 60), 3.0)
    mask = np.zeros((60, 60), bool)
    mask[20:40, 20:40] = True
    scene[mask] = 2.0
    out = flying_band(scene, mask, np.random.default_rng(2), 2, 1.0)
    mixed = (out > 2.0) & (out < 3.0)
    assert mixed.any() and not mixed[25:35, 25:35].any() and not mixed[:10].any()


def test_multipath_near_the_corner_and_the_tilted_floor():
    from avatarbooth.synth.depth import plate_depth

    cam = station_calibration(None).depth
    wall_z = -1.5
    plate = plate_depth(cam, wall_z)
    b = multipath_bias(plate, cam, wall_z, 0.02)
    assert 0 <= b.min() and b.max() <= 0.02 and b.max() > 0.01
    seen, (pitch, roll) = tilted_camera(cam, np.random.default_rng(3), 2.0)
    assert abs(pitch) <= 2 and abs(roll) <= 2
    R = seen.R @ cam.R.T
    assert np.degrees(np.arccos((np.trace(R) - 1) / 2)) < 2.9
    assert np.allclose(seen.t, cam.t) and np.allclose(seen.K, cam.K)
