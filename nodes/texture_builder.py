"""Face texture generation: the subject's face warped into the rig's texture layout (paper §5.1).

The best camera's face crop is warped onto the rig's 1024² reference face texture ``I_ref``
(§4.1, Fig. 4) by moving-least-squares image deformation (Schaefer et al. 2006, the paper's
[44]) driven by 178 control points: the 68 landmarks plus two points inserted between
consecutive landmarks along each facial contour (§5.1, Fig. 9). The warped face is composited
into ``I_ref`` through the artist mask ``I_mask`` (Eq. 1), and the specular highlights of the
lighting rig are inpainted out of the eyes (Fig. 10). Beyond the paper (its Fig. 16): outside
the mask, ``I_ref``'s skin is recoloured toward the subject's own skin tone sampled from the
cheeks and forehead, so a head without a helmet shows no seam of a foreign skin. Two more
deviations, both in :func:`build_texture_plan`: the eye openings of p_ref are added to I_mask
(the eyes must come from the photo even where the head mesh has holes for them), and I_mask is
limited to the face region bounded by the jaw contour (:func:`face_region_mask`), because beyond
it the photo shows hair, ears or background.

Direction of the warp: for every texture pixel we need the position in the crop it samples, so
MLS is solved with control points ``p = p_ref`` (texture pixels) and ``q`` = the crop's
points, evaluated at texture positions ``v``; the result is a backward map for ``cv2.remap``.
With ``p`` fixed by the rig, every MLS variant used here is linear in ``q`` (affine,
similarity) or a normalisation of a linear function of ``q`` (rigid), so the weights, moment
matrices and their inverses at the grid points are folded once per rig into one matrix
(:class:`MLSOperator`); per capture the warp is a matrix product with ``q``.

Stage function (docs/CONTRACTS.md): ``build_face_texture(crop, crop_points, rig, **opts)``.
Commands: ``avatarbooth texture``, ``avatarbooth bench-texture``, ``avatarbooth eval-texture``.

Layout: the node class (:class:`TextureBuilder`) lives here; the stage's code is in the
``avatarbooth.nodes.texture`` package, one concept per module — ``control_points`` (Fig. 9),
``mls`` (Schaefer et al.), ``grid`` and ``warp`` (the fast grid warp), ``plan`` (per-rig
precomputation), ``checks`` (input checks), ``skin`` (Fig. 16 tone), ``composite`` (Eq. 1),
``highlights`` (Fig. 10), ``stage`` (:func:`build_face_texture`), ``png``, ``layout`` (rig or
stand-in), ``debug``, ``evaluation``, ``commands``. Every name is re-exported here, so
``avatarbooth.nodes.texture_builder.X`` keeps working.
"""
from __future__ import annotations

import time

import numpy as np

try:  # the runtime is built by another part; keep this module importable without it
    from avatarbooth.runtime import Node, StageFailure
except ImportError:  # pragma: no cover - only while the runtime is missing
    class Node:  # type: ignore[no-redef]
        """Stand-in until avatarbooth.runtime exists."""

    class StageFailure(RuntimeError):  # type: ignore[no-redef]
        pass

# the stage, one concept per module (re-exported: avatarbooth.nodes.texture_builder.X keeps working)
from .texture.errors import TextureError  # noqa: F401
from .texture.control_points import (  # noqa: F401
    CONTOURS,
    INSERTED_PER_SEGMENT,
    _contour_segments,
    SEGMENTS,
    N_CONTROL_POINTS,
    augmented_control_points,
)
from .texture.mls import MLS_KINDS, _EPS_D2, _perp, _mls_frame, mls_deform_points, MLSOperator  # noqa: F401
from .texture.grid import (  # noqa: F401
    coarse_grid_positions,
    upsample_grid_map,
    grid_range_for_box,
    upsample_grid_box,
    texture_pixel_positions,
)
from .texture.checks import (  # noqa: F401
    MIN_CROP_PX,
    MIN_EYE_DISTANCE_PX,
    check_control_points,
    check_texture_inputs,
)
from .texture.skin import _polygon_mask, skin_sample_mask, robust_skin_tone, skin_likeness  # noqa: F401
from .texture.highlights import EyeROI, eye_rois, specular_highlight_mask, remove_eye_highlights  # noqa: F401
from .texture.plan import (  # noqa: F401
    TexturePlan,
    _rig_inputs,
    eye_opening_mask,
    face_region_mask,
    non_skin_parts_mask,
    build_texture_plan,
    _PLANS,
    texture_plan,
)
from .texture.warp import warp_map, crop_texture_scale, check_fold_over  # noqa: F401
from .texture.composite import composite_face_texture  # noqa: F401
from .texture.stage import FaceTextureResult, build_face_texture  # noqa: F401
from .texture.png import encode_png  # noqa: F401
from .texture.layout import MEAN_SHAPE_1024, StandInRig, load_texture_rig  # noqa: F401
from .texture.debug import (  # noqa: F401
    draw_control_points,
    write_debug_images,
    _preview,
    render_on_rig,
    _eyes_preview,
)
from .texture.evaluation import (  # noqa: F401
    detect_texture_landmarks,
    _dlib_model_path,
    _DLIB,
    _dlib_landmarks,
    map_error_px,
    evaluate_texture_alignment,
)
from .texture.commands import (  # noqa: F401
    _fail,
    _write_bytes_atomic,
    _texture_opts,
    cmd_texture,
    _test_face,
    _crop_like_detector,
    _capture_face,
    cmd_bench_texture,
    cmd_eval_texture,
    register,
)


# --------------------------------------------------------------------------------------------
# Node

#: launch parameters passed on to build_face_texture
OPTION_KEYS = ("kind", "grid_step", "alpha", "remove_highlights", "skin_blend",
               "highlight_min_value", "highlight_min_contrast")


class TextureBuilder(Node):
    """FaceLandmarks → FaceTexture: :func:`build_face_texture` on the best camera's face crop."""

    name = "texture_builder"
    inputs = ["FaceLandmarks"]
    outputs = ["FaceTexture"]

    def setup(self):
        self.rig = load_texture_rig(self.params.get("rig"))
        self.opts = {k: self.params[k] for k in OPTION_KEYS if k in self.params}
        self.plan = texture_plan(self.rig, self.opts.get("kind", "affine"), self.opts.get("grid_step", 8),
                                 self.opts.get("alpha", 1.0))
        # warm-up on a drawn face so the first capture does not pay for first-touch allocations
        crop, pts = _drawn_face()
        build_face_texture(crop, pts, self.rig, plan=self.plan)

    def process(self, inputs, ctx):
        from avatarbooth.messages import FaceTexture

        lm = inputs["FaceLandmarks"]
        if (ctx.overrides or {}).get("generic_face"):  # paper §7: the generic face for this subject
            image, tone, timings = self.plan.reference.copy(), self.plan.reference_tone, {"texture": 0.0}
        else:
            try:
                res = build_face_texture(np.asarray(lm.crop), np.asarray(lm.crop_points), self.rig, plan=self.plan,
                                         **{k: v for k, v in self.opts.items() if k not in ("kind", "grid_step", "alpha")})
            except TextureError as exc:
                raise StageFailure(f"face texture ({lm.best_camera}): {exc}") from exc
            image, tone, timings = res.image, res.skin_tone, dict(res.timings_ms)
        t0 = time.perf_counter()
        png = encode_png(image)
        timings["png"] = (time.perf_counter() - t0) * 1e3
        return [FaceTexture(png=png, camera=str(lm.best_camera), size=int(image.shape[0]),
                            skin_tone=[float(x) for x in tone],
                            timings_ms={k: round(float(v), 3) for k, v in timings.items()})]


def _drawn_face(size: int = 400) -> tuple[np.ndarray, np.ndarray]:
    """A flat skin-coloured crop with the contours of :data:`MEAN_SHAPE_1024` drawn in (warm-up)."""
    import cv2

    img = np.full((size, size, 3), (120, 150, 200), np.uint8)
    pts = (MEAN_SHAPE_1024 - 512) * (size / 1024 * 0.8) + size / 2
    for a, b in SEGMENTS:
        cv2.line(img, tuple(np.round(pts[a]).astype(int)), tuple(np.round(pts[b]).astype(int)), (40, 50, 70), 2)
    return img, pts
