"""The face_fitter node: FaceLandmarks -> FaceShape (paper §5.2).
"""
from __future__ import annotations

import numpy as np
from avatarbooth.runtime import Node
from .fit import face_shape_message, fit_face_shape, fit_quality_check


class FaceFitter(Node):
    """FaceLandmarks -> FaceShape. Parameters: ``tolerance`` (1e-10), ``max_iterations`` (50),
    ``ipd_method`` (pupils|eyeballs|landmarks|landmarks_rig), ``depth_weight`` (z weight of the inner
    landmarks), ``max_rms_mm`` (QA advice above it; default 25)."""

    name = "face_fitter"
    inputs = ["FaceLandmarks"]
    outputs = ["FaceShape"]
    #: the face crop of FaceLandmarks is not read here at all: the large arrays arrive as read-only views of the bus's frames
    array_views = True

    def setup(self):
        from avatarbooth.rig import load_rig

        self.rig = load_rig()

    def process(self, inputs, ctx):
        from avatarbooth.runtime import StageFailure

        lm = inputs["FaceLandmarks"]
        q = np.asarray(lm.landmarks_3d, np.float64)
        if not np.all(np.isfinite(q)):
            raise StageFailure("the 3-D landmarks hold NaN/inf (triangulation failed) — check the calibration and capture again")
        # the error model of the detector that found these landmarks (none named: the paper's Eq. 2)
        detector = self.params.get("detector") or lm.backend or None
        fit = fit_face_shape(q, self.rig, tol=float(self.params.get("tolerance", 1e-10)),
                             max_iter=int(self.params.get("max_iterations", 50)),
                             ipd_method=self.params.get("ipd_method"), depth_weight=self.params.get("depth_weight"),
                             pupils_3d=lm.pupils.points_3d if lm.pupils is not None else None, detector=detector, method=self.params.get("method"),
                             calibration=lm.calibration or None)
        ctx.log(f"IPD {fit.ipd_mm:.1f} mm ({fit.ipd_method}), face fit {fit.method}", ipd_mm_pupils=fit.ipd_mm_pupils,
                ipd_mm_eyeballs=fit.ipd_mm_eyeballs, ipd_mm_landmarks=fit.ipd_mm_landmarks)
        msg = face_shape_message(fit, self.rig)
        msg.qa = [fit_quality_check(fit.rms_mm, float(self.params.get("max_rms_mm", 25.0)))]
        return [msg]


# ----------------------------------------------------------------------------- command

