"""The measurement uncertainties the avatar's sidecar carries (avatar.json ``measurements``).

The face fit gives the IPD's (``FaceShape.ipd_uncertainty_mm``, from the pupils' pixel noise
through the stereo triangulation), the body fit the height's (``BodyShape.height_uncertainty_m``,
from the depth geometry); both are one standard deviation, NaN (here: None) when unknown.
"""
from __future__ import annotations

import math


def _finite_or_none(x) -> float | None:
    try:
        x = float(x)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def uncertainty_extras(face, body) -> dict:
    """{"ipd_uncertainty_mm", "height_uncertainty_m"} of a face fit and a body fit (messages or
    fit results with those attributes), rounded; None where unknown."""
    ipd = _finite_or_none(getattr(face, "ipd_uncertainty_mm", None))
    height = _finite_or_none(getattr(body, "height_uncertainty_m", None))
    return {"ipd_uncertainty_mm": None if ipd is None else round(ipd, 3),
            "height_uncertainty_m": None if height is None else round(height, 5)}


def signed_stats(values) -> dict:
    """{"mean" (the bias), "std" (the spread), "max_abs", "n"} of signed errors; None values skipped."""
    import numpy as np

    a = np.asarray([v for v in values if v is not None and np.isfinite(v)], float)
    if a.size == 0:
        return {"mean": None, "std": None, "max_abs": None, "n": 0}
    return {"mean": round(float(a.mean()), 4), "std": round(float(a.std()), 4),
            "max_abs": round(float(np.abs(a).max()), 4), "n": int(a.size)}


def sidecar_uncertainties(sidecar_path, out_root) -> dict:
    """{"ipd_uncertainty_mm", "height_uncertainty_m"} from an exported avatar.json's
    ``measurements`` (None each when absent, unreadable, or the file is outside ``out_root``)."""
    import json
    from pathlib import Path

    none = {"ipd_uncertainty_mm": None, "height_uncertainty_m": None}
    if not sidecar_path or out_root is None:
        return none
    try:
        path = Path(sidecar_path).resolve()
        path.relative_to(Path(out_root).resolve())
        m = json.loads(path.read_text()).get("measurements") or {}
    except (ValueError, OSError, AttributeError):
        return none
    return {k: _finite_or_none(m.get(k)) for k in none}
