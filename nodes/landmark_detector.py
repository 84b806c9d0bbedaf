"""Landmark detector node: 68 points in both photos, 3-D landmarks, best camera, QA (paper §5.1).

Stage function :func:`detect_stereo_landmarks` (what ``avatarbooth process`` and the node call):

1. decode both JPEGs and detect the 68 iBUG points in each, in two threads (dlib and OpenCV
   release the GIL) — :mod:`avatarbooth.nodes.landmarks.backends`;
2. triangulate q_i from p_1,i and p_2,i with P_1, P_2 of the calibration, with each point's
   reprojection error (§5.1 first paragraph);
3. choose the best camera C_b from the head pose given by the outer eye corners and the nose base:
   the camera whose viewpoint is closest to the face direction (§5.1, Fig. 8);
4. capture QA {check, ok, value, limit, advice}; only no face or a second face of at least half the
   largest's area fails the capture (DESIGN QA);
5. cut the best camera's full-resolution face crop, so no later stage decodes an 18 MP JPEG again;
6. find both pupils in both photos (MediaPipe iris model on the 68-point eye corners) and
   triangulate them — the direct IPD measurement the face fitter reports (FaceLandmarks carries
   them in ``faces["pupils"]``).

Commands: ``avatarbooth landmarks IMAGE... [--backend dlib|mediapipe] --json``,
``avatarbooth landmarks-eval DIR --json`` (NME per image and backend), ``avatarbooth licences``,
``avatarbooth bench-face`` (18 MP benchmark of landmarks and the face fit).
"""
from __future__ import annotations

import json
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from avatarbooth.runtime import Node

from avatarbooth.nodes.landmarks.backends import (  # noqa: F401  (re-exported)
    BACKENDS, Face, LandmarkError, decode_image, get_backend, get_iris_model, read_image_file,
)
from avatarbooth.nodes.landmarks import geometry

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
    crop: np.ndarray                 # (h, w, 3) uint8 BGR, full resolution, from the best camera
    crop_offset: tuple[int, int]     # (x0, y0) of the crop in the best photo
    crop_points: np.ndarray          # (68, 2) in crop pixels
    faces: dict = field(default_factory=dict)       # per camera: [{box, score, points}]
    view_angles_deg: dict = field(default_factory=dict)
    head_pose_deg: dict = field(default_factory=dict)
    backend: str = DEFAULT_BACKEND
    pupils_2d: np.ndarray | None = None          # (2 cameras, 2 eyes [right, left], 2) pixels
    pupils_3d: np.ndarray | None = None          # (2, 3) station metres [subject's right, left]
    pupils_reprojection_px: np.ndarray | None = None
    timings_ms: dict = field(default_factory=dict)

    def pupils_dict(self) -> dict:
        """The pupils as plain lists (carried in FaceLandmarks.faces["pupils"])."""
        if self.pupils_3d is None:
            return {}
        return {"c1": self.pupils_2d[0].tolist(), "c2": self.pupils_2d[1].tolist(),
                "points_3d": self.pupils_3d.tolist(), "reprojection_px": self.pupils_reprojection_px.tolist(),
                "ipd_mm": round(1000.0 * float(np.linalg.norm(self.pupils_3d[0] - self.pupils_3d[1])), 3)}


def backend_for(params: dict | None) -> str:
    """Backend from launch parameters: ``backend``, or ``licence_clean: true`` -> mediapipe."""
    params = params or {}
    if params.get("licence_clean"):
        return LICENCE_CLEAN_BACKEND
    return str(params.get("backend") or DEFAULT_BACKEND)


def _detect_photo(data: bytes, where: str, backend_name: str, expected_size: tuple[int, int] | None,
                  pupils: bool = True):
    """Decode one photo, detect its faces and the largest face's pupils: -> (bgr, faces, pupils, timings)."""
    timings: dict = {}
    t0 = time.perf_counter()
    c0 = time.thread_time()
    bgr = decode_image(data, where)
    timings["decode_ms"] = 1000 * (time.perf_counter() - t0)
    if expected_size is not None:
        h, w = bgr.shape[:2]
        if (w, h) != tuple(expected_size):
            raise LandmarkError(f"{where}: the photo is {w}×{h} but the calibration expects {expected_size[0]}×{expected_size[1]} "
                                "— the camera's image size or orientation changed; recalibrate (`avatarbooth calibrate stereo`) "
                                "or set the camera back to the calibrated size")
    faces = get_backend(backend_name).detect(bgr, timings)
    pup = None
    iris = get_iris_model() if pupils and faces else None
    if iris is not None:
        t1 = time.perf_counter()
        pup = iris.pupils(bgr, faces[0].points)
        timings["pupils_ms"] = 1000 * (time.perf_counter() - t1)
    timings["cpu_ms"] = 1000 * (time.thread_time() - c0)  # this thread's CPU time: what an idle core would take
    return bgr, faces, pup, timings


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
                            pool: ThreadPoolExecutor | None = None, pupils: bool = True) -> StereoLandmarks:
    """Stereo landmarks, 3-D landmarks, best camera, QA and face crop of one capture (paper §5.1).

    Args:
        c1_jpeg, c2_jpeg: the JPEG bytes of the top and bottom camera.
        calibration: :class:`avatarbooth.cameras.Calibration` or its dict.
        detector: backend name ("dlib" default, "mediapipe").
        limits: QA limits overriding :data:`geometry.DEFAULT_LIMITS`.
        names: how errors name the two photos.
        pupils: also find both pupils in both photos (MediaPipe iris model, when installed) and
            triangulate them: the direct IPD measurement.
    Raises:
        LandmarkError: unreadable photo, size not matching the calibration, no face, a second large
            face, a face too small — the message names the photo.
    """
    from avatarbooth.cameras import Calibration, CalibrationError, triangulate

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
    try:
        futs = [pool.submit(_detect_photo, datas[k], names[k], backend_name, cams[k].image_size, pupils) for k in (0, 1)]
        results = [f.result() for f in futs]
    finally:
        if own_pool:
            pool.shutdown(wait=False)
    t_detect = time.perf_counter()
    ratios = [check_faces(results[k][1], names[k], limits) for k in (0, 1)]
    p = np.stack([results[k][1][0].points for k in (0, 1)])
    q, err = triangulate(cal.c1, cal.c2, p[0], p[1])
    pupils_2d = pupils_3d = pupils_err = None
    if results[0][2] is not None and results[1][2] is not None:
        pupils_2d = np.stack([results[0][2], results[1][2]])
        pupils_3d, pupils_err = triangulate(cal.c1, cal.c2, pupils_2d[0], pupils_2d[1])
    centers = {"c1": cal.c1.center, "c2": cal.c2.center}
    L = {**geometry.DEFAULT_LIMITS, **(limits or {})}
    offset_deg = L.get("pitch_offset_deg", geometry.FACE_PLANE_PITCH_OFFSET_DEG)
    best, angles = geometry.best_camera(q, centers, offset_deg)
    b = 0 if best == "c1" else 1
    bgr = results[b][0]
    x0, y0, x1, y1 = geometry.face_crop_box(p[b], (bgr.shape[1], bgr.shape[0]))
    crop = np.ascontiguousarray(bgr[y0:y1, x0:x1])
    crop_points = p[b] - [x0, y0]
    lo, hi = np.floor(p[b].min(0)).astype(int), np.ceil(p[b].max(0)).astype(int)
    sharp = geometry.face_sharpness(bgr[max(0, lo[1]):hi[1] + 1, max(0, lo[0]):hi[0] + 1], float(hi[0] - lo[0]))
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
        "photos_ms": round(1000 * (t_detect - t_all), 2),
        "geometry_ms": round(1000 * (t_end - t_detect), 2),
        "total_ms": round(1000 * (t_end - t_all), 2),
    }
    return StereoLandmarks(
        points_2d=p, landmarks_3d=q, reprojection_px=err, best_camera=best, qa=qa, crop=crop,
        crop_offset=(int(x0), int(y0)), crop_points=crop_points,
        faces={n: [f.to_json() for f in results[k][1]] for k, n in enumerate(("c1", "c2"))},
        view_angles_deg={k: round(v, 2) for k, v in angles.items()},
        head_pose_deg={"yaw": round(yaw, 2), "pitch": round(pitch, 2), "roll": round(roll, 2)},
        backend=backend_name, pupils_2d=pupils_2d, pupils_3d=pupils_3d, pupils_reprojection_px=pupils_err,
        timings_ms=timings,
    )


# ----------------------------------------------------------------------------- node

#: height in pixels of the operator console's landmark preview (DESIGN "Next": the QA advice and
#: landmark preview within a second)
PREVIEW_HEIGHT_PX = 480
PREVIEW_FILE = "landmarks_preview.jpg"


def draw_landmark_preview(crop: np.ndarray, points: np.ndarray, qa=None, *, height_px: int = PREVIEW_HEIGHT_PX,
                          quality: int = 85) -> bytes:
    """A small JPEG of the best camera's face crop with its 68 landmarks drawn, for the operator (§5.1 QA).

    crop: (h, w, 3) uint8 BGR full-resolution face crop; points: (68, 2) crop pixels (iBUG order);
    qa: the capture's QA list of ``{check, ok, ...}`` — the failing checks are named in a caption.
    Returns the JPEG bytes of an image ``height_px`` tall (width keeps the crop's aspect): the points as
    green dots joined per iBUG contour (jaw, brows, nose, eyes, lips), a red caption strip when a check fails.
    """
    import cv2

    crop = np.asarray(crop)
    if crop.ndim != 3 or crop.shape[2] != 3 or crop.shape[0] < 2 or crop.shape[1] < 2:
        raise ValueError(f"draw_landmark_preview: crop must be (h, w, 3) uint8 BGR, got shape {crop.shape}")
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    s = height_px / crop.shape[0]
    w = max(1, int(round(crop.shape[1] * s)))
    if s < 0.5:   # a full-resolution crop: nearest samples at twice the size, then a 2x2 box (<1 ms vs ~11 ms)
        crop = cv2.resize(crop, (2 * w, 2 * height_px), interpolation=cv2.INTER_NEAREST)
    img = cv2.resize(crop, (w, height_px), interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
    img = np.ascontiguousarray(img, dtype=np.uint8)
    p = pts * s   # pixel centres: (0, 0) is the centre of the top-left pixel, same for both scales up to s/2 px
    ok = np.isfinite(p).all(axis=1)
    shift = 4   # sub-pixel drawing: coordinates in 1/16 px
    q = np.round(np.where(ok[:, None], p, 0) * (1 << shift)).astype(np.int32)
    if len(q) == 68:
        contours = [(0, 17, False), (17, 22, False), (22, 27, False), (27, 31, False), (31, 36, False),
                    (36, 42, True), (42, 48, True), (48, 60, True), (60, 68, True)]
        for a, b, closed in contours:
            if ok[a:b].all():
                cv2.polylines(img, [q[a:b]], closed, (80, 200, 80), 1, cv2.LINE_AA, shift)
    r = max(2, int(round(height_px / 240)))
    for (x, y), good in zip(q, ok):
        if good:
            cv2.circle(img, (int(x), int(y)), r << shift, (0, 255, 0), -1, cv2.LINE_AA, shift)
    failing = [str(item.get("check", "")) for item in (qa or []) if isinstance(item, dict) and not item.get("ok", True)]
    if failing:
        text = "check: " + ", ".join(failing)
        scale = 0.5 * height_px / 480
        (tw, th), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
        bar = th + base + 8
        img[-bar:] = (img[-bar:] * 0.35).astype(np.uint8)
        img[-bar:, :, 2] = np.maximum(img[-bar:, :, 2], 110)
        cv2.putText(img, text, (6, height_px - base - 4), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1, cv2.LINE_AA)
    good_jpeg, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not good_jpeg:
        raise ValueError("draw_landmark_preview: OpenCV could not encode the preview JPEG")
    return buf.tobytes()


def preview_path(store, capture_id: str):
    """STORE/<capture_id>/landmarks_preview.jpg, or None without a store or with an id that names no folder."""
    from pathlib import Path

    if not store or not capture_id or "/" in capture_id or "\\" in capture_id or capture_id in (".", ".."):
        return None
    return Path(store) / capture_id / PREVIEW_FILE


class LandmarkDetector(Node):
    """StereoPair -> FaceLandmarks (replicable). Parameters: ``backend`` (dlib|mediapipe),
    ``licence_clean`` (true selects mediapipe), ``limits`` (or ``qa``: QA limits, see geometry.DEFAULT_LIMITS),
    ``store`` (optional capture store: the landmark preview for the operator console is written to
    STORE/<capture_id>/landmarks_preview.jpg before FaceLandmarks is published; none without a store)."""

    name = "landmark_detector"
    inputs = ["StereoPair"]
    outputs = ["FaceLandmarks"]

    def setup(self):
        self.backend = backend_for(self.params)
        self.limits = dict(self.params.get("limits") or self.params.get("qa") or {})
        get_backend(self.backend)  # one model load per process
        get_iris_model()
        self.pool = ThreadPoolExecutor(2, thread_name_prefix="landmarks")
        self.store = self.params.get("store") or None

    def teardown(self):
        self.pool.shutdown(wait=False)

    def process(self, inputs, ctx):
        from avatarbooth.messages import FaceLandmarks
        from avatarbooth.runtime import StageFailure

        pair = inputs["StereoPair"]
        try:
            r = detect_stereo_landmarks(bytes(pair.c1_jpeg), bytes(pair.c2_jpeg), pair.calibration, self.backend,
                                        self.limits, pool=self.pool, pupils=bool(self.params.get("pupils", True)))
        except LandmarkError as exc:
            raise StageFailure(str(exc)) from None
        for item in r.qa:
            if not item["ok"]:
                ctx.log(f"QA: {item['advice']}", level="warning", check=item["check"])
        timings = dict(r.timings_ms)
        path = preview_path(self.store, ctx.capture_id)
        if path is not None:
            t0 = time.perf_counter()
            try:
                from avatarbooth.recording import write_bytes_atomic

                path.parent.mkdir(parents=True, exist_ok=True)
                write_bytes_atomic(path, draw_landmark_preview(r.crop, r.crop_points, r.qa))
            except (OSError, ValueError) as exc:   # the preview is for the operator only: never fail the capture
                ctx.log(f"landmark preview not written to {path}: {exc}", level="warning")
            timings["preview_ms"] = round(1000 * (time.perf_counter() - t0), 2)
        return [FaceLandmarks(
            points_2d=r.points_2d.astype(np.float32), landmarks_3d=r.landmarks_3d.astype(np.float64),
            reprojection_px=r.reprojection_px.astype(np.float32), best_camera=r.best_camera, qa=r.qa,
            crop=r.crop, crop_offset=[int(v) for v in r.crop_offset], crop_points=r.crop_points.astype(np.float32),
            calibration=pair.calibration, faces={**r.faces, "pupils": r.pupils_dict()},
            timings_ms={**timings, "backend": r.backend, "view_angles_deg": r.view_angles_deg,
                        "head_pose_deg": r.head_pose_deg},
        )]


# ----------------------------------------------------------------------------- commands

def cmd_landmarks(args) -> int:
    """``avatarbooth landmarks IMAGE...``: faces with 68 points per image."""
    try:
        backend = get_backend(args.backend)
    except LandmarkError as exc:
        print(f"avatarbooth landmarks: {exc}", file=sys.stderr)
        return 1
    out = []
    failed = False
    for path in args.images:
        row: dict = {"image": path, "faces": [], "timings_ms": {}}
        t0 = time.perf_counter()
        try:
            img = read_image_file(path)
            row["timings_ms"]["decode_ms"] = round(1000 * (time.perf_counter() - t0), 2)
            t = {}
            faces = backend.detect(img, t)
            row["timings_ms"].update({k: round(v, 2) if isinstance(v, float) else v for k, v in t.items()})
            row["faces"] = [f.to_json() for f in faces]
            row["image_size"] = [int(img.shape[1]), int(img.shape[0])]
            if not faces:
                row["error"] = f"no face found in {path}"
        except LandmarkError as exc:
            row["error"] = str(exc)
            failed = True
        row["timings_ms"]["total_ms"] = round(1000 * (time.perf_counter() - t0), 2)
        out.append(row)
    result = {"backend": args.backend, "images": out}
    if args.json:
        print(json.dumps(result))
    else:
        for row in out:
            if "error" in row:
                print(f"{row['image']}: {row['error']}")
            else:
                for f in row["faces"]:
                    print(f"{row['image']}: face {f['box']} score {f['score']:.2f}, 68 points "
                          f"({row['timings_ms']['total_ms']:.0f} ms)")
    for row in out:
        if "error" in row and not args.json:
            print(f"avatarbooth landmarks: {row['error']}", file=sys.stderr)
    return 1 if failed else 0


def cmd_landmarks_eval(args) -> int:
    """``avatarbooth landmarks-eval DIR``: NME per image and backend."""
    from avatarbooth.nodes.landmarks.evaluate import evaluate_backends

    try:
        r = evaluate_backends(args.dir, tuple(args.backend or BACKENDS))
    except LandmarkError as exc:
        print(f"avatarbooth landmarks-eval: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(r))
    else:
        names = list(r["mean_nme"])
        print("image".ljust(40) + "".join(n.rjust(12) for n in names))
        for row in r["images"]:
            print(row["image"][-40:].ljust(40) + "".join(
                (f"{row['nme'][n]:.4f}" if row["nme"][n] is not None else "—").rjust(12) for n in names))
        print("mean (images all found)".ljust(40) + "".join(
            (f"{r['mean_nme'][n]:.4f}" if r["mean_nme"][n] is not None else "—").rjust(12) for n in names))
        print(f"most accurate: {r['best']}")
    return 0


def cmd_licences(args) -> int:
    from avatarbooth.licences import licence_report

    r = licence_report(licence_clean=args.licence_clean)
    if args.json:
        print(json.dumps(r))
    else:
        print(f"models and assets in use ({'licence-clean set' if r['licence_clean'] else 'default set'}):")
        for item in r["items"]:
            flag = "" if item["commercial_use"] else "  [NOT for commercial use]"
            print(f"- {item['name']} ({item['used_by']}): {item['licence']}{flag}\n    {item['terms']}")
        if r["warnings"]:
            print("\n".join(["", *r["warnings"]]))
    return 0


def cmd_bench_face(args) -> int:
    from avatarbooth.nodes.landmarks.bench import run_bench

    try:
        r = run_bench(repeats=args.repeats, backend=args.backend)
    except LandmarkError as exc:
        print(f"avatarbooth bench-face: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(r))
    else:
        print(f"load average {r['load_average_1min']} on {r['cpu_count']} cores; {r['photos']['size']} JPEGs of "
              f"{r['photos']['jpeg_bytes'][0] / 1e6:.1f} MB, backend {r['backend']}")
        for title, stages in (("wall", r["stages"]), ("CPU estimate, 2 idle cores", r["cpu_estimate_idle_2_cores"])):
            print(title)
            for k, v in stages.items():
                print(f"  {k:10s} p50 {v['p50_s']:.3f} s  min {v['min_s']:.3f} s  max {v['max_s']:.3f} s   budget ≤ {v['budget_s']} s"
                      f"   paper {v['paper_s']} s   {'OK' if v['within_budget'] else 'OVER BUDGET'}")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("landmarks", help="68-point facial landmarks of photos (paper §5.1)")
    p.add_argument("images", nargs="+", metavar="IMAGE")
    p.add_argument("--backend", choices=BACKENDS, default=DEFAULT_BACKEND,
                   help=f"landmark detector (default {DEFAULT_BACKEND}; mediapipe is the licence-clean one)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_landmarks)

    p = subparsers.add_parser("landmarks-eval", help="landmark NME per image and backend on annotated photos (.pts/.ljson)")
    p.add_argument("dir", metavar="DIR")
    p.add_argument("--backend", choices=BACKENDS, action="append", help="only this backend (repeatable)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_landmarks_eval)

    p = subparsers.add_parser("licences", help="every model and asset in use with its licence terms")
    p.add_argument("--licence-clean", action="store_true", help="the set used with `licence_clean: true`")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_licences)

    p = subparsers.add_parser("bench-face", help="benchmark landmarks (18 MP JPEGs) and the face fit against the budgets")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--backend", choices=BACKENDS, default=DEFAULT_BACKEND)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_bench_face)
