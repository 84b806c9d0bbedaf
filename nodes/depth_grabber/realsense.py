"""depth_grabber · realsense: an Intel RealSense depth camera (pyrealsense2, optional extra
``pip install avatarbooth[realsense]``), resampled into the station's 512x424 depth intrinsics.

Extra launch parameter: ``stream: [848, 480, 30]`` (depth stream width, height, fps). See
``avatarbooth.devices.depth_node`` for the others.
"""
from __future__ import annotations

from avatarbooth.devices.depth_node import DepthGrabberDevice


class DepthGrabberRealSense(DepthGrabberDevice):
    """Trigger -> DepthFrame from a RealSense, resampled into the calibration's depth intrinsics."""

    kind = "realsense"

    def source_kwargs(self) -> dict:
        kw = super().source_kwargs()
        if self.params.get("stream"):
            kw["stream"] = tuple(int(v) for v in self.params["stream"])
        return kw


NODE = DepthGrabberRealSense
