"""Body shape fitting from the depth map (paper §5.3.1) and the `body_fitter` node.

The stage reads top-down like the paper:

1. :func:`segment_subject` — background subtraction of D against the plate D_bg with the 5 cm
   tolerance, pixels without a reading handled, morphological clean-up, the largest connected
   body, and the average subject depth d_sub (§5.3.1, first paragraph).
2. :func:`height_from_silhouette` — h_sub from the silhouette's top and bottom by Eq. 3
   (x_m = d_sub · x_pix / f_d), as the paper does it.
3. :func:`height_from_depth_camera` — h_sub as the top of the head over the floor plane y = 0
   of the station frame, from the calibrated depth camera, with the geometry of a level sensor
   at ≈1 m looking *up* at a head whose top lies behind the face plane corrected (see there).
4. :func:`torso_widths` — the torso regions in proportion to the silhouette (below the T-pose
   arm line), scanned row by row, the largest segment of each row taken as torso (flying pixels
   rejected by depth), one width per region as a percentile (50th, 90th, 50th) of the row
   widths, metres by Eq. 3.
5. :func:`body_weights` — Eq. 4, v_m = clamp((x_m / h − a_0) / (a_m − a_0)), where a_0 and
   a_m are measured by the *same code* on depth maps of the rig's own B0 and B0 + B_m rendered
   into the same depth camera (:func:`rig_body_ratios`, cached per camera), and h is the body
   below the arm line (:func:`body_scale_m`; ``ratio_scale="height"`` for the paper's h_sub).
   With a female weight v_4 the base becomes B0 + v_4 B_4 (``compensate_female``).
6. :func:`body_qa` — advice for the operator: fully in view, on the mark, T-pose, one person,
   depth coverage.

Gender stylization (§5.3.2) lives in :mod:`avatarbooth.nodes.gender`; the node joins the two.

Units: depth maps are (H, W) uint16 millimetres with 0 = no reading; everything else is metres
in the station frame (+y up, floor y = 0, subject faces +z) unless a name says ``_px``/``_mm``.

Layout: the node class (:class:`BodyFitter`) lives here; the stage's code is in the
``avatarbooth.nodes.body`` package, one concept per module — ``limits`` (names, BodyLimits),
``segmentation`` (1.), ``height`` (2./3.), ``torso`` (4./5., Eq. 4), ``render`` (the rig in the
depth camera), ``ratios`` (a_0 / a_m), ``qa`` (6.), ``stage`` (:func:`fit_body_shape`),
``presets`` (overrides), ``body_shape`` (the whole §5.3 stage), ``commands``. Every name is
re-exported here, so ``avatarbooth.nodes.body_fitter.X`` keeps working.
"""
from __future__ import annotations

import numpy as np

from avatarbooth.cameras import Camera  # noqa: F401  (re-exported)
from avatarbooth.runtime import Node, StageFailure  # noqa: F401  (StageFailure re-exported)

# the stage, one concept per module (re-exported: avatarbooth.nodes.body_fitter.X keeps working)
from .body.limits import (  # noqa: F401
    TORSO_NAMES,
    BODY_WEIGHT_NAMES,
    HEIGHT_METHODS,
    BodyFitError,
    BodyLimits,
)
from .body.segmentation import (  # noqa: F401
    Segmentation,
    mark_depth,
    check_depth_inputs,
    fill_holes,
    segment_subject,
    row_largest_segments,
)
from .body.height import (  # noqa: F401
    metric_from_pixels,
    height_from_silhouette,
    pixel_rays,
    backproject,
    HeadTop,
    height_from_depth_camera,
)
from .body.torso import (  # noqa: F401
    arm_line_row,
    torso_regions,
    torso_widths,
    eq4_weight,
    body_scale_m,
    body_weights,
)
from .body.render import (  # noqa: F401
    render_depth,
    render_depth_numpy,
    body_triangles,
    station_plate,
    to_depth_mm,
    simulate_depth_frame,
    default_depth_camera,
)
from .body.ratios import (  # noqa: F401
    RigRatios,
    _RATIO_CACHE,
    _RATIO_LOCK,
    arm_elevation_deg,
    arm_span_px,
    render_rig_frame,
    _camera_key,
    rig_body_ratios,
    _load_rig,
)
from .body.qa import qa_item, body_qa  # noqa: F401
from .body.stage import BodyFit, fit_body_shape  # noqa: F401
from .body.presets import resolve_preset, gender_override, combine_body_shape  # noqa: F401
from .body.body_shape import body_shape_from_inputs  # noqa: F401
from .body.commands import (  # noqa: F401
    register,
    _err,
    fit_capture,
    _cmd_fit_body,
    _json_default,
    _cmd_eval_body,
    evaluate_heights,
    evaluate_weights,
    _cmd_bench_body,
    _bench_face,
)


# --------------------------------------------------------------------------------------------
# the node

class BodyFitter(Node):
    """DepthFrame + FaceLandmarks (joined by capture_id) -> BodyShape (§5.3).

    Params (launch file): ``limits`` (BodyLimits fields), ``body_presets`` ({name: {height_m,
    weights}}), ``gender`` (params of :class:`avatarbooth.nodes.gender.GenderClassifier`:
    method, fisher_model, c_max), ``calibration`` (optional path of the station's
    calibration.json: the rig ratios a_0/a_m for its depth camera are measured at setup; any
    other depth camera gets its own, measured once on its first capture and cached).
    """

    name = "body_fitter"
    inputs = ["DepthFrame", "FaceLandmarks"]
    outputs = ["BodyShape"]

    def setup(self):
        from avatarbooth.nodes.gender import GenderClassifier

        params = dict(getattr(self, "params", None) or {})
        self.limits = BodyLimits.from_params(params.get("limits"))
        self.presets = dict(params.get("body_presets") or {})
        for name in self.presets:
            resolve_preset(name, self.presets)   # a bad preset is a launch-file error: say so at start
        self.rig = _load_rig()
        self.gender = GenderClassifier(**(params.get("gender") or {}))
        self.gender.warm_up()
        self._ratios: dict[str, RigRatios] = {}
        if params.get("calibration"):   # the station's calibration.json: measure a_0/a_m now, not on capture 1
            from avatarbooth.cameras import Calibration

            self.ratios_for(Calibration.load(params["calibration"]).depth)

    def ratios_for(self, camera: Camera) -> RigRatios:
        key = _camera_key(camera)
        if key not in self._ratios:
            self._ratios[key] = rig_body_ratios(self.rig, camera, self.limits)
        return self._ratios[key]

    def process(self, inputs, ctx):
        from avatarbooth.messages import BodyShape

        frame = inputs["DepthFrame"]
        landmarks = inputs["FaceLandmarks"]
        overrides = dict(getattr(ctx, "overrides", None) or {})
        result = body_shape_from_inputs(
            np.asarray(frame.depth), np.asarray(frame.background), frame.depth_camera,
            np.asarray(landmarks.crop), np.asarray(landmarks.crop_points), self.rig, self.limits,
            self.gender, overrides, self.presets, self.ratios_for)
        return [BodyShape(**result)]
