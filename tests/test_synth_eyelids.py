"""The synthetic subject's upper lids over the pupil (avatarbooth/synth/eyelids.py)."""
from types import SimpleNamespace

import numpy as np

from avatarbooth.synth.eyelids import mrd1_mm, ray_hits


def _lid(bottom_mm: float) -> np.ndarray:
    """Two triangles of a flat 'lid' 2 mm in front of the eye (z = 14 mm), from bottom_mm up."""
    b, t, z = bottom_mm * 1e-3, 0.02, 0.014
    quad = np.array([[-0.02, b, z], [0.02, b, z], [0.02, t, z], [-0.02, t, z]])
    return np.array([[quad[0], quad[1], quad[2]], [quad[0], quad[2], quad[3]]])


def test_ray_hits_crosses_only_between_the_ends():
    tris = _lid(0.0)
    o = np.array([[0.0, 0.005, 0.0], [0.0, -0.005, 0.0], [0.0, 0.005, 0.02]])
    t = np.array([[0.0, 0.005, 2.0], [0.0, -0.005, 2.0], [0.0, 0.005, 2.0]])
    assert ray_hits(o, t, tris).tolist() == [True, False, False]


def test_mrd1_is_the_lid_margin_height_over_the_pupil():
    centre = np.zeros(3)
    pupil = np.array([0.0, 0.0, 0.012])
    cams = [SimpleNamespace(center=np.array([0.0, 0.0, 2.0]))]
    m = mrd1_mm(centre, pupil, np.array([0.0, 1.0, 0.0]), cams, _lid(3.0))
    # a point s above the pupil on the 12 mm sphere sits at height 12 sin(s/12) ≈ s (mm)
    assert 2.9 <= m <= 3.3
    assert mrd1_mm(centre, pupil, np.array([0.0, 1.0, 0.0]), cams, _lid(-1.0)) == 0.0
