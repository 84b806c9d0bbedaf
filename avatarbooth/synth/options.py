"""The knobs of a synthetic capture (:class:`SynthOptions`): resolution, station jitter, gaze,
eye model, depth-sensor model, the face shape from the photo."""
from __future__ import annotations

from dataclasses import dataclass

from avatarbooth.synth.gaze import EyeModel

from .dslr import JPEG_QUALITY


@dataclass
class SynthOptions:
    """Knobs of the synthesizer.

    Attributes:
        dslr_scale: resolution factor of the DSLR images (1.0 = the real 18 MP; tests use less).
        wall_m: distance of the back wall from the depth sensor, metres (jittered ±0.2 m).
        missing: fraction of missing depth readings.
        flying: fraction of silhouette-edge pixels that become flying pixels.
        jpeg_quality: JPEG quality of the DSLR images.
        same_station: one jittered station for every capture of a seed (a real booth), instead
            of a freshly jittered station per capture.
        gaze: "camera" (the eyes fixate a point between the DSLRs) or "parallel" (straight
            ahead, the gaze at infinity); :mod:`avatarbooth.synth.gaze`.
        eye_model: eyeball radius, iris size and corneal bulge (:class:`~avatarbooth.synth.gaze.EyeModel`).
        depth_noise: "basic" (Gaussian noise, random dropouts, flying pixels) or "kinect_v2"
            (:mod:`avatarbooth.synth.depth_noise`: holes, wider flying pixels, multipath, floor tilt).
        photo_shape: the subject's face shape follows the face photo's landmarks
            (:func:`avatarbooth.synth.photo_shape.photo_face_weights`, jittered a little) instead
            of uniformly random face weights, so the rendered subject looks like the person.
        clothing: "none" (fitted clothes: the depth sees the body) or "loose" (a loose shirt
            over the trunk in the depth map, :mod:`avatarbooth.synth.clothing`).
        hair: "auto" (the style the source photo shows, :mod:`avatarbooth.synth.hair`), "none"
            (bald) or a style name of assets/rig/hair.
        hair_depth: the depth map sees the hair too (default: the DSLRs only; truth.json's height
            is the scalp's top).
        head_turn_deg: every subject's head turned this far (degrees), to the subject's left on
            even capture indices and to the right on odd ones (a hard view for the landmark
            detector); None keeps the small random pose of a subject facing the cameras.
        side_light: 0 (the booth's soft boxes alone) up to 0.9: a hard light beside the subject
            (:func:`avatarbooth.synth.dslr.soft_box_shading`).
        droop_lid_mm: the subject's right upper lid lowered until its margin is this far above
            the pupil, mm (0: on the pupil; :func:`avatarbooth.synth.eyelids.lower_upper_lid`),
            a partly closed eye; None leaves both eyes open.
        glasses: the subject wears full-rim glasses (painted on the face texture,
            :mod:`avatarbooth.synth.accessories`).
        beard: 0 (shaven) up to 1 (a full beard and moustache in the brows' colour).
    """

    dslr_scale: float = 1.0
    wall_m: float = 3.5
    missing: float = 0.01
    flying: float = 0.5
    jpeg_quality: int = JPEG_QUALITY
    same_station: bool = False
    gaze: str = "camera"
    depth_noise: str = "basic"
    eye_model: EyeModel = EyeModel()
    photo_shape: bool = False
    clothing: str = "none"
    hair: str = "auto"
    hair_depth: bool = False
    head_turn_deg: float | None = None
    side_light: float = 0.0
    droop_lid_mm: float | None = None
    glasses: bool = False
    beard: float = 0.0
