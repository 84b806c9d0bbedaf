"""The crown's sub-pixel edge from mixed pixels (nodes/body_fitter/crown.py)."""
import numpy as np

from avatarbooth.nodes.body_fitter.crown import column_edge_rows, crown_edge


def _head_top(edge_row: float, apex_col: float, curvature: float, z_head=1.95, z_wall=3.3, shape=(60, 80)):
    """Depth (metres) of a head whose upper edge is the parabola edge_row + curvature·(u − apex)²
    before a wall; the pixels straddling the edge read the footprint-weighted mix."""
    rows, cols = np.mgrid[0:shape[0], 0:shape[1]].astype(np.float64)
    edge = edge_row + curvature * (cols - apex_col) ** 2
    cover = np.clip(rows + 0.5 - edge, 0.0, 1.0)
    depth = cover * z_head + (1 - cover) * z_wall
    return depth, np.full(shape, z_wall)


def test_each_column_edge_is_found_to_a_fraction_of_a_pixel():
    depth, plate = _head_top(20.3, 40.0, 0.0)
    e = column_edge_rows(depth[10:40], plate[10:40], np.full(80, 1.95)) + 10
    assert np.allclose(e, 20.3, atol=1e-6)
    depth[15, 5] = 0.0   # a missing reading above the head: that column is not used
    e = column_edge_rows(depth[10:40], plate[10:40], np.full(80, 1.95)) + 10
    assert np.isnan(e[5]) and np.isfinite(e[6])


def test_the_crown_is_the_apex_of_the_columns_edges():
    depth, plate = _head_top(21.7, 43.2, 0.03)
    crown = crown_edge(depth, plate, top_row=22, centre_col=43.2, head_z=1.95, px_per_m=190.0, half_width_m=0.05)
    assert crown.n_columns >= 15
    assert abs(crown.row - 21.7) < 0.05 and crown.col == 43.2
    # the silhouette's centre column a pixel off the apex moves the crown by a fraction of a pixel
    off = crown_edge(depth, plate, top_row=22, centre_col=42.2, head_z=1.95, px_per_m=190.0, half_width_m=0.05)
    assert abs(off.row - 21.7) < 0.1


def test_columns_on_one_side_only_do_not_lift_the_crown_above_the_head():
    """A hole above the crown can leave usable columns on one side of the head only; the apex
    stays on the head's centre column instead of being extrapolated from one flank."""
    depth, plate = _head_top(21.4, 40.0, 0.03)
    depth[19, 40:46] = 0.0   # missing readings above the crown: those columns are not usable
    e = column_edge_rows(depth[14:40], plate[14:40], np.full(80, 1.95)) + 14
    assert np.isnan(e[40:46]).all()
    crown = crown_edge(depth, plate, top_row=21, centre_col=40.0, head_z=1.95, px_per_m=190.0)
    assert crown.n_columns == 5 and abs(crown.row - 21.4) < 0.05
    # weak mixes above the remaining columns tilt their edges; the apex does not run off with them
    depth[20, 35:40] = 3.3 - np.array([0.05, 0.3, 0.1, 0.25, 0.0]) * (3.3 - 1.95)
    crown = crown_edge(depth, plate, top_row=20, centre_col=40.0, head_z=1.95, px_per_m=190.0)
    assert abs(crown.row - 21.4) < 0.3


def test_stray_mixed_pixels_above_the_head_do_not_raise_the_crown():
    rng = np.random.default_rng(3)
    depth, plate = _head_top(21.4, 40.0, 0.03)
    # flying pixels: two rows above the head hold random mixes in a few columns
    for u in rng.choice(np.arange(31, 50), 4, replace=False):
        depth[18, u] = 1.95 + rng.uniform(0.3, 0.9) * (3.3 - 1.95)
    first_row = int(np.flatnonzero((depth < 3.3 - 0.05).any(axis=1))[0])
    assert first_row == 18      # what the first row with a reading near the head would say
    crown = crown_edge(depth, plate, top_row=first_row, centre_col=40.0, head_z=1.95, px_per_m=190.0)
    assert abs(crown.row - 21.4) < 0.2
