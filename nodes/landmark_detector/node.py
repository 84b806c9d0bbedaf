"""The landmark_detector node: StereoPair -> FaceLandmarks (replicable).
"""
from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
import numpy as np
from avatarbooth.runtime import Node
from avatarbooth.nodes.landmark_detector.backends import LandmarkError, get_backend
from avatarbooth.nodes.landmark_detector.iris import get_iris_model
from .preview import draw_landmark_preview, preview_path
from .stereo import DECODES, backend_for, detect_stereo_landmarks


class LandmarkDetector(Node):
    """StereoPair -> FaceLandmarks (replicable). Parameters: ``backend`` (dlib|mediapipe),
    ``licence_clean`` (true selects mediapipe), ``limits`` (or ``qa``: QA limits, see geometry.DEFAULT_LIMITS),
    ``decode`` (purpose|full: how the JPEGs become pixels, stereo.DECODES), ``store`` (optional capture store: the landmark preview for the operator console is written to
    STORE/<capture_id>/landmarks_preview.jpg before FaceLandmarks is published; none without a store),
    ``crop_px_per_texel`` (default 1.0: the face crop travels at the face texture's resolution,
    geometry.texture_resolution_crop; 0 keeps the full resolution)."""

    name = "landmark_detector"
    inputs = ["StereoPair"]
    outputs = ["FaceLandmarks"]
    #: the JPEGs arrive as read-only views of the bus's frames (messages.codec.decode): the decoders
    #: read them where they are, no copy of a photo is made in this process
    blob_views = True

    def setup(self):
        self.backend = backend_for(self.params)
        self.limits = dict(self.params.get("limits") or self.params.get("qa") or {})
        get_backend(self.backend)  # one model load per process
        get_iris_model()
        self.pool = ThreadPoolExecutor(2, thread_name_prefix="landmarks")
        self.store = self.params.get("store") or None
        self.decode = str(self.params.get("decode", "purpose"))
        # the crop at the texture's resolution: the texture layout's landmarks (the rig's p_ref)
        try:
            self.crop_px_per_texel = float(self.params.get("crop_px_per_texel", 1.0) or 0.0)
        except (TypeError, ValueError):
            raise ValueError("landmark_detector: crop_px_per_texel must be a number (1.0: the face crop at the "
                             "texture's resolution; 0: full resolution), not "
                             f"{self.params.get('crop_px_per_texel')!r}") from None
        if not np.isfinite(self.crop_px_per_texel) or self.crop_px_per_texel < 0:
            raise ValueError(f"landmark_detector: crop_px_per_texel must be ≥ 0, not {self.crop_px_per_texel}")
        self.texture_layout = None
        if self.crop_px_per_texel > 0:
            from avatarbooth.rig import load_rig

            self.texture_layout = load_rig().p_ref
        if self.decode not in DECODES:
            raise ValueError(f"landmark_detector: decode must be one of {', '.join(DECODES)}, not {self.decode!r}")

    def teardown(self):
        self.pool.shutdown(wait=False)

    def process(self, inputs, ctx):
        from avatarbooth.messages import FaceLandmarks
        from avatarbooth.runtime import StageFailure

        pair = inputs["StereoPair"]
        path = preview_path(self.store, ctx.capture_id)
        preview: dict = {}

        def write_preview(r):
            """The operator's preview, as soon as the points, QA and crop are known (before the pupils)."""
            t0 = time.perf_counter()
            try:
                from avatarbooth.recording import write_bytes_atomic

                path.parent.mkdir(parents=True, exist_ok=True)
                write_bytes_atomic(path, draw_landmark_preview(r.crop, r.crop_points, r.qa))
            except (OSError, ValueError) as exc:   # the preview is for the operator only: never fail the capture
                ctx.log(f"landmark preview not written to {path}: {exc}", level="warning")
            preview["preview_ms"] = round(1000 * (time.perf_counter() - t0), 2)
            # from the stage's start to the preview on disk
            preview["preview_written_ms"] = round(r.timings_ms["total_ms"] + preview["preview_ms"], 2)

        try:
            # the JPEGs as the bus delivered them (views of the received frames): not copied
            r = detect_stereo_landmarks(pair.c1_jpeg, pair.c2_jpeg, pair.calibration, self.backend, self.limits,
                                        pool=self.pool, pupils=bool(self.params.get("pupils", True)),
                                        decode=self.decode, on_landmarks=write_preview if path is not None else None,
                                        texture_layout=self.texture_layout, crop_px_per_texel=self.crop_px_per_texel)
        except LandmarkError as exc:
            raise StageFailure(str(exc)) from None
        for item in r.qa:
            if not item["ok"]:
                ctx.log(f"QA: {item['advice']}", level="warning", check=item["check"])
        timings = {**r.timings_ms, **preview}
        return [FaceLandmarks(
            points_2d=r.points_2d.astype(np.float32), landmarks_3d=r.landmarks_3d.astype(np.float64),
            reprojection_px=r.reprojection_px.astype(np.float32), best_camera=r.best_camera, backend=r.backend,
            pupils=r.pupils_message(), view_angles_deg=r.view_angles_deg, head_pose_deg=r.head_pose_deg, qa=r.qa,
            crop=r.crop, crop_offset=[int(v) for v in r.crop_offset], crop_points=r.crop_points.astype(np.float32),
            crop_scale=[float(v) for v in r.crop_scale],
            calibration=pair.calibration, faces=r.faces, timings_ms=timings,
        )]

