"""The texture_builder node: FaceLandmarks -> FaceTexture (paper §5.1)."""
from __future__ import annotations

import numpy as np

from avatarbooth.rig.helmet import helmet_on
from avatarbooth.runtime import Node, StageFailure
from .control_points import SEGMENTS
from .errors import TextureError
from .hair import NO_HAIR, photo_hair
from .layout import load_texture_rig
from .plan import texture_plan
from .stage import build_face_texture


#: launch parameters passed on to build_face_texture
OPTION_KEYS = ("kind", "grid_step", "alpha", "remove_highlights", "skin_blend",
               "highlight_min_value", "highlight_min_contrast")


class TextureBuilder(Node):
    """FaceLandmarks → FaceTexture: :func:`build_face_texture` on the best camera's face crop.

    Params: the :data:`OPTION_KEYS` of :func:`build_face_texture`, ``projection`` (default true: the
    texels the best camera sees take its photo by projection onto the head registered to the
    triangulated landmarks, projection.py; false: the paper's landmark warp alone), and ``helmet`` (default true,
    the exporter's setting; a capture's overrides may carry ``helmet``): the hair, eyebrow and
    iris colours are measured in the photo only for a bare head."""

    name = "texture_builder"
    inputs = ["FaceLandmarks"]
    outputs = ["FaceTexture"]
    #: the face crop is read (warped, sampled), never written: the large arrays arrive as read-only views of the bus's frames
    array_views = True

    def setup(self):
        self.rig = load_texture_rig()
        # the exporter's helmet setting (the launch files share it): with the helmet on, the
        # avatar draws no hair, so the photo's hair is not measured
        self.helmet = self.params.get("helmet", True)
        self.opts = {k: self.params[k] for k in OPTION_KEYS if k in self.params}
        # the texels the best camera sees take its photo by projection onto the head (projection.py)
        self.projection = bool(self.params.get("projection", True))
        self.plan = texture_plan(self.rig, self.opts.get("kind", "affine"), self.opts.get("grid_step", 8),
                                 self.opts.get("alpha", 1.0))
        # warm-up on a drawn face so the first capture does not pay for first-touch allocations
        crop, pts = _drawn_face(self.rig.p_ref)
        build_face_texture(crop, pts, self.rig, plan=self.plan)

    def process(self, inputs, ctx):
        from avatarbooth.messages import FaceTexture

        lm = inputs["FaceLandmarks"]
        if (ctx.overrides or {}).get("generic_face"):  # paper §7: the generic face for this subject
            image, tone, timings = self.plan.reference.copy(), self.plan.reference_tone, {"texture": 0.0}
        else:
            try:
                res = build_face_texture(np.asarray(lm.crop), np.asarray(lm.crop_points), self.rig, plan=self.plan,
                                         projection=_projection_inputs(lm, self.projection, self.rig),
                                         **{k: v for k, v in self.opts.items() if k not in ("kind", "grid_step", "alpha")})
            except TextureError as exc:
                raise StageFailure(f"face texture ({lm.best_camera}): {exc}") from exc
            image, tone, timings = res.image, res.skin_tone, dict(res.timings_ms)
        hair = dict(NO_HAIR) if helmet_on(self.helmet, ctx.overrides) else photo_hair(lm, timings)
        # the pixels travel as one frame: the exporter encodes the glb's image from them once (a PNG
        # here cost an encode and, in the exporter, a decode of the same pixels)
        return [FaceTexture(image=np.ascontiguousarray(image, np.uint8), camera=str(lm.best_camera), size=int(image.shape[0]),
                            skin_tone=[float(x) for x in tone], **hair,
                            timings_ms={k: round(float(v), 3) for k, v in timings.items()})]


def _projection_inputs(lm, enabled: bool, rig=None) -> dict | None:
    """The texture by projection's inputs from FaceLandmarks (projection.py): the best camera of
    its calibration, the triangulated landmarks, the crop's photo px -> crop px map and, with the
    ``rig``, the face weights fitted to those landmarks; None when off or the message lacks them."""
    if not enabled or lm.calibration is None or len(lm.landmarks_3d) != 68:
        return None
    from avatarbooth.cameras import Calibration, CalibrationError

    try:
        cal = lm.calibration if isinstance(lm.calibration, Calibration) else Calibration.from_dict(lm.calibration)
    except CalibrationError:
        return None
    camera = cal.c1 if lm.best_camera == "c1" else cal.c2
    q = np.asarray(lm.landmarks_3d, np.float64)
    weights = offsets = None
    if rig is not None:
        # the face's shape (§5.2's fit of the same landmarks, 8–14 ms with its robust rounds; the
        # face fitter makes the same one in parallel): the projection's head then has the
        # subject's proportions (without the robust rounds: 5 ms, and on 20 London captures d
        # 0.474 and 20/20, but 18 instead of 19/20 verified on the 10 other faces)
        from avatarbooth.nodes.face_fitter.fit import fit_face_shape

        try:
            fit = fit_face_shape(q, rig, detector=lm.backend)
            weights, offsets = fit.weights, fit.landmark_offsets
        except ValueError:
            pass   # landmarks no fit takes: the mid head's proportions
    return {"camera": camera, "landmarks_3d": q, "photo_to_crop": lm.photo_to_crop, "weights": weights,
            "landmark_offsets": offsets}


def _drawn_face(p_ref: np.ndarray, size: int = 400) -> tuple[np.ndarray, np.ndarray]:
    """A flat skin-coloured (size, size, 3) uint8 BGR crop with the contours of the layout's
    landmarks ``p_ref`` (68, 2) drawn in, the jaw half the crop wide, and those points (68, 2)
    crop px (a warm-up face, and a face of known landmarks for the tests)."""
    import cv2

    p_ref = np.asarray(p_ref, np.float64)
    centre = (p_ref.min(0) + p_ref.max(0)) / 2
    pts = (p_ref - centre) * (0.5 * size / (p_ref[16, 0] - p_ref[0, 0])) + size / 2
    img = np.full((size, size, 3), (120, 150, 200), np.uint8)
    for a, b in SEGMENTS:
        cv2.line(img, tuple(np.round(pts[a]).astype(int)), tuple(np.round(pts[b]).astype(int)), (40, 50, 70), 2)
    return img, pts

