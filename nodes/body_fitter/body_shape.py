"""The whole §5.3 stage on plain arrays (what the node and the commands run): gender
stylization (§5.3.2), the depth fit (§5.3.1) and the overrides -> BodyShape fields."""
from __future__ import annotations

import time

from avatarbooth.cameras import Camera
from avatarbooth.runtime import StageFailure

from .limits import BodyFitError
from .qa import qa_item
from .stage import fit_body_shape
from .presets import combine_body_shape, gender_override

def body_shape_from_inputs(depth, background, depth_camera, crop, crop_points, rig, limits, classifier,
                           overrides=None, presets=None, ratios_for=None) -> dict:
    """The whole §5.3 stage on plain arrays: gender, depth fit, overrides -> BodyShape fields.

    Raises StageFailure with an actionable reason when the capture cannot be fitted (no
    subject, unusable depth map) and no body preset was chosen.
    """
    from avatarbooth.nodes.body_fitter.gender import GenderError

    overrides = overrides or {}
    presets = presets or {}
    timings = {}
    t0 = time.perf_counter()
    gender_qa = []
    if overrides.get("gender"):
        try:
            gender = gender_override(str(overrides["gender"]))
        except BodyFitError as exc:
            raise StageFailure(str(exc)) from None
    else:
        try:
            g = classifier.classify(crop, crop_points)
            gender = {"label": g.label, "p_female": g.p_female, "c_g": g.c_g,
                      "female_weight": g.female_weight, "source": g.source}
        except GenderError as exc:
            gender = {"label": "unknown", "p_female": 0.0, "c_g": 0.0, "female_weight": 0.0, "source": "none"}
            gender_qa.append(qa_item("gender_face", False, None, None,
                                     f"{exc}; the body gets no female stylization (set a gender override if wanted)"))
    timings["gender"] = 1e3 * (time.perf_counter() - t0)
    t1 = time.perf_counter()
    camera = depth_camera if isinstance(depth_camera, Camera) else Camera.from_dict(depth_camera, "depth_camera")
    fit = None
    try:
        ratios = ratios_for(camera) if ratios_for is not None else None
        fit = fit_body_shape(depth, background, camera, rig, limits, gender["female_weight"], ratios)
    except BodyFitError as exc:
        if not overrides.get("body_preset"):
            raise StageFailure(str(exc)) from None
        gender_qa.append(qa_item("body_depth_fit", False, None, None, f"{exc} (the body preset is used instead)"))
    timings["body_fit"] = 1e3 * (time.perf_counter() - t1)
    try:
        out = combine_body_shape(fit, gender, overrides, presets)
    except BodyFitError as exc:
        raise StageFailure(str(exc)) from None
    out["qa"] = out["qa"] + gender_qa
    out["timings_ms"] = timings
    return out
