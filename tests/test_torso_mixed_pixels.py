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


def _row_widths_one_row_at_a_time(core, coverage, band_px):
    """The definition of row_widths_with_mixed_edges, pixel by pixel (its docstring)."""
    out = np.zeros(core.shape[0])
    for r, row in enumerate(core):
        if not row.any():
            continue
        edges = np.flatnonzero(np.diff(np.concatenate([[0], row.astype(np.int8), [0]])))
        starts, ends = edges[0::2], edges[1::2]
        k = int(np.argmax(ends - starts))
        s0, e0 = int(starts[k]), int(ends[k])
        width = float(e0 - s0)
        for step, start in ((-1, s0 - 1), (1, e0)):
            for j in range(start, start + step * band_px, step):
                if j < 0 or j >= len(row):
                    break
                ahead = row[j:j + 3] if step > 0 else row[max(0, j - 2):j + 1]
                if len(ahead) == 3 and ahead.all():
                    break
                width += float(coverage[r, j])
        out[r] = width
    return out


def test_the_vectorised_row_widths_follow_the_definition():
    rng = np.random.default_rng(0)
    for _ in range(200):
        h, w = int(rng.integers(1, 20)), int(rng.integers(1, 50))
        core = rng.random((h, w)) < rng.uniform(0.2, 0.95)
        cover = np.where(core, 1.0, rng.random((h, w)) * (rng.random((h, w)) < 0.5))
        for band in (0, 2, 5):
            assert np.array_equal(row_widths_with_mixed_edges(core, cover, band),
                                  _row_widths_one_row_at_a_time(core, cover, band))
