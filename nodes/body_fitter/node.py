"""The body_fitter node: DepthFrame + FaceLandmarks -> BodyShape (paper §5.3)."""
from __future__ import annotations

import numpy as np

from avatarbooth.cameras import Camera
from avatarbooth.runtime import Node
from .body_shape import body_shape_from_inputs
from .limits import BodyLimits
from .presets import resolve_preset
from .ratios import RigRatios, _camera_key, _load_rig, rig_body_ratios



class BodyFitter(Node):
    """DepthFrame + FaceLandmarks (joined by capture_id) -> BodyShape (§5.3).

    Params (launch file): ``limits`` (BodyLimits fields), ``body_presets`` ({name: {height_m,
    weights}}), ``gender`` (params of :class:`avatarbooth.nodes.gender.GenderClassifier`:
    method, fisher_model, c_max), ``calibration`` (optional path of the station's
    calibration.json: the rig ratios a_0/a_m for its depth camera are measured at setup; any
    other depth camera gets its own, measured once on its first capture and cached).
    """

    name = "body_fitter"
    inputs = ["DepthFrame", "FaceLandmarks"]
    outputs = ["BodyShape"]
    #: the face crop (gender) and the depth frame are read, never written: the large arrays arrive as read-only views of the bus's frames
    array_views = True

    def setup(self):
        from avatarbooth.nodes.body_fitter.gender import GenderClassifier

        params = dict(getattr(self, "params", None) or {})
        self.limits = BodyLimits.from_params(params.get("limits"))
        self.presets = dict(params.get("body_presets") or {})
        for name in self.presets:
            resolve_preset(name, self.presets)   # a bad preset is a launch-file error: say so at start
        self.rig = _load_rig()
        self.gender = GenderClassifier(**(params.get("gender") or {}))
        self.gender.warm_up()
        self._ratios: dict[str, RigRatios] = {}
        if params.get("calibration"):   # the station's calibration.json: measure a_0/a_m now, not on capture 1
            from avatarbooth.cameras import Calibration

            self.ratios_for(Calibration.load(params["calibration"]).depth)

    def ratios_for(self, camera: Camera) -> RigRatios:
        key = _camera_key(camera)
        if key not in self._ratios:
            self._ratios[key] = rig_body_ratios(self.rig, camera, self.limits)
        return self._ratios[key]

    def process(self, inputs, ctx):
        from avatarbooth.messages import BodyShape

        frame = inputs["DepthFrame"]
        landmarks = inputs["FaceLandmarks"]
        overrides = dict(getattr(ctx, "overrides", None) or {})
        result = body_shape_from_inputs(
            np.asarray(frame.depth), np.asarray(frame.background), frame.depth_camera,
            np.asarray(landmarks.crop), np.asarray(landmarks.crop_points), self.rig, self.limits,
            self.gender, overrides, self.presets, self.ratios_for)
        return [BodyShape(**result)]
