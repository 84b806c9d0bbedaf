"""Landmarks in both photos, triangulated, with the best camera and capture QA (paper §5.1).

:func:`detect_stereo_landmarks` decodes both JPEGs and detects the 68 iBUG points in each (two
threads: dlib and OpenCV release the GIL), triangulates q_i from p_1,i and p_2,i with P_1, P_2 of
the calibration, chooses the best camera C_b from the head pose (§5.1, Fig. 8), runs the capture
QA (only no face or a second face of at least half the largest's area fails the capture), cuts
the best camera's face crop (no later stage decodes an 18 MP JPEG again; at the face texture's
resolution when given its layout) and
triangulates both pupils (MediaPipe iris model) for the IPD.
"""
from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor, as_completed, wait
from contextlib import ExitStack
from dataclasses import dataclass, field
import numpy as np
from avatarbooth.nodes.landmark_detector.backends import Face, LandmarkError, decode_image, get_backend
from avatarbooth.nodes.landmark_detector.iris import get_iris_model
from avatarbooth.nodes.landmark_detector import geometry


#: the default backend, chosen by measured NME on ../shared/data/faces_68pt (landmarks-eval):
#: dlib 0.029 vs mediapipe 0.058 mean NME over the 8 photos both found
DEFAULT_BACKEND = "dlib"
LICENCE_CLEAN_BACKEND = "mediapipe"


@dataclass
class StereoLandmarks:
    """Output of :func:`detect_stereo_landmarks` (fields as FaceLandmarks, CONTRACTS.md)."""

    points_2d: np.ndarray            # (2, 68, 2) float pixels, [c1, c2]
    landmarks_3d: np.ndarray         # (68, 3) station metres
    reprojection_px: np.ndarray      # (68,)
    best_camera: str                 # "c1" | "c2"
    qa: list[dict]
    crop: np.ndarray                 # (h, w, 3) uint8 BGR from the best camera, at the texture's resolution
    crop_offset: tuple[int, int]     # (x0, y0) of the crop's box in the best photo
    crop_points: np.ndarray          # (68, 2) in crop pixels
    crop_scale: tuple[float, float] = (1.0, 1.0)    # (sx, sy) crop px per photo px
    faces: dict = field(default_factory=dict)       # per camera: [{box, score, points}]
    view_angles_deg: dict = field(default_factory=dict)
    head_pose_deg: dict = field(default_factory=dict)
    backend: str = DEFAULT_BACKEND
    pupils_2d: np.ndarray | None = None          # (2 cameras, 2 eyes [right, left], 2) pixels
    pupils_3d: np.ndarray | None = None          # (2, 3) station metres [subject's right, left]
    pupils_reprojection_px: np.ndarray | None = None
    timings_ms: dict = field(default_factory=dict)

    def pupils_dict(self) -> dict:
        """The pupils as plain lists (the fields of :class:`avatarbooth.messages.Pupils`); {} without pupils."""
        if self.pupils_3d is None:
            return {}
        return {"points_2d": {"c1": self.pupils_2d[0].tolist(), "c2": self.pupils_2d[1].tolist()},
                "points_3d": self.pupils_3d.tolist(), "reprojection_px": self.pupils_reprojection_px.tolist(),
                "ipd_mm": round(1000.0 * float(np.linalg.norm(self.pupils_3d[0] - self.pupils_3d[1])), 3)}

    def pupils_message(self):
        """The pupils as FaceLandmarks carries them (None when the iris model found none)."""
        from avatarbooth.messages import Pupils

        d = self.pupils_dict()
        return Pupils(**d) if d else None


def backend_for(params: dict | None) -> str:
    """Backend from launch parameters: ``backend``, or ``licence_clean: true`` -> mediapipe."""
    params = params or {}
    if params.get("licence_clean"):
        return LICENCE_CLEAN_BACKEND
    return str(params.get("backend") or DEFAULT_BACKEND)


#: how the landmark detector turns JPEG bytes into pixels: "purpose" (a DCT-scaled grey decode for
#: face detection, one full colour decode once a face is found: :mod:`.decode`) or "full" (the
#: naive path: ``cv2.imdecode`` of the whole photo first, kept for the bench's comparison)
DECODES = ("purpose", "full")


def _check_size(size: tuple[int, int], where: str, expected_size) -> None:
    if expected_size is not None and tuple(size) != tuple(expected_size):
        w, h = size
        raise LandmarkError(f"{where}: the photo is {w}×{h} but the calibration expects {expected_size[0]}×{expected_size[1]} "
                            "— the camera's image size or orientation changed; recalibrate (`avatarbooth calibrate stereo`) "
                            "or set the camera back to the calibrated size")


@dataclass
class PhotoPixels:
    """The full-resolution pixels decoded of one photo: the whole photo, or the region around the
    face that the 68 points, the pupils and the texture's crop need.

    Attributes:
        image: (h, w, 3) uint8 BGR, the pixels of the box at ``offset``.
        offset: (x0, y0) of the image in the photo, pixels.
        size: (width, height) of the whole photo, pixels.
    """

    image: np.ndarray
    offset: tuple[int, int]
    size: tuple[int, int]

    def covers(self, box) -> bool:
        x0, y0, x1, y1 = box
        ox, oy = self.offset
        return ox <= x0 and oy <= y0 and x1 <= ox + self.image.shape[1] and y1 <= oy + self.image.shape[0]

    def cut(self, x0: int, y0: int, x1: int, y1: int) -> np.ndarray:
        """The pixels of the photo's box (x0, y0, x1, y1), which must lie inside :attr:`image` (a view)."""
        ox, oy = self.offset
        assert self.covers((x0, y0, x1, y1)), ((x0, y0, x1, y1), self.offset, self.image.shape)
        return self.image[y0 - oy:y1 - oy, x0 - ox:x1 - ox]


#: how far the face region decoded at full resolution reaches beyond the shape predictor's region
#: (the detection box grown by half its size; dlib_backend), as fractions of that region's width
#: (each side) and height (above, below): on the station's synthetic captures the texture's face
#: crop (geometry.face_crop_box) reached up to 0.69 / 0.85 / 0.66 of the detection box beyond
#: it (sides / above / below), the predictor's region 0.5, so the region is the box grown by
#: 0.8 / 1.0 / 0.8; a face whose needs it misses gets a second decode of the missing box
FACE_REGION_GROWTH = (0.15, 0.25, 0.15)


def face_region(predictor_box, size: tuple[int, int]) -> tuple[int, int, int, int]:
    """(x0, y0, x1, y1) of the full-resolution region decoded for a face, from the shape
    predictor's box (x0, y0, x1, y1) in a photo of ``size`` (width, height), clipped to it."""
    x0, y0, x1, y1 = predictor_box
    gx, ga, gb = FACE_REGION_GROWTH
    w, h = x1 - x0, y1 - y0
    return (max(0, int(x0 - gx * w)), max(0, int(y0 - ga * h)), min(size[0], int(np.ceil(x1 + gx * w))),
            min(size[1], int(np.ceil(y1 + gb * h))))


def face_needs(points: np.ndarray, size: tuple[int, int]) -> tuple[int, int, int, int]:
    """(x0, y0, x1, y1) the later steps read of a face with 68 ``points`` (68, 2) in a photo of
    ``size``: the texture's face crop and each eye's iris crops (a square of the iris model's
    roi_scale × the corner distance, turned, re-centred by up to a fifth of its side, plus a
    pixel for the bilinear warp), clipped to the photo."""
    from .iris import IrisModel

    x0, y0, x1, y1 = geometry.face_crop_box(points, size)
    for a, b in ((points[36], points[39]), (points[42], points[45])):
        c, side = 0.5 * (a + b), IrisModel.roi_scale * float(np.hypot(*(b - a)))
        r = (0.5 * np.sqrt(2.0) + 0.2) * side + 2.0
        x0, y0 = min(x0, int(np.floor(c[0] - r))), min(y0, int(np.floor(c[1] - r)))
        x1, y1 = max(x1, int(np.ceil(c[0] + r)) + 1), max(y1, int(np.ceil(c[1] + r)) + 1)
    return max(0, x0), max(0, y0), min(size[0], x1), min(size[1], y1)


def _faces_decoded_for_purpose(data, where: str, expected_size, timings: dict, buffers: ExitStack | None = None):
    """dlib faces of a JPEG decoded for each purpose: -> (PhotoPixels or None, faces).

    Detection reads DCT-scaled grey decodes (1/8 first); when the shape predictor asks for a
    face's region, the face region (:func:`face_region`) is decoded alone at full resolution,
    and it serves the 68 points, the pupils and the texture's crop (a second box is decoded if
    the largest face's needs, :func:`face_needs`, reach beyond it). The whole photo is decoded
    only when MediaPipe's detector is consulted. With ``buffers`` the pixels go into buffers of
    :data:`.decode.DECODE_BUFFERS` lent until that stack closes (the pixels are not used after)."""
    import cv2

    from .decode import DECODE_BUFFERS, check_jpeg, decode_box, decode_reduced_gray, jpeg_size

    mv = check_jpeg(data, where)
    size = jpeg_size(mv, where)
    _check_size(size, where, expected_size)
    decoded: list[PhotoPixels] = []
    spent = {"reduced": 0.0, "full": 0.0}   # seconds decoding, inside the detector's and the predictor's times

    def reduced(factor):
        t = time.perf_counter()
        img = decode_reduced_gray(mv, factor, where)
        spent["reduced"] += time.perf_counter() - t
        return img

    def pixels(box) -> PhotoPixels:
        for px in decoded:
            if px.covers(box):
                return px
        t = time.perf_counter()
        x0, y0, x1, y1 = box
        out = buffers.enter_context(DECODE_BUFFERS.lend((x1 - x0) * (y1 - y0) * 3)) if buffers is not None else None
        decoded.append(PhotoPixels(decode_box(mv, box, where, out), (x0, y0), size))
        spent["full"] += time.perf_counter() - t
        return decoded[-1]

    def region(x0, y0, x1, y1):
        box = (x0, y0, x1, y1)
        if not any(px.covers(box) for px in decoded):
            pixels(face_region(box, size))
        return cv2.cvtColor(pixels(box).cut(x0, y0, x1, y1), cv2.COLOR_BGR2GRAY)

    faces = get_backend("dlib").detect_views((size[1], size[0]), reduced, region, timings,
                                             full=lambda: pixels((0, 0) + tuple(size)).image)
    in_predictor = spent["full"]       # the region decodes the predictor asked for, inside its time
    px = pixels(face_needs(faces[0].points, size)) if faces else None
    timings["decode_reduced_ms"] = 1000 * spent["reduced"]
    timings["decode_full_ms"] = 1000 * spent["full"]
    timings["decode_ms"] = timings["decode_reduced_ms"] + timings["decode_full_ms"]
    timings["detect_ms"] = timings.get("detect_ms", 0.0) - timings["decode_reduced_ms"]
    timings["predict_ms"] = timings.get("predict_ms", 0.0) - 1000 * in_predictor
    timings["decoded_px"] = int(sum(p.image.shape[0] * p.image.shape[1] for p in decoded))
    return px, faces


def _detect_photo(data, where: str, backend_name: str, expected_size: tuple[int, int] | None,
                  decode: str = "purpose", buffers: ExitStack | None = None):
    """Decode one photo and detect its faces: -> (PhotoPixels, faces, None (no pupils yet), timings).

    ``decode`` (:data:`DECODES`): "purpose" decodes what each step needs (dlib backend, JPEG
    photos; the MediaPipe backend and other image files are read whole either way), "full"
    decodes the whole photo first."""
    timings: dict = {}
    t0 = time.perf_counter()
    c0 = time.thread_time()
    if decode == "purpose" and backend_name == "dlib" and bytes(memoryview(data)[:2]) == b"\xff\xd8":
        px, faces = _faces_decoded_for_purpose(data, where, expected_size, timings, buffers)
    else:
        bgr = decode_image(data, where)
        timings["decode_ms"] = 1000 * (time.perf_counter() - t0)
        _check_size((bgr.shape[1], bgr.shape[0]), where, expected_size)
        faces = get_backend(backend_name).detect(bgr, timings)
        px = PhotoPixels(bgr, (0, 0), (bgr.shape[1], bgr.shape[0]))
        timings["decoded_px"] = bgr.shape[0] * bgr.shape[1]
    timings["cpu_ms"] = 1000 * (time.thread_time() - c0)  # this thread's CPU time: what an idle core would take
    return px, faces, None, timings


def _eye_pupil(px: PhotoPixels, face: Face, eye: int) -> tuple[np.ndarray, dict]:
    """One eye's pupil centre (2,) in photo pixels (``eye`` 0: the subject's right, 1: the left;
    MediaPipe iris model) and its {pupils_ms, cpu_ms, iris_runs}: one task of the photos' pool."""
    c0, t0 = time.thread_time(), time.perf_counter()
    stats: dict = {}
    pupil = get_iris_model().eye_pupil(px.image, face.points - px.offset, eye, stats=stats) + px.offset
    return pupil, {"pupils_ms": 1000 * (time.perf_counter() - t0), "cpu_ms": 1000 * (time.thread_time() - c0),
                   "iris_runs": stats["runs"]}


def _photo_pupils(result: tuple, eyes: list) -> tuple:
    """One photo's (PhotoPixels, faces, pupils, timings) with both eyes' pupils (2, 2) from the
    finished :func:`_eye_pupil` futures ``eyes`` (none without a face), their times summed."""
    px, faces, _, timings = result
    if not eyes:
        return result
    done = [f.result() for f in eyes]
    timings = dict(timings)
    for key in ("pupils_ms", "cpu_ms", "iris_runs"):
        timings[key] = timings.get(key, 0) + sum(t[key] for _, t in done)
    timings["pupils_cpu_ms"] = sum(t["cpu_ms"] for _, t in done)   # of cpu_ms, on whichever thread ran the eye
    return px, faces, np.stack([p for p, _ in done]), timings


def check_faces(faces: list[Face], where: str, limits: dict) -> float:
    """Fail on no face or a second face of ≥ ``second_face_area`` of the largest (DESIGN QA), and on a
    face too small to measure; returns the second face's area ratio (0 when alone)."""
    L = {**geometry.DEFAULT_LIMITS, **(limits or {})}
    if not faces:
        raise LandmarkError(f"no face found in {where} — ask the subject to stand on the mark facing the cameras "
                            "(nothing covering the face, lights on) and capture again")
    ratio = faces[1].area / faces[0].area if len(faces) > 1 else 0.0
    if ratio >= L["second_face_area"]:
        raise LandmarkError(f"two faces in {where} (the second is {ratio:.0%} the size of the first) — only the subject "
                            "may be in front of the cameras; ask others to step aside and capture again")
    p = faces[0].points
    eye_px = float(np.linalg.norm(p[36] - p[45]))
    if eye_px < L["hard_min_face_px"]:
        raise LandmarkError(f"face too small in {where} ({eye_px:.0f} px between the outer eye corners, need ≥ "
                            f"{L['hard_min_face_px']:.0f}) — ask the subject to step onto the mark, check the zoom")
    return ratio


def detect_stereo_landmarks(c1_jpeg: bytes, c2_jpeg: bytes, calibration, detector: str | None = None,
                            limits: dict | None = None, names: tuple[str, str] = ("c1.jpg", "c2.jpg"),
                            pool: ThreadPoolExecutor | None = None, pupils: bool = True,
                            decode: str = "purpose", on_landmarks=None, texture_layout: np.ndarray | None = None,
                            crop_px_per_texel: float = 1.0) -> StereoLandmarks:
    """Stereo landmarks, 3-D landmarks, best camera, QA and face crop of one capture (paper §5.1).

    Args:
        c1_jpeg, c2_jpeg: the JPEG bytes of the top and bottom camera.
        calibration: :class:`avatarbooth.cameras.Calibration` or its dict.
        detector: backend name ("dlib" default, "mediapipe").
        limits: QA limits overriding :data:`geometry.DEFAULT_LIMITS`.
        names: how errors name the two photos.
        pool: the threads (two: one per photo) the photos and then their eyes run in.
        pupils: also find both pupils in both photos (MediaPipe iris model, when installed) and
            triangulate them: the direct IPD measurement. Each eye is a task of ``pool``, queued
            as soon as its photo's points are known: they run beside the other photo's
            detection, the triangulation and ``on_landmarks``, and the eyes of the photo that
            needs more iris runs are shared between both threads.
        decode: how the JPEGs become pixels (:data:`DECODES`); the result is the same.
        on_landmarks: called with the result before its pupils are found (points, QA and crop
            final; ``pupils_*`` None), while the pool's threads find them: the node writes the
            operator's landmark preview there, so it does not wait for the iris model.
        texture_layout: (68, 2) the face texture layout's landmarks (the rig's ``p_ref``, texels):
            the crop is then shrunk to ``crop_px_per_texel`` crop px per texel where it has more
            (:func:`geometry.texture_resolution_crop`, ``crop_scale``); None keeps it at full
            resolution.
    Raises:
        LandmarkError: unreadable photo, size not matching the calibration, no face, a second large
            face, a face too small — the message names the photo.
    """
    from avatarbooth.cameras import Calibration, CalibrationError

    t_all = time.perf_counter()
    try:
        cal = calibration if isinstance(calibration, Calibration) else Calibration.from_dict(calibration)
    except CalibrationError as exc:
        raise LandmarkError(f"{exc} — the station calibration sent with the photos is unusable; "
                            "run `avatarbooth calibrate stereo` and capture again") from None
    backend_name = detector or DEFAULT_BACKEND
    get_backend(backend_name)  # load the model before the threads start (once per process)
    cams = [cal.c1, cal.c2]
    datas = [c1_jpeg, c2_jpeg]
    own_pool = pool is None
    pool = pool or ThreadPoolExecutor(2, thread_name_prefix="landmarks")
    # the photos' full decodes go into reused buffers, lent until the crop is cut and the pupils found
    buffers = [ExitStack(), ExitStack()]
    futs = [pool.submit(_detect_photo, datas[k], names[k], backend_name, cams[k].image_size, decode, buffers[k])
            for k in (0, 1)]
    eyes: dict[int, list] = {}
    try:
        for f in as_completed(futs):
            k = futs.index(f)
            if pupils and f.exception() is None and f.result()[1]:
                px, faces = f.result()[:2]
                eyes[k] = [pool.submit(_eye_pupil, px, faces[0], eye) for eye in (0, 1)]
        results = [f.result() for f in futs]
        r = _stereo_result(results, cal, limits, backend_name, names, t_all, texture_layout, crop_px_per_texel)
        if on_landmarks is not None:
            on_landmarks(r)   # e.g. the operator's preview, drawn while the pool's threads find the pupils
        if pupils:
            r = _with_pupils(r, [_photo_pupils(results[k], eyes.get(k, [])) for k in (0, 1)], cal, t_all)
        return r
    finally:
        wait(futs + [f for fs in eyes.values() for f in fs])   # nothing reads the buffers after this
        for stack in buffers:
            stack.close()
        if own_pool:
            pool.shutdown(wait=False)


def _triangulated_pupils(results: list, cal):
    """(pupils_2d (2, 2, 2), pupils_3d (2, 3), reprojection (2,)) from both photos' pupils, or Nones."""
    from avatarbooth.cameras import triangulate

    if results[0][2] is None or results[1][2] is None:
        return None, None, None
    pupils_2d = np.stack([results[0][2], results[1][2]])
    pupils_3d, err = triangulate(cal.c1, cal.c2, pupils_2d[0], pupils_2d[1])
    return pupils_2d, pupils_3d, err


def _per_photo(results: list, key: str, digits: int | None = 2) -> dict:
    """{c1, c2}: one entry of both photos' timings (0 when absent), rounded to ``digits``."""
    return {n: (round(results[k][3].get(key, 0.0), digits) if digits is not None else results[k][3].get(key, 0))
            for k, n in enumerate(("c1", "c2"))}


def _with_pupils(r: StereoLandmarks, results: list, cal, t_all: float) -> StereoLandmarks:
    """The stereo landmarks ``r`` completed with both photos' pupils (``results`` after
    :func:`_photo_pupils`): triangulated, and their times in ``timings_ms``."""
    r.pupils_2d, r.pupils_3d, r.pupils_reprojection_px = _triangulated_pupils(results, cal)
    r.timings_ms["pupils_ms"] = _per_photo(results, "pupils_ms")
    r.timings_ms["cpu_ms"] = _per_photo(results, "cpu_ms")
    r.timings_ms["pupils_cpu_ms"] = _per_photo(results, "pupils_cpu_ms")
    r.timings_ms["iris_runs"] = _per_photo(results, "iris_runs", None)
    r.timings_ms["landmarks_ms"] = r.timings_ms["total_ms"]   # the points, QA and crop were ready then
    r.timings_ms["total_ms"] = round(1000 * (time.perf_counter() - t_all), 2)
    return r


def _stereo_result(results: list, cal, limits: dict | None, backend_name: str, names: tuple[str, str],
                   t_all: float, texture_layout: np.ndarray | None = None,
                   crop_px_per_texel: float = 1.0) -> StereoLandmarks:
    """Triangulation, best camera, QA and the face crop from both photos' (PhotoPixels, faces, pupils, timings)."""
    from avatarbooth.cameras import triangulate

    t_detect = time.perf_counter()
    ratios = [check_faces(results[k][1], names[k], limits) for k in (0, 1)]
    p = np.stack([results[k][1][0].points for k in (0, 1)])
    q, err = triangulate(cal.c1, cal.c2, p[0], p[1])
    pupils_2d, pupils_3d, pupils_err = _triangulated_pupils(results, cal)
    centers = {"c1": cal.c1.center, "c2": cal.c2.center}
    L = {**geometry.DEFAULT_LIMITS, **(limits or {})}
    offset_deg = L.get("pitch_offset_deg", geometry.FACE_PLANE_PITCH_OFFSET_DEG)
    best, angles = geometry.best_camera(q, centers, offset_deg)
    b = 0 if best == "c1" else 1
    px = results[b][0]
    x0, y0, x1, y1 = geometry.face_crop_box(p[b], px.size)
    if texture_layout is None:
        crop, crop_points, crop_scale = px.cut(x0, y0, x1, y1).copy(), p[b] - [x0, y0], (1.0, 1.0)
    else:   # at the texture's resolution: 0.3–0.4 of the full-resolution bytes through the bus
        crop, crop_points, crop_scale = geometry.texture_resolution_crop(
            px.cut(x0, y0, x1, y1), p[b] - [x0, y0], texture_layout, crop_px_per_texel)
    # (either way the crop has its own pixels: the photo's buffer is reused after this call)
    lo, hi = np.floor(p[b].min(0)).astype(int), np.ceil(p[b].max(0)).astype(int)
    sharp = geometry.face_sharpness(px.cut(max(0, lo[0]), max(0, lo[1]), min(px.size[0], hi[0] + 1), min(px.size[1], hi[1] + 1)),
                                    float(hi[0] - lo[0]))
    n_faces = {"c1": len(results[0][1]), "c2": len(results[1][1])}
    qa = geometry.qa_checks(p[b], q, n_faces, max(ratios), sharp, err, L)
    yaw, pitch, roll = geometry.yaw_pitch_roll(geometry.face_frame(q, offset_deg))
    t_end = time.perf_counter()
    timings = {
        "decode_ms": {n: round(results[k][3]["decode_ms"], 2) for k, n in enumerate(("c1", "c2"))},
        "detect_ms": {n: round(results[k][3].get("detect_ms", 0.0), 2) for k, n in enumerate(("c1", "c2"))},
        "predict_ms": {n: round(results[k][3].get("predict_ms", 0.0), 2) for k, n in enumerate(("c1", "c2"))},
        "pupils_ms": {n: round(results[k][3].get("pupils_ms", 0.0), 2) for k, n in enumerate(("c1", "c2"))},
        "cpu_ms": {n: round(results[k][3].get("cpu_ms", 0.0), 2) for k, n in enumerate(("c1", "c2"))},
        # iris model runs per photo (two eyes: 2 when both irises sat near their first crop's centre)
        "iris_runs": {n: results[k][3].get("iris_runs", 0) for k, n in enumerate(("c1", "c2"))},
        # full-resolution megapixels decoded per photo (the face region; the whole photo is 18 MP)
        "decoded_mp": {n: round(results[k][3].get("decoded_px", 0) / 1e6, 2) for k, n in enumerate(("c1", "c2"))},
        "photos_ms": round(1000 * (t_detect - t_all), 2),
        "geometry_ms": round(1000 * (t_end - t_detect), 2),
        "total_ms": round(1000 * (t_end - t_all), 2),
    }
    return StereoLandmarks(
        points_2d=p, landmarks_3d=q, reprojection_px=err, best_camera=best, qa=qa, crop=crop,
        crop_offset=(int(x0), int(y0)), crop_points=crop_points, crop_scale=crop_scale,
        faces={n: [f.to_json() for f in results[k][1]] for k, n in enumerate(("c1", "c2"))},
        view_angles_deg={k: round(v, 2) for k, v in angles.items()},
        head_pose_deg={"yaw": round(yaw, 2), "pitch": round(pitch, 2), "roll": round(roll, 2)},
        backend=backend_name, pupils_2d=pupils_2d, pupils_3d=pupils_3d, pupils_reprojection_px=pupils_err,
        timings_ms=timings,
    )

