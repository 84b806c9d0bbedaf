"""The skin-tone grouping of the landmark evaluation (ITA° of the cheeks, Chardon et al. 1991)."""
from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from avatarbooth.nodes.landmark_detector.skin_tone import cheek_ita_deg, ita_group


def _face_points(w: int = 400, h: int = 400) -> np.ndarray:
    rng = np.random.default_rng(3)
    pts = rng.uniform(120, 280, size=(68, 2))
    pts[36], pts[45] = (130, 180), (270, 180)
    return pts


def _bgr_of_lab(L: float, a: float, b: float, size: int = 400) -> np.ndarray:
    lab = np.full((size, size, 3), (L, a, b), np.float32)
    return np.clip(cv2.cvtColor(lab, cv2.COLOR_LAB2BGR) * 255 + 0.5, 0, 255).astype(np.uint8)


@pytest.mark.parametrize("L, b, group", [(75, 10, "very light"), (70, 20, "light"), (62, 20, "intermediate"),
                                         (55, 18, "tan"), (45, 20, "brown"), (30, 15, "dark")])
def test_ita_of_a_uniform_skin_is_chardons_angle_and_group(L, b, group):
    ita = cheek_ita_deg(_bgr_of_lab(L, 12, b), _face_points())
    assert ita == pytest.approx(math.degrees(math.atan((L - 50) / b)), abs=1.5)
    assert ita_group(ita) == group


def test_a_grey_photo_and_bad_input_have_no_skin_tone():
    grey = np.full((400, 400, 3), 128, np.uint8)
    assert cheek_ita_deg(grey, _face_points()) is None
    assert cheek_ita_deg(grey[..., 0], _face_points()) is None
    assert cheek_ita_deg(_bgr_of_lab(60, 10, 20), np.zeros((5, 2))) is None
    assert ita_group(None) is None


def test_only_the_cheeks_are_read():
    """Skin at the cheeks, a dark frame everywhere else (hair, background): the cheeks' tone."""
    pts = _face_points()
    img = _bgr_of_lab(20, 0, 2)
    skin = _bgr_of_lab(70, 12, 20)
    r = int(0.08 * 140) + 2
    for idx in ((1, 2, 31, 41), (15, 14, 35, 46)):
        cx, cy = pts[list(idx)].mean(axis=0).astype(int)
        img[cy - r:cy + r + 1, cx - r:cx + r + 1] = skin[cy - r:cy + r + 1, cx - r:cx + r + 1]
    assert ita_group(cheek_ita_deg(img, pts)) == "light"
