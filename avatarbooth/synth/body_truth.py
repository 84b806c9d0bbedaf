"""Truth for the body fit's torso widths (paper §5.3.1, Eq. 3): what the body fitter measures
on the synthetic subject when the depth is perfect.

The body fitter does not estimate a circumference: it measures, in three regions below the
T-pose arm line, a percentile of the silhouette's row widths (``nodes/body_fitter/torso.py``,
:func:`torso_widths`). The truth of that quantity is the same measurement on the subject's
noise-free depth, seen by the calibrated depth camera on a level floor (no holes, flying
pixels, multipath or tilt): the difference between the fit on the synthesized sensor depth and
this truth is what the sensor's defects cost. The subject measured is the body itself, so with
a garment (:mod:`avatarbooth.synth.clothing`) the truth stays the body under it.
"""
from __future__ import annotations

import numpy as np


def clean_depth_frame(camera, verts: np.ndarray, triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(depth, background) uint16 mm: the mesh before the empty station (the body fitter's
    reference plate, ``station_plate``), no sensor noise."""
    from avatarbooth.render import render_depth
    from avatarbooth.nodes.body_fitter.render import simulate_depth_frame, station_plate, to_depth_mm

    body = render_depth(camera, verts, triangles).astype(np.float64)
    body = np.where(np.isfinite(body), body, 0.0)
    plate = station_plate(camera)
    depth, _ = simulate_depth_frame(body.astype(np.float32), plate, noise=False)
    return depth, to_depth_mm(plate)


def true_torso_widths_m(camera, verts: np.ndarray, triangles: np.ndarray) -> dict[str, float]:
    """{torso_upper, torso_middle, torso_lower} -> metres: :func:`torso_widths` of the body fitter
    (its default limits) on :func:`clean_depth_frame`. Also "body_scale_m", the body length
    below the arm line (Eq. 4's divisor), measured alike.

    Args:
        camera: the depth camera (station frame); verts: (V, 3) station metres; triangles:
            (T, 3) the shown parts.
    """
    from avatarbooth.nodes.body_fitter.limits import BodyLimits
    from avatarbooth.nodes.body_fitter.segmentation import segment_subject
    from avatarbooth.nodes.body_fitter.torso import body_scale_m, torso_widths

    depth, background = clean_depth_frame(camera, verts, triangles)
    limits = BodyLimits()
    seg = segment_subject(depth, background, camera, limits)
    out = {k: float(v) for k, v in torso_widths(seg, camera, limits, depth, background).items()}
    out["body_scale_m"] = float(body_scale_m(seg, camera))
    return out
