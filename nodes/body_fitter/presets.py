"""Operator overrides and body presets (paper §7): a named preset from the launch file, a
gender override, and the BodyShape fields combined from the depth fit, gender and overrides."""
from __future__ import annotations

from .limits import BODY_WEIGHT_NAMES, BodyFitError
from .stage import BodyFit

def resolve_preset(name: str, presets: dict) -> dict:
    """A named body preset from the launch file: {height_m, weights: {name: v}} (paper §7)."""
    if not presets or name not in presets:
        known = ", ".join(sorted(presets or {})) or "none"
        raise BodyFitError(f"unknown body preset {name!r}; the launch file defines: {known}")
    p = presets[name]
    if not isinstance(p, dict) or "height_m" not in p:
        raise BodyFitError(f"body preset {name!r} must give height_m and weights in the launch file")
    weights = {n: float(p.get("weights", {}).get(n, 0.0)) for n in BODY_WEIGHT_NAMES}
    bad = [n for n in p.get("weights", {}) if n not in BODY_WEIGHT_NAMES]
    if bad:
        raise BodyFitError(f"body preset {name!r} has unknown weight(s) {bad}; use {list(BODY_WEIGHT_NAMES)}")
    return {"height_m": float(p["height_m"]), "weights": weights}


def gender_override(label: str) -> dict:
    """The gender dict for an operator override (wins over the classifier)."""
    if label not in ("female", "male"):
        raise BodyFitError(f"gender override must be 'female' or 'male', got {label!r}")
    p = 1.0 if label == "female" else 0.0
    return {"label": label, "p_female": p, "c_g": 0.0, "female_weight": p, "source": "override"}


def combine_body_shape(fit: BodyFit | None, gender: dict, overrides: dict, presets: dict) -> dict:
    """The BodyShape fields from the depth fit, the gender and the operator overrides.

    Overrides win: a ``body_preset`` replaces height and weights (its ``female`` weight too,
    unless a ``gender`` override is given); a ``gender`` override sets the female weight.
    """
    overrides = overrides or {}
    qa = list(fit.qa) if fit is not None else []
    if overrides.get("body_preset"):
        p = resolve_preset(str(overrides["body_preset"]), presets)
        weights = dict(p["weights"])
        if not overrides.get("gender") and "female" not in (presets[overrides["body_preset"]].get("weights") or {}):
            weights["female"] = float(gender.get("female_weight", 0.0))
        height, method = p["height_m"], f"preset:{overrides['body_preset']}"
    elif fit is not None:
        weights = dict(fit.weights)
        weights["female"] = float(gender.get("female_weight", 0.0))
        height, method = fit.height_m, fit.height_method
    else:
        raise BodyFitError("no body fit and no body preset")
    if overrides.get("gender"):
        weights["female"] = float(gender["female_weight"])
    return {
        "height_m": float(height), "height_method": method,
        "height_uncertainty_m": float(fit.height_uncertainty_m) if fit is not None and not method.startswith("preset") else float("nan"),
        "heights_m": dict(fit.heights_m) if fit is not None else {},
        "weights": {n: float(weights.get(n, 0.0)) for n in BODY_WEIGHT_NAMES},
        "widths_m": dict(fit.widths_m) if fit is not None else {},
        "gender": gender, "qa": qa,
    }
