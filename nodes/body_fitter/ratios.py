"""a_0 and a_m of Eq. 4 (paper §5.3.1) measured on the rig's own shapes B0 and B0 + B_m with the
fitting code itself, cached per rig and depth camera; the T-pose measures they share with QA."""
from __future__ import annotations

import json
import threading
from dataclasses import asdict, dataclass, field

import numpy as np

from avatarbooth.cameras import Camera

from .limits import BodyLimits, TORSO_NAMES
from .segmentation import Segmentation, mark_depth, segment_subject
from .height import metric_from_pixels
from .torso import arm_line_row, body_scale_m, torso_widths
from .render import body_triangles, render_depth, simulate_depth_frame, station_plate, to_depth_mm

@dataclass
class RigRatios:
    """Ratios of torso width to avatar height measured on rendered rig shapes (Eq. 4).

    Attributes:
        a0: per torso name, x_m / h of B0; am: of B0 + B_m (v_m = 1); a_female: of B0 + B_4.
        span_ratio: silhouette width / height of B0 in its T-pose (QA reference).
        d_sub_offset_m: d_sub − mark depth for B0 standing on the mark (QA reference).
        height_m: the mean height (rig frame) the rig was rendered at.
        widths_m: the measured ratios x_m / h per shape ("base", names...).
    """

    a0: dict[str, float]
    am: dict[str, float]
    a_female: dict[str, float]
    span_ratio: float
    d_sub_offset_m: float
    height_m: float
    widths_m: dict[str, dict[str, float]] = field(default_factory=dict)


_RATIO_CACHE: dict[tuple, RigRatios] = {}


_RATIO_LOCK = threading.Lock()


def arm_elevation_deg(seg: Segmentation) -> float:
    """Largest angle (degrees) between horizontal and the line from the arm line at the body's
    centre column to a hand tip (the silhouette's leftmost / rightmost pixels): ≈0° in a T-pose."""
    r_arm = arm_line_row(seg)
    cols = np.flatnonzero(seg.mask[r_arm])
    c = 0.5 * (cols[0] + cols[-1]) if cols.size else 0.5 * (seg.bbox[2] + seg.bbox[3])
    out = 0.0
    for col in (seg.bbox[2], seg.bbox[3]):
        rows = np.flatnonzero(seg.mask[:, col])
        dy = abs(float(np.median(rows)) - r_arm)
        dx = max(abs(col - c), 1.0)
        out = max(out, float(np.degrees(np.arctan2(dy, dx))))
    return out


def arm_span_px(seg: Segmentation) -> float:
    """The arm span, pixels: the horizontal extent of the silhouette's upper half (hand tip to
    hand tip in a T-pose), with the sensor's dropouts on the body (``seg.bridged``) counted as
    body. Not the widest single row: arms held a few degrees apart (one a little raised, the
    other a little lowered, or the view rolled by a floor off level) share no row across both
    hands, and the widest row then ends at one shoulder (a T-pose failed on 1 of 12 seed-31
    Kinect v2 captures for that). Whether the arms are level is the elevation check's
    (:func:`arm_elevation_deg`)."""
    top, bottom, _, _ = seg.bbox
    body = seg.bridged if seg.bridged is not None else seg.mask
    cols = np.flatnonzero(body[top:top + (bottom - top) // 2 + 1].any(axis=0))
    return float(cols[-1] - cols[0] + 1) if cols.size else 0.0


def render_rig_frame(rig, camera: Camera, height_m: float, v: np.ndarray | None = None,
                     w: np.ndarray | None = None) -> np.ndarray:
    """(H, W) float32 camera z of rig.body_mesh(w, v, height_m) on the mark, metres."""
    w = np.zeros(len(rig.face_names)) if w is None else w
    v = np.zeros(len(rig.body_names)) if v is None else v
    verts = rig.body_mesh(w, v, height_m=height_m)
    return render_depth(verts, body_triangles(rig), camera)


def _camera_key(camera: Camera) -> str:
    """Cache key of a depth camera, rounded so that re-calibrations of one station (and the
    synthesizer's jittered cameras) share their rig ratios: 1 px in K, 5 cm in t, 0.02 in R
    (the ratios change by far less than the sensor's resolution over such differences)."""
    return json.dumps([np.round(camera.K, 0).tolist(), np.round(np.asarray(camera.t) / 0.05).astype(int).tolist(),
                       np.round(np.asarray(camera.R) / 0.02).astype(int).tolist(), list(camera.image_size)])


def rig_body_ratios(rig, camera: Camera, limits: BodyLimits | None = None,
                    heights_m: tuple[float, ...] = (1.60, 1.75, 1.90)) -> RigRatios:
    """a_0 and a_m of Eq. 4 measured from the rig's own shapes with the fitting code (§5.3.1).

    B0 and B0 + B_m (and B0 + B_female) are rendered into ``camera`` standing on the mark,
    baked to each of ``heights_m`` as the exporter bakes an avatar (mid face, the head kept at
    its metric size: :func:`avatarbooth.gltf.identity.bake_identity`, so the weights found give
    the exported avatar the measured widths; the plain ``rig.body_mesh`` scaling read a zero body's
    waist as torso_middle ≈ 0.18 on the test captures, ≈ 0.07 this way), without noise, in front
    of an empty plate, then segmented and measured by :func:`segment_subject` and :func:`torso_widths` exactly as a capture;
    a = x_m / h with h the rendered mesh's true top of head (the rig's ``height_m`` is the
    2.00 m frame, not the top of B0's head), averaged over the heights (the sensor's 5 mm
    pixels quantise a single rendering). Cached per (rig version, camera, limits); ~1 s the
    first time.
    """
    limits = limits or BodyLimits()
    key = (getattr(rig, "version", id(rig)), _camera_key(camera),
           json.dumps(asdict(limits), sort_keys=True, default=str), tuple(float(h) for h in heights_m))
    with _RATIO_LOCK:
        if key in _RATIO_CACHE:
            return _RATIO_CACHE[key]
    plate = station_plate(camera)
    bg = to_depth_mm(plate)
    names = list(rig.body_names)
    tris = body_triangles(rig)
    shown = np.unique(tris)
    from avatarbooth.gltf.identity import bake_identity

    w_mid = np.full(len(rig.face_names), 0.5)
    f = float(camera.K[0, 0])

    def measure(v):
        ratios, spans, offsets = [], [], []
        for h in heights_m:
            verts = np.asarray(bake_identity(rig, w_mid, v, h).vertices, np.float64)
            top = float(verts[shown, 1].max())
            d, _ = simulate_depth_frame(render_depth(verts, tris, camera), plate, noise=False)
            seg = segment_subject(d, bg, camera, limits)
            w = torso_widths(seg, camera, limits, d, bg)
            scale = top if limits.ratio_scale == "height" else body_scale_m(seg, camera)
            ratios.append({n: w[n] / scale for n in TORSO_NAMES})
            spans.append(metric_from_pixels(arm_span_px(seg), seg.d_sub, f) / top)
            offsets.append(seg.d_sub - mark_depth(camera))
        mean = {n: float(np.mean([r[n] for r in ratios])) for n in TORSO_NAMES}
        return mean, float(np.mean(spans)), float(np.mean(offsets))

    a0, span, offset = measure(np.zeros(len(names)))
    widths = {"base": a0}
    am = {}
    for name in TORSO_NAMES:
        v = np.zeros(len(names))
        v[names.index(name)] = 1.0
        widths[name] = measure(v)[0]
        am[name] = widths[name][name]
    a_female = dict(a0)
    if "female" in names:
        v = np.zeros(len(names))
        v[names.index("female")] = 1.0
        a_female = widths["female"] = measure(v)[0]
    out = RigRatios(a0, am, a_female, span, offset, float(np.mean(heights_m)), widths)
    with _RATIO_LOCK:
        _RATIO_CACHE[key] = out
    return out


def _load_rig():
    """The template rig (assets/rig)."""
    from avatarbooth.rig import load_rig

    return load_rig()
