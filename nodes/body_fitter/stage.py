"""The body stage function (paper §5.3.1): ``fit_body_shape(depth, background, depth_camera,
rig, limits) -> BodyFit`` (docs/CONTRACTS.md): segmentation, height, torso widths, Eq. 4, QA."""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field

import numpy as np

from avatarbooth.cameras import Camera

from .limits import BodyFitError, BodyLimits
from .segmentation import segment_subject
from .height import height_from_depth_camera, height_from_silhouette
from .torso import arm_line_row, body_scale_m, body_weights, torso_widths
from .clothing import hem_depth_step, loose_clothing_qa
from .floor import head_top_point, height_over_floor, plate_floor
from .level import level_segmentation
from .ratios import RigRatios, rig_body_ratios
from .qa import body_qa, qa_item
from .uncertainty import height_uncertainty_m, silhouette_height_uncertainty_m
from .depth_quality import torso_depth_advice, torso_hole_fraction

@dataclass
class BodyFit:
    """Result of :func:`fit_body_shape` (the BodyShape message without the gender part)."""

    height_m: float
    height_method: str
    heights_m: dict[str, float]
    weights: dict[str, float]
    widths_m: dict[str, float]
    qa: list[dict]
    d_sub_m: float = 0.0
    bbox: tuple[int, int, int, int] = (0, 0, 0, 0)
    head_top: dict = field(default_factory=dict)
    #: one standard deviation of height_m, metres (uncertainty.py)
    height_uncertainty_m: float = float("nan")
    timings_ms: dict[str, float] = field(default_factory=dict)


def fit_body_shape(depth: np.ndarray, background: np.ndarray, depth_camera, rig,
                   limits: BodyLimits | dict | None = None, female_weight: float = 0.0,
                   ratios: RigRatios | None = None) -> BodyFit:
    """Depth-based body fitting (§5.3.1): height and the three torso weights, with QA.

    Args:
        depth, background: (424, 512) uint16 mm (0 = no reading); D and the plate D_bg.
        depth_camera: Camera or its CAM dict (station frame calibration of the depth sensor).
        rig: the template rig (for a_0/a_m; measured once per camera and cached).
        limits: BodyLimits or launch-file dict.
        female_weight: v_4 from the gender stylization (see :func:`body_weights`).
        ratios: precomputed :func:`rig_body_ratios` (else computed/cached here).
    Returns:
        BodyFit. Raises BodyFitError for unusable input (zeros, plate size, nobody there).
    """
    t0 = time.perf_counter()
    limits = BodyLimits.from_params(limits)
    camera = depth_camera if isinstance(depth_camera, Camera) else Camera.from_dict(depth_camera, "depth_camera")
    seg = segment_subject(depth, background, camera, limits)
    holes = torso_hole_fraction(seg)
    if torso_depth_advice(holes, limits.max_torso_missing_fraction):
        raise BodyFitError(torso_depth_advice(holes, limits.max_torso_missing_fraction))
    t1 = time.perf_counter()
    heights = {"silhouette": height_from_silhouette(seg, camera)}
    head = None
    extra_qa = []
    # the floor the background plate shows (a view a few degrees off level): the height is
    # measured over it and the torso widths on the frame as a level sensor would see it
    floor = plate_floor(background, camera) if limits.floor_from_plate else None
    t_floor = time.perf_counter()
    try:
        head = height_from_depth_camera(seg, camera, limits, depth, background)
        heights["depth_camera"] = head.height_m
        if floor is not None:
            heights["depth_camera"] = height_over_floor(head_top_point(head, camera), floor)
    except BodyFitError as exc:
        extra_qa.append(qa_item("body_head_depth", False, None, None,
                                f"{exc} (the height falls back to the silhouette, Eq. 3)"))
    method = limits.height_method if limits.height_method in heights else "silhouette"
    height = float(heights[method])
    if method == "depth_camera":
        height_sigma = height_uncertainty_m(asdict(head), camera)
    else:
        height_sigma = silhouette_height_uncertainty_m(seg.d_sub, camera)
    t2 = time.perf_counter()
    if ratios is None:
        ratios = rig_body_ratios(rig, camera, limits)
    t3 = time.perf_counter()
    seg_w, level_d, level_bg = level_segmentation(seg, depth, background, camera, floor)
    t_level = time.perf_counter()
    widths = torso_widths(seg_w, camera, limits, level_d, level_bg)
    t_widths = time.perf_counter()
    scale = height if limits.ratio_scale == "height" else body_scale_m(seg_w, camera)
    weights = body_weights(widths, scale, ratios, female_weight, limits.compensate_female)
    step, step_row = hem_depth_step(seg_w, arm_line_row(seg_w))
    qa = body_qa(seg_w, camera, ratios, height, limits) + [loose_clothing_qa(step, step_row, limits.max_hem_step_m)] + extra_qa
    t4 = time.perf_counter()
    return BodyFit(
        height_m=height, height_method=method, height_uncertainty_m=float(height_sigma), heights_m={k: float(v) for k, v in heights.items()},
        weights=weights, widths_m=widths, qa=qa, d_sub_m=seg.d_sub, bbox=seg.bbox,
        head_top=asdict(head) if head is not None else {},
        timings_ms={"segment": 1e3 * (t1 - t0), "floor": 1e3 * (t_floor - t1), "height": 1e3 * (t2 - t_floor),
                    "rig_ratios": 1e3 * (t3 - t2), "level": 1e3 * (t_level - t3), "widths": 1e3 * (t_widths - t_level),
                    "weights_qa": 1e3 * (t4 - t_widths)})
