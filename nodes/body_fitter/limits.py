"""The body fit's names, error and parameters (paper §5.3.1): the torso weight names, the height
methods, :class:`BodyFitError` and :class:`BodyLimits` (launch-file parameters and QA limits)."""
from __future__ import annotations

from dataclasses import dataclass, fields

TORSO_NAMES = ("torso_upper", "torso_middle", "torso_lower")


BODY_WEIGHT_NAMES = TORSO_NAMES + ("female",)


HEIGHT_METHODS = ("depth_camera", "silhouette")


#: how the depth-camera height places the vertex behind the forehead (height_from_depth_camera)
HEAD_VERTEX_MODELS = ("flanks", "fixed")


class BodyFitError(ValueError):
    """The depth input cannot give a body fit; the message names the problem and what to do."""


@dataclass
class BodyLimits:
    """Parameters of the fit and the QA limits (launch-file parameters of ``body_fitter``).

    Segmentation (§5.3.1): ``tolerance_m`` is the paper's 5 cm depth-noise tolerance;
    ``near_m``/``far_m`` bound a plausible subject reading (around the mark) where the plate has
    no reading; ``open_px``/``close_px`` are the morphological clean-up kernels.
    Regions (fractions of the silhouette height measured from its top) and percentiles of §5.3.1.
    QA limits: each check's ``limit`` in the ``qa`` list.
    """

    tolerance_m: float = 0.05
    near_m: float = 0.6            # plausible subject depth: mark distance - near_m ...
    far_m: float = 0.6             # ... to mark distance + far_m (where the plate has no reading)
    open_px: int = 3
    close_px: int = 5
    min_subject_px: int = 1500     # fewer foreground pixels than this: nobody in front of the plate
    # torso regions (Figure 11) as fractions of the rows from the T-pose arm line (0) to the
    # floor beneath the subject (1), see torso.torso_region_spans; placed where the rig's own B_m widen its silhouette most
    # (row_largest_segments on renders of B0 and B0 + B_m; tests/test_body_fitter.py checks that
    # each region responds most to its own shape)
    region_upper: tuple[float, float] = (0.065, 0.165)
    region_middle: tuple[float, float] = (0.185, 0.270)
    region_lower: tuple[float, float] = (0.290, 0.395)
    percentiles: tuple[float, float, float] = (50.0, 90.0, 50.0)
    flying_reject_m: float = 0.25  # torso rows ignore readings this far from d_sub (flying pixels)
    mixed_band_px: int = 5  # torso widths: pixels beyond each end of a row's torso counted by their coverage
    width_rows_mean: int = 5  # torso widths with mixed pixels: running mean over this many rows
    floor_from_plate: bool = True  # the head's height over the floor plane fitted to D_bg (floor.py)
    height_method: str = "depth_camera"
    # head-top geometry for the depth-camera height (metres; see height_from_depth_camera):
    # the vertex offset from the head's flanks (head_flanks.py) or fixed
    head_vertex_model: str = "flanks"
    head_vertex_behind_front_m: float = 0.0698
    head_top_radius_m: float = 0.0
    compensate_female: bool = True
    ratio_scale: str = "body"      # Eq. 4 ratios over "body" (arm line to feet) or "height" (h_sub)
    # QA limits
    edge_margin_px: int = 1        # silhouette within this many pixels of an image edge = clipped
    max_mark_offset_m: float = 0.15   # |d_sub - d_sub of the rig standing on the mark|
    max_lateral_m: float = 0.20       # |x| of the body centre from the mark
    min_arm_span_ratio: float = 0.70  # arm span / height as a fraction of the rig's T-pose ratio
    max_arm_angle_deg: float = 20.0   # hand tips above/below the arm line, seen from the body centre
    max_second_body_ratio: float = 0.15  # area of the 2nd largest blob / the body's
    max_missing_fraction: float = 0.25   # silhouette pixels without a reading
    max_torso_missing_fraction: float = 0.3   # torso pixels without a reading: the capture fails above it
    max_hem_step_m: float = 0.02   # the torso front stepping back this much going down: a loose shirt's hem
    min_height_m: float = 1.30
    min_head_above_arms_m: float = 0.17  # silhouette above the T-pose arm line (head + neck)
    max_height_m: float = 2.15

    @classmethod
    def from_params(cls, params: "BodyLimits | dict | None") -> "BodyLimits":
        """Build from a launch-file dict (unknown keys rejected with a clear message)."""
        if params is None:
            return cls()
        if isinstance(params, cls):
            return params
        if not isinstance(params, dict):
            raise BodyFitError(f"body limits must be a mapping of parameters, got {type(params).__name__}")
        known = {f.name: f for f in fields(cls)}
        unknown = sorted(set(params) - set(known))
        if unknown:
            raise BodyFitError(f"unknown body_fitter limit(s) {unknown}; known: {sorted(known)}")
        kw = {}
        for k, v in params.items():
            default = getattr(cls, k, None)
            kw[k] = tuple(float(x) for x in v) if isinstance(default, tuple) else type(default)(v) if default is not None else v
        out = cls(**kw)
        if out.ratio_scale not in ("body", "height"):
            raise BodyFitError(f"ratio_scale must be 'body' or 'height', got {out.ratio_scale!r}")
        if out.head_vertex_model not in HEAD_VERTEX_MODELS:
            raise BodyFitError(f"head_vertex_model must be one of {HEAD_VERTEX_MODELS}, got {out.head_vertex_model!r}")
        if out.height_method not in HEIGHT_METHODS:
            raise BodyFitError(f"height_method must be one of {HEIGHT_METHODS}, got {out.height_method!r}")
        return out
