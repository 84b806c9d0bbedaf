"""Synthetic captures in the recording format, with ground truth (paper §3; DESIGN.md).

One capture = a synthetic subject (:mod:`avatarbooth.synth.subject`) with a real face photo
mapped onto its head (:mod:`avatarbooth.synth.faces`), imaged by a jittered synthetic station
(:mod:`avatarbooth.synth.station`):

- ``c1.jpg`` / ``c2.jpg``: 3456×5184 colour renders (the head region is rendered, textured and
  Lambert-lit by the two soft boxes at ±45°; the rest is a flat backdrop), with lens blur, sensor
  noise and JPEG compression (quality 92);
- ``depth.png``: the subject's depth in front of a wall and the floor, Kinect-v2-like: Gaussian
  noise σ = 1.5 mm · (z / 1 m)², flying pixels at silhouette edges, ≈1 % missing readings,
  nothing beyond 4.5 m; ``background.png``: the same plate alone with fresh noise;
- ``truth.json``: height (top of head over the floor), IPD (the far PD: the distance between the
  eyeballs' centres, which are their centres of rotation; the eyeballs are turned so that the
  pupils fixate a point between the DSLRs or look straight ahead, :mod:`avatarbooth.synth.gaze`;
  the turned pupils' distance is ``ipd_mm_pupils_rendered``, the pupils where the photo had them,
  found by the iris model and mapped through the photo→texture warp and the eyeballs' texture
  coordinates onto the eyeball surfaces, :func:`rendered_pupils`, ``ipd_mm_pupils_photo``; the pupil is the centre
  of the painted iris rim, :mod:`avatarbooth.synth.iris_centre`, and the upper lids are opened over it,
  :mod:`avatarbooth.synth.eyelids`), gender, face and body weights, the 68 landmark vertices, the torso widths
  the body fitter would measure on perfect depth (:mod:`avatarbooth.synth.body_truth`), and the hair
  the subject wears (:mod:`avatarbooth.synth.hair`: the style the source photo shows, fitted to
  the head and tinted to the photo's hair colour; its class and colour are what the station's
  texture stage should read).

Every random draw comes from ``numpy.random.default_rng([seed, index])``: a capture depends only
on the seed and its index.
"""
from __future__ import annotations

import dataclasses
import datetime as _dt
import time
import numpy as np
from avatarbooth.cameras import Calibration
from avatarbooth.recording import Capture
from avatarbooth.render import vertex_normals
from avatarbooth.synth.eyelids import lower_upper_lid, open_upper_lids
from avatarbooth.synth.iris_centre import painted_iris_centres, rims_layout_px
from avatarbooth.synth.gaze import head_rotation_of, iris_follows_gaze, look, magnify_iris_px, turned_eyeballs
from avatarbooth.synth.faces import (FacePhoto)
from avatarbooth.synth.station import scaled_camera, station_calibration
from avatarbooth.synth.subject import make_subject
from .accessories import brow_colour_bgr, draw_glasses, paint_beard, paint_glasses
from .body_truth import true_torso_widths_m
from .clothing import draw_garment, loose_shirt
from .depth import render_depth_pair
from .hair import hair_depth_triangles, hair_shading, make_subject_hair
from .options import SynthOptions
from .dslr import photo_lit_weight, render_dslr_jpeg, soft_box_lights, soft_box_shading
from .textures import (_face_texture, _rig_textures, eyeball_layout_px, photo_pupils_layout_px, rendered_pupils,
                       synthesis_mask,
                       texture_atlas)

BASE_TIME = _dt.datetime(2026, 1, 1, 9, 0, 0, tzinfo=_dt.timezone.utc)


# ---------------------------------------------------------------------------- textures




# ---------------------------------------------------------------------------- one capture


def synthesize_capture(index: int, seed: int, photos: tuple[FacePhoto, ...], rig,
                       options: SynthOptions | None = None) -> tuple[Capture, dict]:
    """Make capture number ``index`` of the run with ``seed`` (in memory).

    Returns the :class:`Capture` (with truth) and timings in ms.
    """
    options = options or SynthOptions()
    t0 = time.perf_counter()
    rng = np.random.default_rng([int(seed), int(index)])
    order = np.random.default_rng(int(seed)).permutation(len(photos))
    photo = photos[int(order[index % len(photos)])]
    station_rng = np.random.default_rng([int(seed), 1 << 20]) if options.same_station else rng
    calibration = station_calibration(station_rng, serial_tag=f"{seed % 10000:04d}")
    if options.dslr_scale != 1.0:
        calibration = Calibration({k: scaled_camera(c, options.dslr_scale) for k, c in calibration.cameras.items()},
                                  calibration.depth)
    face_weights = residual = None
    if options.photo_shape:
        from avatarbooth.synth.photo_shape import photo_face_weights, photo_shape_offsets

        face_weights = photo_face_weights(rig, photo.points)
        pupils_px = photo_pupils_layout_px(photo, rig)
        residual = lambda w: photo_shape_offsets(rig, w, photo.points, pupils_px)  # noqa: E731
    yaw = None if options.head_turn_deg is None else options.head_turn_deg * (1.0 if index % 2 == 0 else -1.0)
    subject = make_subject(rig, rng, photo.gender, face_weights=face_weights, face_residual=residual,
                           head_yaw_deg=yaw)
    t_subject = time.perf_counter()

    face_tex, gain = _face_texture(photo, rig)
    accessories = {}
    if options.glasses or options.beard:
        acc_rng = np.random.default_rng([int(seed), int(index), 5])   # the other draws stay as they were
        if options.beard:
            colour = brow_colour_bgr(face_tex, rig.p_ref)
            face_tex = paint_beard(face_tex, rig.p_ref, colour, options.beard, acc_rng)
            accessories["beard"] = {"density": options.beard, "colour_bgr": list(colour)}
        if options.glasses:
            glasses = draw_glasses(acc_rng)
            face_tex = paint_glasses(face_tex, rig.p_ref, glasses)
            accessories["glasses"] = glasses.to_json()
    face_verts = subject.face_mesh(rig)
    eye_px = eyeball_layout_px(rig, face_verts)
    pupils_px = photo_pupils_layout_px(photo, rig)
    if pupils_px is not None:
        eye_px = magnify_iris_px(eye_px, pupils_px, options.eye_model.iris_scale)
    pupils = photo_pupils = None if pupils_px is None else rendered_pupils(rig, face_verts, subject.verts, eye_px, pupils_px)
    if pupils is not None:
        # the pupil a camera sees: the centre of the iris's rim as painted (the warps bend the iris)
        rims = rims_layout_px(photo, rig)
        if rims is not None:
            pupils = photo_pupils = painted_iris_centres(rig, face_verts, subject.verts, eye_px, rims,
                                                         subject.pupils, pupils)
    target = lids = None
    # the 68 landmark vertices of the face identity alone (before the lids open, an expression)
    identity_landmarks = subject.verts[rig.landmark_vertices].copy()
    if pupils is not None:
        subject, pupils, target, turns = look(rig, subject, face_verts, pupils, calibration, options.gaze,
                                              options.eye_model, np.random.default_rng([int(seed), int(index), 2]))
        # the upper lids open as far as a real eye's would over its pupil (the rig's may hide it)
        verts, lid_verts, lids = open_upper_lids(
            rig, subject.verts, face_verts, subject.pupils, pupils, head_rotation_of(rig, face_verts, subject.verts),
            (calibration.c1, calibration.c2), np.random.default_rng([int(seed), int(index), 3]))
        if options.droop_lid_mm is not None:
            # the subject's right upper lid partly closed (after the opening: the lid ends where asked)
            verts, lid_verts, blink, reached = lower_upper_lid(
                rig, verts, lid_verts, subject.pupils, pupils, head_rotation_of(rig, face_verts, subject.verts),
                (calibration.c1, calibration.c2), options.droop_lid_mm, eye=0)
            lids = dataclasses.replace(lids, mrd1_mm=(reached, lids.mrd1_mm[1]), droop_blink=blink)
        subject = dataclasses.replace(subject, verts=verts)
        # the iris turns with the eyeball; the photo's lids and sclera painted around it stay put
        eye_px = iris_follows_gaze(rig, face_verts, eye_px, turns,
                                   eyeball_layout_px(rig, lid_verts, turned_eyeballs(rig, face_verts, turns)))
    atlas, atlas_px = texture_atlas(rig, face_tex, gain, eye_px)
    tris = np.concatenate(list(subject.triangles.values()))
    normals = vertex_normals(subject.verts, tris)
    boxes = soft_box_lights(rng, options.side_light)
    shade = soft_box_shading(subject, rig, normals, rng, photo_lit_weight(rig, synthesis_mask(rig, _rig_textures(rig)[1])),
                             boxes=boxes)
    backdrop = np.array([150, 150, 148], np.float32) * (1 + rng.uniform(-0.08, 0.08))
    white = (1 + rng.uniform(-0.03, 0.03, 3)).astype(np.float32)
    atlas_wb = np.clip(atlas.astype(np.float32) * white, 0, 255).astype(np.uint8)
    t_hair0 = time.perf_counter()
    # the subject's hair (the style the source photo shows, fitted to this head; none: bald)
    hair = make_subject_hair(rig, subject, photo, options.hair, white)
    hair_shade = None
    if hair.verts is not None:
        middle = 0.5 * (calibration.c1.center + calibration.c2.center)
        hair_shade = hair_shading(hair, boxes, middle)
    t_hair = time.perf_counter() - t_hair0
    jpegs, infos = {}, {}
    for name in ("c1", "c2"):
        jpegs[name], infos[name] = render_dslr_jpeg(calibration.cameras[name], subject, rig, atlas_wb, atlas_px,
                                                    shade, backdrop, rng, options.jpeg_quality, hair, hair_shade)
    t_dslr = time.perf_counter()
    # the torso widths the body fitter would measure on perfect depth of the body itself
    widths = true_torso_widths_m(calibration.depth, subject.verts, tris)
    garment = None
    seen = subject
    if options.clothing == "loose":  # only the depth sensor sees the shirt
        garment = draw_garment(np.random.default_rng([int(seed), int(index), 4]))
        seen = dataclasses.replace(subject, verts=loose_shirt(rig, subject.verts, normals, subject.height_m, garment))
    if options.hair_depth and hair.verts is not None:  # the depth sensor sees the hair's opaque cards
        V = len(seen.verts)
        seen = dataclasses.replace(seen, verts=np.concatenate([seen.verts, hair.verts]),
                                   triangles={**seen.triangles, "hair": hair_depth_triangles(hair) + V})
    depth, background, dinfo = render_depth_pair(calibration.depth, seen, rng, options)
    t_depth = time.perf_counter()

    capture_id = f"syn-{seed:04d}-{index:03d}"
    meta = {
        "capture_id": capture_id,
        "subject": f"synthetic {photo.name} #{index}",
        "captured_at": (BASE_TIME + _dt.timedelta(seconds=60 * index + seed % 3600)).isoformat(timespec="milliseconds"),
        "serials": {k: c.serial for k, c in calibration.cameras.items()} | {"depth": calibration.depth.serial},
        "notes": f"synthetic capture (avatarbooth synth, seed {seed}, index {index}); face photo: {photo.source}",
    }
    truth = {
        "height_m": round(subject.height_m, 6),
        "torso_widths_m": {k: round(v, 5) for k, v in widths.items()},
        "torso_widths_source": "body_fitter.torso_widths on noise-free depth of the body",
        # the far PD: the eyes' centres of rotation (the eyeball centres), what a headset needs
        "ipd_mm": round(subject.ipd_mm, 4),
        "ipd_source": "rotation_centres",
        "ipd_mm_eyeball_centres": round(subject.ipd_mm, 4),
        "ipd_mm_pupils_rendered": None if pupils is None else round(float(np.linalg.norm(pupils[1] - pupils[0]) * 1e3), 4),
        "ipd_mm_pupils_photo": None if photo_pupils is None else round(float(np.linalg.norm(photo_pupils[1] - photo_pupils[0]) * 1e3), 4),
        "gaze": options.gaze if pupils is not None else "photo",
        "fixation_point_3d": None if target is None else np.round(target, 6).tolist(),
        "eye_model": options.eye_model.to_json(),
        "eyelids": None if lids is None else lids.to_json(),
        "clothing": {"kind": options.clothing, **({} if garment is None else garment.to_json())},
        "gender": subject.gender,
        # the hair drawn: its style, the class the station should read and the colour it is tinted to
        "hair": {**hair.to_json(), "in_depth": bool(options.hair_depth and hair.verts is not None)},
        "face_weights": {n: round(float(x), 6) for n, x in zip(rig.face_names, subject.face_weights)},
        "body_weights": {n: round(float(x), 6) for n, x in zip(rig.body_names, subject.body_weights)},
        "landmarks_3d": np.round(subject.verts[rig.landmark_vertices], 6).tolist(),
        "landmarks_3d_identity": np.round(identity_landmarks, 6).tolist(),
        "pupils_3d": np.round(subject.pupils if pupils is None else pupils, 6).tolist(),
        "eyeball_centres_3d": np.round(subject.pupils, 6).tolist(),
        "extras": {
            "rig_version": rig.version,
            "face_photo": photo.name,
            "seed": int(seed),
            "index": int(index),
            "dslr_scale": options.dslr_scale,
            "photo_shape": bool(options.photo_shape),
            "accessories": accessories,
            "subject": subject.params,
            "render": {**{k: v for k, v in infos.items()}, "depth": dinfo, "side_light": options.side_light},
        },
    }
    capture = Capture(meta, calibration, jpegs["c1"], jpegs["c2"], depth, background, truth)
    timings = {"subject_ms": (t_subject - t0) * 1e3, "dslr_ms": (t_dslr - t_subject) * 1e3,
               "depth_ms": (t_depth - t_dslr) * 1e3, "hair_fit_ms": t_hair * 1e3, "total_ms": (t_depth - t0) * 1e3}
    return capture, timings
