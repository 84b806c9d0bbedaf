"""Which texture layout is used (§4.1): the rig's, or a stand-in layout (p_ref = a mean face
shape, flat I_ref, elliptical I_mask) for tests and benchmarks without assets/rig/."""
from __future__ import annotations

import numpy as np

from .errors import TextureError

#: mean iBUG-68 shape of 31 frontal faces (30 London set + the astronaut, dlib, Procrustes-aligned,
#: mirror-symmetrised), scaled to a 640 px jaw width and centred in a 1024² layout
MEAN_SHAPE_1024 = np.array([
    [192.0, 381.8], [198.8, 465.5], [211.4, 546.8], [225.8, 628.3], [249.7, 705.9], [292.9, 772.0],
    [354.9, 824.7], [428.1, 862.1], [512.0, 873.3], [595.9, 862.1], [669.1, 824.7], [731.1, 772.0],
    [774.3, 705.9], [798.2, 628.3], [812.6, 546.8], [825.2, 465.5], [832.0, 381.8], [243.9, 310.1],
    [280.7, 264.3], [339.1, 246.7], [399.7, 253.4], [457.8, 275.0], [566.2, 275.0], [624.3, 253.4],
    [684.9, 246.7], [743.3, 264.3], [780.1, 310.1], [512.0, 341.9], [512.0, 393.2], [512.0, 443.1],
    [512.0, 495.0], [453.6, 543.5], [481.8, 552.6], [512.0, 559.8], [542.2, 552.6], [570.4, 543.5],
    [314.5, 363.0], [348.1, 338.1], [391.9, 338.4], [429.9, 366.4], [390.0, 377.2], [346.6, 378.8],
    [594.1, 366.4], [632.1, 338.4], [675.9, 338.1], [709.5, 363.0], [677.4, 378.8], [634.0, 377.2],
    [396.7, 660.1], [440.5, 633.9], [481.3, 619.5], [512.0, 627.8], [542.7, 619.5], [583.5, 633.9],
    [627.3, 660.1], [584.3, 685.4], [544.5, 695.7], [512.0, 698.3], [479.5, 695.7], [439.7, 685.4],
    [417.4, 659.9], [480.8, 651.1], [512.0, 653.3], [543.2, 651.1], [606.6, 659.9], [543.1, 654.3],
    [512.0, 657.6], [480.9, 654.3]])


class StandInRig:
    """A stand-in for the rig's texture API (benchmarks and tests without assets/rig/): p_ref =
    :data:`MEAN_SHAPE_1024`, a flat skin-coloured I_ref and a feathered elliptical mask from the
    jaw up over the forehead."""

    face_texture_size = 1024
    version = "stand-in"

    def __init__(self, colour_bgr=(150, 170, 205)):
        import cv2

        S = self.face_texture_size
        self.p_ref = MEAN_SHAPE_1024.copy()
        self._ref = np.empty((S, S, 3), np.uint8)
        self._ref[:] = np.asarray(colour_bgr, np.uint8)
        m = np.zeros((S, S), np.float32)
        p = self.p_ref
        cx = (p[0, 0] + p[16, 0]) / 2
        top = p[19, 1] - 0.45 * (p[8, 1] - p[27, 1])
        cy, ay = (top + p[8, 1]) / 2, (p[8, 1] - top) / 2
        ax = (p[16, 0] - p[0, 0]) / 2 * 1.0
        cv2.ellipse(m, (int(cx), int(cy)), (int(ax), int(ay)), 0, 0, 360, 1.0, -1)
        self._mask = cv2.GaussianBlur(m, (0, 0), 12)

    def reference_texture(self) -> np.ndarray:
        return self._ref.copy()

    def face_mask(self) -> np.ndarray:
        return self._mask.copy()


def load_texture_rig(name: str | None = None):
    """The rig whose texture layout is used: ``avatarbooth.rig.load_rig()``, or the
    :class:`StandInRig` when ``name == "stand-in"`` (tests, benchmarks without assets)."""
    if name == "stand-in":
        return StandInRig()
    try:
        from avatarbooth.rig import load_rig
    except ImportError as exc:
        raise TextureError(f"the rig package is not available ({exc}) — build the rig (avatarbooth rig build) "
                           "or pass --stand-in-rig") from exc
    return load_rig()
