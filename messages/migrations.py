"""Upgrades of older message bodies, so recordings made by earlier versions still replay.

Each function takes the msgpack body (a dict) of version N of a schema and returns the body of
version N + 1; :func:`avatarbooth.messages.codec.decode` chains them. A malformed old body is
passed on as it is, and the schema's own validation names the bad field.
"""
from __future__ import annotations

from .codec import migration

#: keys of FaceLandmarks v1's ``timings_ms`` that were not timings
_V1_TIMING_EXTRAS = ("backend", "view_angles_deg", "head_pose_deg")


@migration("FaceLandmarks", 1)
def face_landmarks_v1_to_v2(body: dict) -> dict:
    """FaceLandmarks v1 -> v2: the detector's name, the view angles and the head pose move out of
    ``timings_ms``, the pupils out of ``faces["pupils"]`` (an empty dict there meant none)."""
    timings = body.get("timings_ms")
    if isinstance(timings, dict):
        timings = dict(timings)
        body["backend"] = timings.pop("backend", "") if isinstance(timings.get("backend", ""), str) else ""
        for key in ("view_angles_deg", "head_pose_deg"):
            value = timings.pop(key, None)
            if isinstance(value, dict):
                body[key] = value
        body["timings_ms"] = timings
    else:
        body.setdefault("backend", "")
    faces = body.get("faces")
    if isinstance(faces, dict) and "pupils" in faces:
        faces = dict(faces)
        pupils = faces.pop("pupils")
        body["faces"] = faces
        if isinstance(pupils, dict) and pupils.get("points_3d"):
            body["pupils"] = {"points_2d": {k: pupils[k] for k in ("c1", "c2") if k in pupils},
                              "points_3d": pupils["points_3d"],
                              "reprojection_px": pupils.get("reprojection_px", []),
                              "ipd_mm": pupils.get("ipd_mm", 0.0)}
    return body
