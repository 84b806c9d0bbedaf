"""depth_grabber · orbbec: an Orbbec Femto Bolt / Femto Mega / Astra depth sensor (pyorbbecsdk, optional
extra ``pip install avatarbooth[orbbec]``), resampled into the station's 512x424 depth intrinsics.

Extra launch parameters: ``stream: [640, 576, 15]`` (Y16 depth profile width, height, fps),
``align: false`` (true: the SDK aligns depth to colour and the registered colour is stored as
``depth_colour.png``), ``recorded: ""`` (a recorded SDK frame, replayed through the same decode:
demos and tests). See ``avatarbooth.devices.depth_node`` for the others.
"""
from __future__ import annotations

from avatarbooth.devices.depth_node import DepthGrabberDevice


class DepthGrabberOrbbec(DepthGrabberDevice):
    """Trigger -> DepthFrame from an Orbbec sensor, resampled into the calibration's depth intrinsics."""

    kind = "orbbec"

    def source_kwargs(self) -> dict:
        kw = super().source_kwargs()
        if self.params.get("stream"):
            kw["stream"] = tuple(int(v) for v in self.params["stream"])
        kw["align"] = bool(self.params.get("align", False))
        return kw


NODE = DepthGrabberOrbbec
