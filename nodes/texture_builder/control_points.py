"""Control points of the face warp (paper §5.1, Fig. 9): the 68 landmarks plus two points
inserted between consecutive landmarks along each facial contour, 178 in all."""
from __future__ import annotations

import numpy as np

from .errors import TextureError

#: iBUG contours that get auxiliary points: (first, last, closed). The inner lip (60–67) gets none.
CONTOURS: tuple[tuple[int, int, bool], ...] = (
    (0, 16, False),    # jaw
    (17, 21, False),   # subject's right brow
    (22, 26, False),   # subject's left brow
    (27, 30, False),   # nose bridge
    (31, 35, False),   # lower nose
    (36, 41, True),    # subject's right eye
    (42, 47, True),    # subject's left eye
    (48, 59, True),    # outer lip
)


#: points inserted between two consecutive landmarks
INSERTED_PER_SEGMENT = 2


def _contour_segments() -> np.ndarray:
    """(S, 2) int: the landmark index pairs (a, b) of every contour segment, in contour order."""
    segments = []
    for first, last, closed in CONTOURS:
        idx = list(range(first, last + 1))
        if closed:
            idx.append(first)
        segments.extend(zip(idx[:-1], idx[1:]))
    return np.asarray(segments, dtype=int)


SEGMENTS = _contour_segments()


#: 68 + 2 · 55 = 178 control points
N_CONTROL_POINTS = 68 + INSERTED_PER_SEGMENT * len(SEGMENTS)


def augmented_control_points(landmarks: np.ndarray) -> np.ndarray:
    """The paper's 178 control points (§5.1, Fig. 9): the 68 landmarks, then two points on the
    line between every pair of consecutive landmarks of the jaw, brows, nose bridge, lower nose,
    eyes (closed) and outer lip (closed), at 1/3 and 2/3.

    landmarks: (68, 2) pixels, iBUG order. Returns (178, 2) float64 in the same pixels; rows
    0–67 are the landmarks, then segment by segment in :data:`SEGMENTS` order.
    """
    lm = np.asarray(landmarks, dtype=np.float64)
    if lm.shape[-2:] != (68, 2) and lm.shape[-2:] != (68, 3):
        raise TextureError(f"landmarks must be (68, 2), got shape {lm.shape}")
    lm = lm[..., :2]
    a, b = lm[SEGMENTS[:, 0]], lm[SEGMENTS[:, 1]]
    t = np.arange(1, INSERTED_PER_SEGMENT + 1) / (INSERTED_PER_SEGMENT + 1)  # 1/3, 2/3
    inserted = a[:, None, :] + t[None, :, None] * (b - a)[:, None, :]        # (S, 2, 2)
    return np.concatenate([lm, inserted.reshape(-1, 2)], axis=0)
