"""Step 6 of the body fit: advice for the operator (paper §7) — fully in view, on the mark,
T-pose, one person, depth coverage."""
from __future__ import annotations

import numpy as np

from avatarbooth.cameras import Camera

from .limits import BodyLimits
from .segmentation import Segmentation, mark_depth
from .height import backproject, metric_from_pixels
from .torso import arm_line_row
from .ratios import RigRatios, arm_elevation_deg, arm_span_px

def qa_item(check: str, ok: bool, value, limit, advice: str) -> dict:
    """One QA entry {check, ok, value, limit, advice} (advice empty when ok)."""
    if isinstance(value, float):
        value = round(value, 4)
    return {"check": check, "ok": bool(ok), "value": value, "limit": limit, "advice": "" if ok else advice}


def body_qa(seg: Segmentation, camera: Camera, ratios: RigRatios | None, height_m: float,
            limits: BodyLimits) -> list[dict]:
    """Operator advice for the body capture (§7): in view, on the mark, T-pose, one person."""
    w, h = camera.image_size
    top, bottom, left, right = seg.bbox
    m = limits.edge_margin_px
    qa = []
    head_clipped = top <= m
    feet_clipped = bottom >= h - 1 - m
    side_clipped = left <= m or right >= w - 1 - m
    qa.append(qa_item("body_head_in_view", not head_clipped, int(top), f"> {m} px from the top edge",
                      "the head is cut off at the top of the depth image: the subject may be too tall or too close "
                      "for the sensor; ask them to step back onto the mark, check the sensor stands level at 1 m"))
    above = float(metric_from_pixels(arm_line_row(seg) - top, seg.d_sub, float(camera.K[1, 1])))
    qa.append(qa_item("body_head_seen", above >= limits.min_head_above_arms_m, above, limits.min_head_above_arms_m,
                      "the depth sensor sees too little head above the arms (dark hair, a hat or a hood absorbs "
                      "its infrared light), so the height reads low: ask the subject to take off the hat, or tie "
                      "back dark hair, and capture again"))
    qa.append(qa_item("body_feet_in_view", not feet_clipped, int(h - 1 - bottom), f"> {m} px from the bottom edge",
                      "the feet are cut off at the bottom of the depth image: ask the subject to step back onto "
                      "the mark; check the sensor height and that nothing stands in front of it"))
    qa.append(qa_item("body_arms_in_view", not side_clipped, [int(left), int(w - 1 - right)], f"> {m} px from the side edges",
                      "an arm or the body is cut off at the side of the depth image: ask the subject to stand "
                      "centred on the mark"))
    f = float(camera.K[0, 0])
    # on the mark: depth and lateral offset
    ref = ratios.d_sub_offset_m if ratios is not None else -0.07
    off = seg.d_sub - mark_depth(camera) - ref
    if off > limits.max_mark_offset_m:
        adv = f"the subject stands {100 * off:.0f} cm behind the mark: ask them to step forward onto it"
    else:
        adv = f"the subject stands {-100 * off:.0f} cm in front of the mark: ask them to step back onto it"
    qa.append(qa_item("body_on_mark", abs(off) <= limits.max_mark_offset_m, float(off),
                      limits.max_mark_offset_m, adv))
    ys, xs = np.nonzero(seg.mask[top + (bottom - top) // 2: bottom + 1])
    ys = ys + top + (bottom - top) // 2
    zc = seg.depth_m[ys, xs]
    ok_px = zc > 0
    if ok_px.any():
        x_station = backproject(camera, xs[ok_px], ys[ok_px], zc[ok_px])[:, 0]
        lateral = float(np.median(x_station))
    else:
        lateral = 0.0
    side = "left" if lateral > 0 else "right"
    qa.append(qa_item("body_centred", abs(lateral) <= limits.max_lateral_m, lateral, limits.max_lateral_m,
                      f"the subject stands {100 * abs(lateral):.0f} cm to their {side} of the mark: ask them to "
                      "move onto it"))
    # T-pose: arm span relative to height (against the rig's own T-pose) and the hands' elevation
    span = float(metric_from_pixels(arm_span_px(seg), seg.d_sub, f)) / max(height_m, 1e-6)
    need = limits.min_arm_span_ratio * (ratios.span_ratio if ratios is not None else 1.0)
    angle = arm_elevation_deg(seg)
    ok = span >= need and angle <= limits.max_arm_angle_deg
    qa.append(qa_item("body_t_pose", ok, [round(span, 3), round(angle, 1)],
                      [round(need, 3), limits.max_arm_angle_deg],
                      "the arms are not out in a T-pose: ask the subject to raise both arms sideways to shoulder "
                      "height, palms down, and hold still"))
    qa.append(qa_item("body_one_person", seg.second_area_ratio <= limits.max_second_body_ratio,
                      seg.second_area_ratio, limits.max_second_body_ratio,
                      "something else large is in front of the background plate (a second person or an object): "
                      "clear the capture area so only the subject stands there"))
    qa.append(qa_item("body_depth_coverage", seg.missing_fraction <= limits.max_missing_fraction,
                      seg.missing_fraction, limits.max_missing_fraction,
                      "the sensor got no reading on much of the body (black or shiny clothing, strong sunlight): "
                      "ask the subject to take off a dark jacket, or shade the windows"))
    qa.append(qa_item("body_height_range", limits.min_height_m <= height_m <= limits.max_height_m, float(height_m),
                      [limits.min_height_m, limits.max_height_m],
                      f"the measured height {100 * height_m:.0f} cm is outside the station's range: check that the "
                      "subject stands upright on the mark with head and feet in view"))
    return qa
