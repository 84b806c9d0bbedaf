"""depth_grabber · kinect: a Microsoft Kinect v2 through libfreenect2 (pylibfreenect2, optional extra
``pip install avatarbooth[kinect]``; libfreenect2 itself must be built on the machine), the paper's
depth sensor (§3).

Extra launch parameters: ``pipeline: auto | opengl | opencl | cpu`` (libfreenect2 packet pipeline),
``unmirror: true`` (libfreenect2 frames are mirrored left-right; they are flipped to a true view).
See ``avatarbooth.devices.depth_node`` for the others.
"""
from __future__ import annotations

from avatarbooth.devices.depth_node import DepthGrabberDevice


class DepthGrabberKinect(DepthGrabberDevice):
    """Trigger -> DepthFrame from a Kinect v2 (libfreenect2)."""

    kind = "kinect"

    def source_kwargs(self) -> dict:
        kw = super().source_kwargs()
        kw["pipeline"] = str(self.params.get("pipeline", "auto"))
        kw["unmirror"] = bool(self.params.get("unmirror", True))
        return kw


NODE = DepthGrabberKinect
