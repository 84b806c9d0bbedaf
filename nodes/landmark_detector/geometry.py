"""Head pose, best camera and capture QA from stereo landmarks (paper §5.1, Fig. 8; DESIGN QA).

Station frame: metres, +y up, +z toward the cameras, +x the subject's left. Landmarks are the
0-based iBUG 68 points.
"""
from __future__ import annotations

import math

import numpy as np

from .backends import NOSE_BASE, OUTER_EYE_CORNERS

#: QA limits, overridable from the launch file (parameter ``qa`` of the landmark_detector node)
DEFAULT_LIMITS = {
    "min_eye_opening": 0.15,      # eye aspect ratio (lid distance / eye width); open eyes ≈ 0.25–0.35
    "max_yaw_deg": 15.0,
    "max_pitch_deg": 15.0,
    "max_roll_deg": 10.0,
    "max_mouth_opening": 0.12,    # inner-lip gap / mouth width; a closed mouth ≈ 0–0.05
    "min_face_px": 300.0,         # outer-eye-corner distance in the best photo (18 MP at 2 m ≈ 580 px)
    "min_sharpness": 15.0,        # variance of the Laplacian over the face scaled to 256 px
    "second_face_area": 0.5,      # a second face of at least this fraction of the largest fails the capture
    "hard_min_face_px": 40.0,     # below this the landmarks are meaningless: the capture fails
    "max_reprojection_px": 8.0,   # median reprojection error of the triangulated landmarks
}

#: Angle (degrees) by which the normal of the plane through the outer eye corners and the nose
#: base tilts above the true face direction for a frontal face: the nose base sits in front of
#: the eye corners. Measured on the template rig's landmarks: 23.3° at w = 0.5 (23.7 ± 3.4° over
#: random w ∈ [0, 1]^15; tests/test_landmarks.py checks it against the rig).
FACE_PLANE_PITCH_OFFSET_DEG = 23.3


def face_frame(q: np.ndarray, pitch_offset_deg: float = FACE_PLANE_PITCH_OFFSET_DEG) -> np.ndarray:
    """Head pose (paper §5.1) from 3-D landmarks q (68, 3), station metres.

    The three points are the outer eye corners (36, 45) and the nose base (33). Returns a (3, 3)
    rotation whose rows are the face's axes in the station frame: x toward the subject's left
    (36 → 45), y up, z the face direction (out of the face), corrected by ``pitch_offset_deg``.
    A frontal, upright face gives the identity.
    """
    r_eye, l_eye, nose = q[OUTER_EYE_CORNERS[0]], q[OUTER_EYE_CORNERS[1]], q[NOSE_BASE]
    x = l_eye - r_eye
    x /= np.linalg.norm(x)
    down = nose - 0.5 * (r_eye + l_eye)
    y = -(down - np.dot(down, x) * x)
    y /= np.linalg.norm(y)
    z = np.cross(x, y)
    # the plane's normal points up by the offset on a frontal face: rotate about x by -offset
    a = math.radians(pitch_offset_deg)
    y2 = math.cos(a) * y + math.sin(a) * z
    z2 = np.cross(x, y2)
    return np.stack([x, y2, z2])


def yaw_pitch_roll(frame: np.ndarray) -> tuple[float, float, float]:
    """(yaw, pitch, roll) in degrees of a face frame (rows x, y, z) relative to facing +z.

    yaw > 0: face turned toward the subject's left (+x); pitch > 0: face tilted up; roll > 0:
    head tilted so the subject's left eye is higher.
    """
    x, _, z = frame
    yaw = math.degrees(math.atan2(z[0], z[2]))
    pitch = math.degrees(math.atan2(z[1], math.hypot(z[0], z[2])))
    roll = math.degrees(math.atan2(x[1], x[0]))
    return yaw, pitch, roll


def camera_view_angles(q: np.ndarray, frame: np.ndarray, centers: dict[str, np.ndarray]) -> dict[str, float]:
    """Angle in degrees between the face direction and each camera's viewpoint (Fig. 8): the
    direction from the face (mid-point of the outer eye corners) to the camera centre."""
    origin = 0.5 * (q[OUTER_EYE_CORNERS[0]] + q[OUTER_EYE_CORNERS[1]])
    out = {}
    for name, c in centers.items():
        v = np.asarray(c, float) - origin
        v /= np.linalg.norm(v)
        out[name] = math.degrees(math.acos(max(-1.0, min(1.0, float(np.dot(v, frame[2]))))))
    return out


def best_camera(q: np.ndarray, centers: dict[str, np.ndarray], pitch_offset_deg: float = FACE_PLANE_PITCH_OFFSET_DEG) -> tuple[str, dict[str, float]]:
    """The camera C_b whose viewpoint is closest to the face direction (§5.1, Fig. 8)."""
    angles = camera_view_angles(q, face_frame(q, pitch_offset_deg), centers)
    return min(angles, key=angles.get), angles


def eye_opening(p: np.ndarray) -> tuple[float, float]:
    """Eye aspect ratio of the subject's right (36–41) and left (42–47) eyes: mean lid distance
    (37–41, 38–40) over the corner distance (36–39). (68, 2) or (68, 3) points."""
    out = []
    for s in (36, 42):
        e = p[s:s + 6]
        lids = 0.5 * (np.linalg.norm(e[1] - e[5]) + np.linalg.norm(e[2] - e[4]))
        out.append(float(lids / np.linalg.norm(e[0] - e[3])))
    return out[0], out[1]


def mouth_opening(p: np.ndarray) -> float:
    """Inner-lip gap (mean of 61–67, 62–66, 63–65) over the mouth width (48–54)."""
    gap = np.mean([np.linalg.norm(p[a] - p[b]) for a, b in ((61, 67), (62, 66), (63, 65))])
    return float(gap / np.linalg.norm(p[48] - p[54]))


def face_sharpness(face_bgr: np.ndarray, face_width_px: float) -> float:
    """Variance of the Laplacian over the face (the landmarks' box, BGR) scaled to 256 px wide,
    so the value does not depend on the photo's resolution. Grey first, then scaled: a third of
    the pixels to resample (3.8 -> 2.0 ms for an 18 MP photo's 0.8 MP face, on the landmark
    stage's path to the preview; the value within 0.5 % of scaling the colour image first)."""
    import cv2

    gray = cv2.cvtColor(face_bgr, cv2.COLOR_BGR2GRAY) if face_bgr.ndim == 3 else face_bgr
    s = 256.0 / max(face_width_px, 1.0)
    if s < 1.0:
        gray = cv2.resize(gray, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
    return float(cv2.Laplacian(gray, cv2.CV_32F).var())


def qa_check(check: str, ok: bool, value, limit, advice: str) -> dict:
    """One QA item {check, ok, value, limit, advice} (DESIGN QA); advice is empty when ok."""
    v = round(float(value), 4) if isinstance(value, (float, np.floating)) else value
    return {"check": check, "ok": bool(ok), "value": v, "limit": limit, "advice": "" if ok else advice}


def qa_checks(points_best: np.ndarray, q: np.ndarray, n_faces: dict[str, int], second_face_ratio: float,
              sharpness: float, reprojection_px: np.ndarray, limits: dict) -> list[dict]:
    """Capture QA from the best photo's points (68, 2), the 3-D landmarks and detector counts."""
    L = {**DEFAULT_LIMITS, **(limits or {})}
    r_ear, l_ear = eye_opening(points_best)
    yaw, pitch, roll = yaw_pitch_roll(face_frame(q, L.get("pitch_offset_deg", FACE_PLANE_PITCH_OFFSET_DEG)))
    mouth = mouth_opening(points_best)
    face_px = float(np.linalg.norm(points_best[OUTER_EYE_CORNERS[0]] - points_best[OUTER_EYE_CORNERS[1]]))
    med_err = float(np.median(reprojection_px))
    most = max(n_faces.values()) if n_faces else 0
    return [
        qa_check("one_face", most == 1, most, 1,
                 f"{most - 1} more face(s) in view (smaller, {second_face_ratio:.0%} of the subject's) — "
                 "ask bystanders to step out of the cameras' view"),
        qa_check("eyes_open", min(r_ear, l_ear) >= L["min_eye_opening"], min(r_ear, l_ear), L["min_eye_opening"],
                 "eyes closed or half closed — ask the subject to keep their eyes open and capture again"),
        qa_check("yaw", abs(yaw) <= L["max_yaw_deg"], yaw, L["max_yaw_deg"],
                 f"head turned {abs(yaw):.0f}° to the subject's {'left' if yaw > 0 else 'right'} — "
                 "ask them to look straight at the cameras and capture again"),
        qa_check("pitch", abs(pitch) <= L["max_pitch_deg"], pitch, L["max_pitch_deg"],
                 f"head tilted {'up' if pitch > 0 else 'down'} by {abs(pitch):.0f}° — ask the subject to "
                 "hold their head level and capture again"),
        qa_check("roll", abs(roll) <= L["max_roll_deg"], roll, L["max_roll_deg"],
                 f"head tilted sideways by {abs(roll):.0f}° — ask the subject to hold their head upright and capture again"),
        qa_check("mouth_closed", mouth <= L["max_mouth_opening"], mouth, L["max_mouth_opening"],
                 "mouth open — ask the subject to close their mouth with a neutral expression and capture again"),
        qa_check("face_size", face_px >= L["min_face_px"], face_px, L["min_face_px"],
                 "face small in the photo — ask the subject to step onto the mark, or check the zoom"),
        qa_check("sharpness", sharpness >= L["min_sharpness"], sharpness, L["min_sharpness"],
                 "face blurred — ask the subject to keep still, check focus, capture again"),
        qa_check("reprojection", med_err <= L["max_reprojection_px"], med_err, L["max_reprojection_px"],
                 "landmarks of the two photos disagree — check the calibration (`avatarbooth calibrate stereo`)"),
    ]


def face_crop_box(points: np.ndarray, image_size: tuple[int, int], margin: float = 0.6, top: float = 1.0) -> tuple[int, int, int, int]:
    """Integer (x0, y0, x1, y1) crop around the 68 points: the points' box grown by ``margin`` of
    its size on the sides and below and by ``top`` above (forehead), clipped to the image."""
    w, h = image_size
    lo, hi = points.min(0), points.max(0)
    size = hi - lo
    x0 = int(max(0, math.floor(lo[0] - margin * size[0])))
    x1 = int(min(w, math.ceil(hi[0] + margin * size[0]) + 1))
    y0 = int(max(0, math.floor(lo[1] - top * size[1])))
    y1 = int(min(h, math.ceil(hi[1] + margin * size[1]) + 1))
    return x0, y0, x1, y1


def texture_resolution_crop(crop: np.ndarray, crop_points: np.ndarray, layout_points: np.ndarray,
                            px_per_texel: float = 1.0) -> tuple[np.ndarray, np.ndarray, tuple[float, float]]:
    """The face crop at the resolution the face texture needs (§5.1: the texture builder samples
    the crop once per texel): -> (crop, crop_points, scale).

    crop: (h, w, 3) uint8 BGR, the best photo's box at full resolution; crop_points: (68, 2) its
    landmarks, crop px; layout_points: (68, 2) the same landmarks in the face texture's layout
    (the rig's p_ref, texels). The crop's resolution on the texture is the texture builder's own
    measure (:func:`avatarbooth.nodes.texture_builder.warp.crop_texture_scale`: sqrt|det| of the
    best affine map from layout to crop points; crop px per texel, 1.5–1.8 for an 18 MP photo at the booth's
    distance, so the texture builder's bilinear remap skipped pixels anyway); above ``px_per_texel``
    the crop is shrunk, bilinearly, to it — never enlarged. Returns a new array (not a view of
    ``crop``), the points in its pixels (pixel centres mapped: (x + 0.5)·s − 0.5) and ``scale``
    (sx, sy), its pixels per photo pixel.
    """
    import cv2

    from avatarbooth.nodes.texture_builder.warp import crop_texture_scale

    q = np.asarray(crop_points, np.float64)
    have = crop_texture_scale(q, np.asarray(layout_points, np.float64))
    h, w = crop.shape[:2]
    if not (np.isfinite(have) and px_per_texel > 0 and have > px_per_texel):
        return np.array(crop), q.copy(), (1.0, 1.0)
    s = px_per_texel / have
    size = (max(1, int(round(w * s))), max(1, int(round(h * s))))
    scale = (size[0] / w, size[1] / h)
    out = cv2.resize(crop, size, interpolation=cv2.INTER_LINEAR)
    return out, (q + 0.5) * np.array(scale) - 0.5, scale
