"""depth_grabber · azure-kinect: a Microsoft Azure Kinect DK (pyk4a, optional extra
``pip install avatarbooth[azure-kinect]``; needs Microsoft's libk4a on the machine), resampled into
the station's 512x424 depth intrinsics.

Extra launch parameters: ``depth_mode: NFOV_UNBINNED`` (or NFOV_2X2BINNED, WFOV_2X2BINNED,
WFOV_UNBINNED), ``colour: false`` (true: run the colour camera; its image registered to depth is
stored as ``depth_colour.png``), ``recorded: ""`` (a recorded SDK capture, replayed through the
same decode). See ``avatarbooth.devices.depth_node`` for the others.
"""
from __future__ import annotations

from avatarbooth.devices.depth_node import DepthGrabberDevice


class DepthGrabberAzureKinect(DepthGrabberDevice):
    """Trigger -> DepthFrame from an Azure Kinect, resampled into the calibration's depth intrinsics."""

    kind = "azure-kinect"

    def source_kwargs(self) -> dict:
        kw = super().source_kwargs()
        kw["depth_mode"] = str(self.params.get("depth_mode", "NFOV_UNBINNED"))
        kw["colour"] = bool(self.params.get("colour", False))
        return kw


NODE = DepthGrabberAzureKinect
