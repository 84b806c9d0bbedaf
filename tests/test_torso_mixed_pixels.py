"""Torso widths with the sensor's mixed pixels at the silhouette (nodes/body_fitter/torso.py)."""
import numpy as np

from avatarbooth.nodes.body_fitter.segmentation import row_largest_segments
from avatarbooth.nodes.body_fitter.torso import mixed_pixel_coverage, row_widths_with_mixed_edges


def test_coverage_inverts_the_mixed_pixel_depth():
    d_sub, wall = 1.9, 3.4
    t = np.array([0.0, 0.25, 0.5, 1.0])
    z = t * d_sub + (1 - t) * wall
    c = mixed_pixel_coverage(z, np.full(4, wall), d_sub)
    assert np.allclose(c, t, atol=1e-9)
    # no reading, or no plate behind: no coverage
    assert mixed_pixel_coverage(np.array([0.0]), np.array([wall]), d_sub)[0] == 0.0
    assert mixed_pixel_coverage(np.array([2.5]), np.array([0.0]), d_sub)[0] == 0.0


def test_row_width_counts_the_edge_band_by_its_coverage():
    # a 20.6 px wide subject from column 10.0 to 30.6 in a 40 px row: pixel 30 is 60 % covered
    true_w = 20.6
    rng = np.random.default_rng(1)
    d_sub, wall = 1.9, 3.4
    z = np.full(40, wall)
    z[10:30] = d_sub
    z[30] = 0.6 * d_sub + 0.4 * wall
    # the sensor mixes a band of 2 px each side with a random share (inside and outside)
    band = [8, 9, 10, 11, 28, 29, 31, 32]
    cover_true = np.clip(np.arange(40) - 10 + 1, 0, 1) * np.clip(30.6 - np.arange(40), 0, 1)
    widths, plain = [], []
    for _ in range(400):
        zz = z.copy()
        for j in band:
            s = rng.random()
            fg, bg = d_sub, wall
            zz[j] = s * fg + (1 - s) * bg if rng.random() < 0.8 else (d_sub if cover_true[j] > 0.5 else wall)
        core = np.abs(zz - d_sub) < 0.25
        cover = np.where(core, 1.0, mixed_pixel_coverage(zz, np.full(40, wall), d_sub))
        widths.append(row_widths_with_mixed_edges(core[None], cover[None], 5)[0])
        plain.append(row_largest_segments(core[None])[0])
    assert abs(np.mean(widths) - true_w) < 0.3     # unbiased over the sensor's draws
    assert np.mean(plain) < true_w - 1.0                     # leaving the mixed pixels out is short


def test_noise_free_depth_gives_the_run_itself():
    core = np.zeros((1, 30), bool)
    core[0, 5:25] = True
    cover = core.astype(float)
    assert row_widths_with_mixed_edges(core, cover, 5)[0] == 20.0
