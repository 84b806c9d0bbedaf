"""68-point landmark detectors (paper §5.1: "two sets of 2D facial landmarks p_1,i and p_2,i").

The paper uses OpenFace; we offer two backends with the same output, the iBUG 68-point layout
(0-based, jaw 0–16, brows 17–26, nose 27–35, subject's right eye 36–41, left eye 42–47, lips
48–67) in full-resolution pixel coordinates ((0, 0) = centre of the top-left pixel):

- ``dlib``: HOG face detection on a reduced image (1/8 of an 18 MP photo, falling back to 1/4
  and 1/2), then dlib's 68-point shape predictor (Kazemi & Sullivan 2014, the model of
  ``face_recognition_models``) at full resolution. The model was trained on iBUG 300-W, whose
  terms exclude commercial use (see ``avatarbooth licences``).
- ``mediapipe``: BlazeFace (``face_detection_short_range.tflite``) and the 468-point face mesh
  (``face_landmark.tflite``), both Apache-2.0, run by OpenCV's TFLite importer (no TensorFlow),
  then mapped to the 68 points with the published correspondence of P. Yan,
  "Mediapipe_2_Dlib_Landmarks" (2024). The ``.tflite`` files ship in ``assets/models/mediapipe``
  (:mod:`avatarbooth.models`; origin and licence in ``assets/models/LICENSES.md``).

Models are loaded once per process; both backends may be called from several threads at once
(dlib releases the GIL; OpenCV nets and dlib HOG detectors are kept one per thread).
"""
from __future__ import annotations

import math
import os
import threading
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from avatarbooth.imagesize import check_image_header

BACKENDS = ("dlib", "mediapipe")
N_POINTS = 68
#: outer eye corners (0-based), the NME normaliser and the head-pose points with the nose base
OUTER_EYE_CORNERS = (36, 45)
NOSE_BASE = 33


class LandmarkError(ValueError):
    """A photo cannot give landmarks (no face, unreadable JPEG, ...); the message names the photo
    and what the operator should do. The landmark node turns it into a StageFailure."""


@dataclass
class Face:
    """One detected face.

    Attributes:
        box: (x0, y0, x1, y1) detection box, full-resolution pixels.
        score: detector confidence (dlib: HOG SVM margin; mediapipe: probability).
        points: (68, 2) float64 iBUG landmarks, full-resolution pixels.
    """

    box: tuple[float, float, float, float]
    score: float
    points: np.ndarray
    extra: dict = field(default_factory=dict)

    @property
    def area(self) -> float:
        x0, y0, x1, y1 = self.box
        return max(0.0, x1 - x0) * max(0.0, y1 - y0)

    def to_json(self) -> dict:
        return {
            "box": [round(float(v), 2) for v in self.box],
            "score": round(float(self.score), 4),
            "points": np.round(self.points, 2).tolist(),
        }


# ----------------------------------------------------------------------------- decoding

#: the largest photo decoded (the station's DSLRs give 18 MP; a bigger header is a corrupt file)
MAX_PHOTO_PIXELS = 100_000_000


def decode_image(data: bytes, where: str = "photo") -> np.ndarray:
    """JPEG (or PNG/PPM) bytes -> (H, W, 3) uint8 BGR, EXIF orientation applied.

    Raises LandmarkError naming ``where`` for empty, non-image, corrupt or truncated files. A
    JPEG must end with its EOI marker: OpenCV decodes a truncated file into a grey-padded image
    without an error, which would give wrong landmarks silently.
    """
    import cv2

    data = bytes(data) if not isinstance(data, (bytes, bytearray)) else data
    if not data:
        raise LandmarkError(f"{where}: the file is empty; capture again (check the camera's card and cable)")
    is_jpeg = data[:2] == b"\xff\xd8"
    if is_jpeg and not data.rstrip(b"\x00")[-2:] == b"\xff\xd9":
        raise LandmarkError(f"{where}: the JPEG is truncated (no end-of-image marker, {len(data)} bytes); "
                            "the transfer from the camera was cut off — capture again")
    check_image_header(data, MAX_PHOTO_PIXELS, where, LandmarkError)
    try:
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    except cv2.error:
        img = None
    if img is None:
        kind = "JPEG" if is_jpeg else "image (not a JPEG)"
        raise LandmarkError(f"{where}: not a readable {kind}; the file is corrupt — capture again")
    return img


def read_image_file(path: str | os.PathLike) -> np.ndarray:
    """Read an image file into (H, W, 3) BGR, raising LandmarkError naming the path."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise LandmarkError(f"{p}: cannot read ({exc.strerror})") from None
    return decode_image(data, str(p))


# ----------------------------------------------------------------------------- dlib

def dlib_model_path(kind: str = "68") -> Path:
    """Path of dlib's shape predictor ``kind`` ("68" or "5"); LandmarkError naming how to install it."""
    from avatarbooth.models import ModelMissing, dlib_shape_predictor

    try:
        return dlib_shape_predictor(int(kind))
    except ModelMissing as exc:
        raise LandmarkError(f"{exc} (or choose --backend mediapipe / licence_clean: true)") from None


_lock = threading.RLock()


class ObjectPool:
    """Objects that must not be shared between threads at once (dlib HOG detectors, cv2.dnn nets)
    but are costly to build: ``with pool.take() as obj`` lends one, building another only when
    all are in use."""

    def __init__(self, factory) -> None:
        import queue

        self._factory = factory
        self._free: "queue.SimpleQueue" = queue.SimpleQueue()
        self._free.put(factory())

    def take(self):
        import contextlib
        import queue

        @contextlib.contextmanager
        def lend():
            try:
                obj = self._free.get_nowait()
            except queue.Empty:
                obj = self._factory()
            try:
                yield obj
            finally:
                self._free.put(obj)

        return lend()
_predictors: dict[str, object] = {}


def dlib_shape_predictor(kind: str = "68"):
    """The dlib shape predictor, loaded once per process (≈0.8 s for the 68-point model)."""
    with _lock:
        if kind not in _predictors:
            import dlib

            _predictors[kind] = dlib.shape_predictor(str(dlib_model_path(kind)))
        return _predictors[kind]


def detection_factors(shape: tuple[int, int], first_min_px: int = 600) -> list[int]:
    """Image reduction factors to try for face detection, coarsest first.

    An 18 MP photo (5184 px long side) gives [8, 4, 2]: detect at 1/8, fall back to 1/4, 1/2. A
    photo whose long side is under 8·600 px starts at the coarsest of 4, 2 that keeps
    ``first_min_px``, and photos under 4·600 px are searched at full size only.
    """
    long_side = max(shape[:2])
    if long_side < 4 * first_min_px:
        return [1]
    return [f for f in (8, 4, 2) if long_side / f >= first_min_px]


class DlibBackend:
    """dlib HOG detection at reduced resolution + 68-point shape prediction at full resolution."""

    name = "dlib"
    #: HOG SVM margin below which a detection besides the strongest is ignored (clutter)
    min_score = 0.25
    #: when no detection reaches the SVM threshold at any scale, the strongest response above this
    weak_threshold = -0.35
    #: when HOG finds nothing, or nothing above confident_score, boxes from MediaPipe's detector
    #: and mesh are added for the faces HOG missed
    fallback_detector = True
    confident_score = 0.5
    #: mean point distance between dlib's shape and MediaPipe's mesh (fraction of the outer eye
    #: corners' distance) above which the mesh's points replace dlib's on a fallback face
    shape_disagreement = 0.15

    def __init__(self) -> None:
        import dlib

        self.predictor = dlib_shape_predictor("68")
        # HOG detectors are not thread-safe and take ≈0.25 s to build: a pool shared by all threads
        self._detectors = ObjectPool(dlib.get_frontal_face_detector)

    def _run_detector(self, gray: np.ndarray, upsample: int, threshold: float = 0.0):
        with self._detectors.take() as det:
            return det.run(gray, upsample, threshold)

    def detect(self, bgr: np.ndarray, timings: dict | None = None) -> list[Face]:
        """(H, W, 3) uint8 BGR -> faces with 68 points, largest first."""
        import cv2

        def reduced(factor):
            small = bgr if factor == 1 else cv2.resize(bgr, (bgr.shape[1] // factor, bgr.shape[0] // factor),
                                                       interpolation=cv2.INTER_AREA)
            return cv2.cvtColor(small, cv2.COLOR_BGR2GRAY)

        return self.detect_views(bgr.shape[:2], reduced, lambda x0, y0, x1, y1: cv2.cvtColor(
            bgr[y0:y1, x0:x1], cv2.COLOR_BGR2GRAY), timings, full=lambda: bgr)

    def detect_views(self, size_hw: tuple[int, int], reduced, region, timings: dict | None = None,
                     full=None) -> list[Face]:
        """Faces with 68 points, largest first, from two views of one photo of ``size_hw`` (H, W):
        ``reduced(factor)`` -> the grey photo at 1/factor (detection), ``region(x0, y0, x1, y1)`` ->
        the full-resolution grey pixels of that box (the shape predictor), ``full()`` -> the whole
        full-resolution BGR photo (only asked for when the HOG detector is unsure and MediaPipe's
        detector is consulted; None disables that fallback)."""
        import time

        import dlib

        timings = {} if timings is None else timings
        t0 = time.perf_counter()
        rects: list = []
        scores: list = []
        factor = 1
        first = None
        for factor in detection_factors(size_hw):
            small = reduced(factor)
            upsample = 1 if factor == 1 and max(small.shape) < 1000 else 0  # small photos: find small faces
            first = first or (factor, small, upsample)
            rects, scores, _ = self._run_detector(small, upsample)
            if len(rects):
                break
        if not len(rects) and first is not None:
            # nothing at the SVM's own threshold: take the strongest weak response (down to
            # weak_threshold) at the first scale — an unusual face is still the subject
            factor, small, upsample = first
            rects, scores, _ = self._run_detector(small, upsample, self.weak_threshold)
            if len(rects):
                k = int(np.argmax(scores))
                rects, scores = [rects[k]], [scores[k]]
        rects = [_Rect(((r.left()) * factor, r.top() * factor, (r.right() + 1) * factor - 1,
                        (r.bottom() + 1) * factor - 1)) for r in rects]
        scores = list(scores)
        sources = ["dlib"] * len(rects)
        if self.fallback_detector and full is not None and (not len(rects) or max(scores) < self.confident_score):
            # no or only weak HOG responses (dark or side-lit faces, glasses, beards): MediaPipe's
            # detector and mesh give boxes for the faces no HOG box covers, dlib's shape model the
            # points (chosen by NME on annotated photos, docs/FACE_FIT.md "Landmarks")
            for r, sc in zip(*mediapipe_boxes_for_dlib(full())):
                if not any(_box_iou(r, q) > 0.3 for q in rects):
                    rects.append(r)
                    scores.append(sc)
                    sources.append("mediapipe")
        timings["detect_ms"] = timings.get("detect_ms", 0.0) + 1000 * (time.perf_counter() - t0)
        timings["detect_factor"] = factor
        factor = 1  # the boxes are in full-resolution pixels now
        t1 = time.perf_counter()
        faces = []
        if len(rects):
            # weak HOG responses (margin < min_score) are clutter, unless nothing stronger was found
            top = max(scores)
            kept = [(r, s, b) for r, s, b in zip(rects, scores, sources) if s >= self.min_score or s == top or b != "dlib"]
            rects, scores, sources = [r for r, _, _ in kept], [s for _, s, _ in kept], [b for _, _, b in kept]
        for r, s, boxes_from in zip(rects, scores, sources):
            # dlib boxes are inclusive pixel ranges at the reduced scale; map their edges
            x0, y0 = r.left() * factor, r.top() * factor
            x1, y1 = (r.right() + 1) * factor - 1, (r.bottom() + 1) * factor - 1
            # predict on a grey copy of the box grown by half its size (not the whole 18 MP photo);
            # the predictor's pixel features lie within that region
            mx, my = (x1 - x0) // 2, (y1 - y0) // 2
            rx0, ry0 = max(0, x0 - mx), max(0, y0 - my)
            rx1, ry1 = min(size_hw[1], x1 + mx + 1), min(size_hw[0], y1 + my + 1)
            gray = region(rx0, ry0, rx1, ry1)
            shape = self.predictor(gray, dlib.rectangle(int(x0 - rx0), int(y0 - ry0), int(x1 - rx0), int(y1 - ry0)))
            pts = np.array([[p.x + rx0, p.y + ry0] for p in shape.parts()], dtype=np.float64)
            extra = {} if boxes_from == "dlib" else {"box_from": boxes_from}
            mp = getattr(r, "points", None)
            if mp is not None:
                # dlib's shape model against MediaPipe's mesh on the same face: where they disagree
                # by more than shape_disagreement (of the outer-eye-corner distance), dlib's shape
                # model has failed (it did at 0.39 NME on a side-lit face with glasses, where the
                # mesh's points were at 0.11): the mesh's points are kept
                iod = float(np.linalg.norm(mp[OUTER_EYE_CORNERS[0]] - mp[OUTER_EYE_CORNERS[1]]))
                extra["shape_disagreement"] = round(float(np.mean(np.linalg.norm(pts - mp, axis=1))) / max(iod, 1e-9), 4)
                if extra["shape_disagreement"] > self.shape_disagreement:
                    pts, extra["points_from"] = np.asarray(mp, np.float64), "mediapipe"
            faces.append(Face((float(x0), float(y0), float(x1), float(y1)), float(s), pts, extra))
        timings["predict_ms"] = timings.get("predict_ms", 0.0) + 1000 * (time.perf_counter() - t1)
        faces.sort(key=lambda f: -f.area)
        return faces


#: the dlib detector's box against the bounding box of MediaPipe's 68 points: centre offset and
#: size as fractions of that box's (width, height), the mean over the 8 photos of
#: ../shared/data/faces_68pt both detect (sd 0.07, 0.04, 0.04, 0.09)
MEDIAPIPE_BOX_TO_DLIB = (0.009, -0.077, 1.002, 1.091)


def dlib_box_of_points(points: np.ndarray) -> tuple[int, int, int, int]:
    """(x0, y0, x1, y1) inclusive pixels: the box dlib's detector would give a face whose 68
    points (as MediaPipe finds them, (68, 2) px) are ``points`` (:data:`MEDIAPIPE_BOX_TO_DLIB`)."""
    lo, hi = np.min(points, 0), np.max(points, 0)
    size = hi - lo
    dx, dy, sx, sy = MEDIAPIPE_BOX_TO_DLIB
    c = 0.5 * (lo + hi) + np.array([dx, dy]) * size
    half = 0.5 * np.array([sx, sy]) * size
    return int(round(c[0] - half[0])), int(round(c[1] - half[1])), int(round(c[0] + half[0])), int(round(c[1] + half[1]))


def _box_iou(a, b) -> float:
    """Intersection over union of two boxes with left/top/right/bottom()."""
    ix = max(0, min(a.right(), b.right()) - max(a.left(), b.left()))
    iy = max(0, min(a.bottom(), b.bottom()) - max(a.top(), b.top()))
    area = lambda r: max(0, r.right() - r.left()) * max(0, r.bottom() - r.top())  # noqa: E731
    inter = ix * iy
    return inter / max(1e-9, area(a) + area(b) - inter)


class _Rect:
    """The part of ``dlib.rectangle``'s interface DlibBackend.detect reads."""

    def __init__(self, box, points: np.ndarray | None = None) -> None:
        self._b = box
        self.points = points  # (68, 2) MediaPipe's points when the box came from its mesh

    def left(self):
        return self._b[0]

    def top(self):
        return self._b[1]

    def right(self):
        return self._b[2]

    def bottom(self):
        return self._b[3]


def mediapipe_boxes_for_dlib(bgr: np.ndarray) -> tuple[list, list]:
    """(rects, scores): dlib-style boxes of the faces MediaPipe finds (its mesh's 68 points,
    :func:`dlib_box_of_points`), for dlib's shape model where its HOG detector finds nothing."""
    faces = get_backend("mediapipe").detect(bgr)
    return [_Rect(dlib_box_of_points(f.points), f.points) for f in faces], [float(f.score) for f in faces]


# ----------------------------------------------------------------------------- MediaPipe

#: MediaPipe face-mesh index (or the two averaged) for each iBUG point, 0-based in both. Base:
#: P. Yan, Mediapipe_2_Dlib_Landmarks (2024), github.com/PeizhiYan/Mediapipe_2_Dlib_Landmarks.
#: Two changes, chosen by NME on ../shared/data/faces_68pt (so that set's figure is optimistic:
#: Yan's table as published measured 0.070 mean, this one 0.063): the jaw is the other widely
#: published contour (127, 234, 132, 58, 172, 150, 149, 148, 152, ...; Yan's sits ≈0.1 IOD
#: too high along the jaw), and each brow point is the middle of the brow's upper and lower
#: mesh contours rather than its upper edge.
MEDIAPIPE_TO_IBUG68 = (
    (127,), (234,), (132,), (58,), (172,), (150,), (149,), (148,), (152,), (377,), (378,),
    (379,), (397,), (288,), (361,), (454,), (356,),                           # jaw 0-16
    (70, 46), (63, 53), (105, 52), (66, 65), (107, 55),                       # right brow 17-21
    (336, 285), (296, 295), (334, 282), (293, 283), (300, 276),               # left brow 22-26
    (168, 6), (197, 195), (5,), (4,), (75,), (97,), (2,), (326,), (305,),     # nose 27-35
    (33,), (160,), (158,), (133,), (153,), (144,),                            # right eye 36-41
    (362,), (385,), (387,), (263,), (373,), (380,),                           # left eye 42-47
    (61,), (39,), (37,), (0,), (267,), (269,), (291,),                        # upper outer lip 48-54
    (321,), (314,), (17,), (84,), (91,),                                      # lower outer lip 55-59
    (78,), (82,), (13,), (312,), (308,),                                      # upper inner lip 60-64
    (317,), (14,), (87,),                                                     # lower inner lip 65-67
)


def mediapipe_to_ibug68(mesh: np.ndarray) -> np.ndarray:
    """(468, D) face-mesh points -> (68, D) iBUG points (averaging the paired indices)."""
    a = np.array([m[0] for m in MEDIAPIPE_TO_IBUG68])
    b = np.array([m[-1] for m in MEDIAPIPE_TO_IBUG68])
    return 0.5 * (mesh[a] + mesh[b])


def mediapipe_model_dir() -> Path:
    """Folder holding the MediaPipe .tflite files (shipped in assets/models/mediapipe, Apache-2.0)."""
    from avatarbooth.models import model_file

    return model_file("mediapipe/face_landmark.tflite").parent


def ssd_anchors(input_size: int = 128, strides=(8, 16, 16, 16)) -> np.ndarray:
    """(896, 2) BlazeFace anchor centres in [0, 1] (MediaPipe ssd_anchors_calculator, 2 per cell
    per layer, fixed anchor size)."""
    anchors = []
    i = 0
    while i < len(strides):
        j = i
        while j < len(strides) and strides[j] == strides[i]:
            j += 1
        n = 2 * (j - i)
        fm = math.ceil(input_size / strides[i])
        ys, xs = np.meshgrid((np.arange(fm) + 0.5) / fm, (np.arange(fm) + 0.5) / fm, indexing="ij")
        cells = np.stack([xs.ravel(), ys.ravel()], 1)
        anchors.append(np.repeat(cells, n, axis=0))
        i = j
    return np.concatenate(anchors)


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-np.clip(x, -80, 80)))


def nms(boxes: np.ndarray, scores: np.ndarray, iou: float = 0.3) -> list[int]:
    """Indices kept by greedy non-maximum suppression; boxes (N, 4) x0, y0, x1, y1."""
    order = list(np.argsort(-scores))
    keep = []
    area = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    while order:
        i = order.pop(0)
        keep.append(i)
        rest = np.array(order, dtype=int)
        if not len(rest):
            break
        xx0 = np.maximum(boxes[i, 0], boxes[rest, 0])
        yy0 = np.maximum(boxes[i, 1], boxes[rest, 1])
        xx1 = np.minimum(boxes[i, 2], boxes[rest, 2])
        yy1 = np.minimum(boxes[i, 3], boxes[rest, 3])
        inter = np.clip(xx1 - xx0, 0, None) * np.clip(yy1 - yy0, 0, None)
        ov = inter / (area[i] + area[rest] - inter + 1e-12)
        order = [int(k) for k, o in zip(rest, ov) if o < iou]
    return keep


def roi_affine(center: np.ndarray, size: float, angle: float, out: int) -> np.ndarray:
    """(2, 3) affine mapping image pixels into an ``out``² tensor of a square ROI of side ``size``
    centred at ``center``, rotated by ``angle`` radians (the face's roll, image y down)."""
    c, s = math.cos(angle), math.sin(angle)
    k = out / size
    # rotate the image by -angle about the centre, scale, move the centre to the tensor centre
    A = k * np.array([[c, s], [-s, c]])
    b = np.array([out / 2, out / 2]) - A @ np.asarray(center, float)
    return np.hstack([A, b[:, None]])


class MediaPipeBackend:
    """BlazeFace + MediaPipe face mesh under cv2.dnn (OpenCV 5 TFLite importer), mapped to 68 points."""

    name = "mediapipe"
    detect_size = 128
    mesh_size = 192
    min_score = 0.5

    def __init__(self) -> None:
        self.model_dir = mediapipe_model_dir()
        self.anchors = ssd_anchors(self.detect_size)
        self._nets = ObjectPool(self._load_nets)  # one set per concurrent thread (cv2.dnn.Net is not thread-safe)

    def _load_nets(self) -> dict:
        import cv2

        return {name: cv2.dnn.readNetFromTFLite(str(self.model_dir / f))
                for name, f in (("short", "face_detection_short_range.tflite"), ("mesh", "face_landmark.tflite"))}

    def _detect_boxes(self, rgb: np.ndarray, net_name: str) -> list[tuple[np.ndarray, float, np.ndarray]]:
        """BlazeFace on the whole (letterboxed) image: [(box (4,), score, keypoints (6, 2))] in pixels."""
        import cv2

        h, w = rgb.shape[:2]
        n = self.detect_size
        scale = n / max(h, w)
        sw, sh = max(1, round(w * scale)), max(1, round(h * scale))
        small = cv2.resize(rgb, (sw, sh), interpolation=cv2.INTER_AREA)
        canvas = np.zeros((n, n, 3), np.uint8)
        ox, oy = (n - sw) // 2, (n - sh) // 2
        canvas[oy:oy + sh, ox:ox + sw] = small
        blob = (canvas.astype(np.float32) / 127.5 - 1.0).transpose(2, 0, 1)[None]
        with self._nets.take() as nets:
            net = nets[net_name]
            net.setInput(np.ascontiguousarray(blob))
            reg, cls = net.forward(["regressors", "classificators"])
        reg = reg.reshape(-1, 16) / n
        scores = _sigmoid(cls.reshape(-1))
        sel = np.nonzero(scores > self.min_score)[0]
        if not len(sel):
            return []
        reg = reg[sel]
        ctr = reg[:, :2] + self.anchors[sel]
        wh = reg[:, 2:4]
        kps = reg[:, 4:].reshape(-1, 6, 2) + self.anchors[sel][:, None]
        boxes = np.hstack([ctr - wh / 2, ctr + wh / 2]) * n
        kps = kps * n
        # tensor pixels -> image pixels
        off = np.array([ox, oy], float)
        boxes = ((boxes.reshape(-1, 2, 2) - off) / scale).reshape(-1, 4)
        kps = (kps - off) / scale
        keep = nms(boxes, scores[sel])
        return [(boxes[k], float(scores[sel][k]), kps[k]) for k in keep]

    def _detect_multiscale(self, rgb: np.ndarray) -> list[tuple[np.ndarray, float, np.ndarray]]:
        """BlazeFace on the whole image, then (when nothing is found: faces under ≈1/8 of the
        image are too small for the 128² input) on overlapping square tiles of 1/2 and 1/4 of
        the long side."""
        dets = self._detect_boxes(rgb, "short")
        if dets:
            return dets
        h, w = rgb.shape[:2]
        for div in (2, 4):
            win = max(64, max(h, w) // div)
            step = win // 2
            found = []
            for y in range(0, max(1, h - step), step):
                for x in range(0, max(1, w - step), step):
                    tile = rgb[y:y + win, x:x + win]
                    for b, sc, k in self._detect_boxes(tile, "short"):
                        found.append((b + [x, y, x, y], sc, k + [x, y]))
            if found:
                boxes = np.array([b for b, _, _ in found])
                scores = np.array([sc for _, sc, _ in found])
                return [found[i] for i in nms(boxes, scores)]
        return []

    def _mesh(self, bgr: np.ndarray, center, size: float, angle: float) -> tuple[np.ndarray, float]:
        """Face mesh in a rotated square ROI -> ((468, 3) image pixels (x, y, z·scale), face score)."""
        import cv2

        m = self.mesh_size
        A = roi_affine(center, size, angle, m)
        patch = cv2.warpAffine(bgr, A, (m, m), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        blob = (patch[..., ::-1].astype(np.float32) / 255.0).transpose(2, 0, 1)[None]
        with self._nets.take() as nets:
            net = nets["mesh"]
            net.setInput(np.ascontiguousarray(blob))
            pts, flag = net.forward(net.getUnconnectedOutLayersNames())
        pts = pts.reshape(-1, 3)[:468].astype(np.float64)
        Ainv = cv2.invertAffineTransform(A)
        xy = pts[:, :2] @ Ainv[:, :2].T + Ainv[:, 2]
        return np.hstack([xy, pts[:, 2:3] * size / m]), float(_sigmoid(np.asarray(flag).reshape(-1)[-1]))

    def detect(self, bgr: np.ndarray, timings: dict | None = None, refine: int = 1) -> list[Face]:
        """(H, W, 3) uint8 BGR -> faces with 68 points, largest first.

        Detection on the whole image letterboxed to 128²; for each face a rotated square ROI of
        1.5× the box (roll from the eye keypoints, as MediaPipe's face-mesh graph does), the mesh,
        then ``refine`` more passes with the ROI taken from the mesh itself (MediaPipe's tracking
        ROI: roll from the outer eye corners, 1.5× the mesh's bounding box).
        """
        import time

        import cv2

        timings = {} if timings is None else timings
        t0 = time.perf_counter()
        small_for_detect = bgr
        if max(bgr.shape[:2]) > 1024:  # no need to letterbox 18 MP through a full-size colour conversion
            f = max(bgr.shape[:2]) / 1024
            small_for_detect = cv2.resize(bgr, (round(bgr.shape[1] / f), round(bgr.shape[0] / f)),
                                          interpolation=cv2.INTER_AREA)
        else:
            f = 1.0
        rgb_small = cv2.cvtColor(small_for_detect, cv2.COLOR_BGR2RGB)
        dets = self._detect_multiscale(rgb_small)
        dets = [(b * f, s, k * f) for b, s, k in dets]
        timings["detect_ms"] = timings.get("detect_ms", 0.0) + 1000 * (time.perf_counter() - t0)
        t1 = time.perf_counter()
        faces = []
        for box, score, kps in dets:
            # keypoint 0 is the eye on the image's left (subject's right), 1 the other eye
            d = kps[1] - kps[0]
            angle = math.atan2(d[1], d[0])
            center = 0.5 * (box[:2] + box[2:])
            size = 1.5 * max(box[2] - box[0], box[3] - box[1])
            mesh, flag = self._mesh(bgr, center, size, angle)
            if flag < self.min_score and angle != 0.0:  # keypoint roll is unreliable on turned faces
                mesh, flag = self._mesh(bgr, center, size, 0.0)
            for _ in range(refine if flag >= self.min_score else 0):
                d = mesh[263, :2] - mesh[33, :2]
                angle = math.atan2(d[1], d[0])
                lo, hi = mesh[:, :2].min(0), mesh[:, :2].max(0)
                # bounding box of the mesh in the face's own (rotated) frame
                c, s = math.cos(angle), math.sin(angle)
                Rr = np.array([[c, s], [-s, c]])
                loc = (mesh[:, :2] - 0.5 * (lo + hi)) @ Rr.T
                llo, lhi = loc.min(0), loc.max(0)
                center = 0.5 * (lo + hi) + Rr.T @ (0.5 * (llo + lhi))
                size = 1.5 * float(max(lhi - llo))
                mesh, flag = self._mesh(bgr, center, size, angle)
            if flag < self.min_score:
                continue
            pts68 = mediapipe_to_ibug68(mesh[:, :2])
            faces.append(Face(tuple(float(v) for v in box), score, pts68, {"mesh_score": flag}))
        timings["predict_ms"] = timings.get("predict_ms", 0.0) + 1000 * (time.perf_counter() - t1)
        faces.sort(key=lambda fc: -fc.area)
        return faces


# ----------------------------------------------------------------------------- registry

_backends: dict[str, object] = {}


def get_backend(name: str = "dlib"):
    """The backend ``name`` ("dlib" or "mediapipe"), created once per process."""
    if name not in BACKENDS:
        raise LandmarkError(f"unknown landmark backend {name!r}; choose one of {', '.join(BACKENDS)}")
    with _lock:
        if name not in _backends:
            _backends[name] = DlibBackend() if name == "dlib" else MediaPipeBackend()
        return _backends[name]


# ----------------------------------------------------------------------------- pupils (MediaPipe iris)

class IrisModel:
    """MediaPipe iris landmarks (``iris_landmark.tflite``, Apache-2.0) on 64² eye crops: the pupil
    centre of each eye, found from the 68-point eye corners (any backend)."""

    size = 64
    roi_scale = 2.3  # MediaPipe iris_landmark_landmarks_to_roi: 2.3 × the corner distance, square

    def __init__(self) -> None:
        import cv2

        path = mediapipe_model_dir() / "iris_landmark.tflite"
        if not path.is_file():
            raise LandmarkError(f"{path} is missing; reinstall avatarbooth (the model ships in its assets)")
        self._nets = ObjectPool(lambda: cv2.dnn.readNetFromTFLite(str(path)))

    def pupil(self, bgr: np.ndarray, outer: np.ndarray, inner: np.ndarray, flip: bool) -> np.ndarray:
        """(2,) pupil centre in image pixels of the eye between two corner points. ``flip``
        mirrors the crop for the eye on the image's right (the model sees image-left eyes)."""
        import cv2

        a, b = (outer, inner) if not flip else (inner, outer)  # a: the corner on the image's left
        d = np.asarray(b, float) - np.asarray(a, float)
        angle = math.atan2(d[1], d[0])
        centre = 0.5 * (np.asarray(a, float) + np.asarray(b, float))
        A = roi_affine(centre, self.roi_scale * float(np.hypot(*d)), angle, self.size)
        if flip:
            A = np.array([[-1.0, 0, self.size], [0, 1, 0]]) @ np.vstack([A, [0, 0, 1]])
        patch = cv2.warpAffine(bgr, A, (self.size, self.size), flags=cv2.INTER_LINEAR)
        blob = (patch[..., ::-1].astype(np.float32) / 255.0).transpose(2, 0, 1)[None]
        with self._nets.take() as net:
            net.setInput(np.ascontiguousarray(blob))
            _, iris = net.forward(["output_eyes_contours_and_brows", "output_iris"])
        c = iris.reshape(5, 3)[0, :2].astype(np.float64)
        Ainv = cv2.invertAffineTransform(A)
        return Ainv[:, :2] @ c + Ainv[:, 2]

    def pupils(self, bgr: np.ndarray, points68: np.ndarray) -> np.ndarray:
        """(2, 2) pupil centres [subject's right (36–41), left (42–47)] in image pixels."""
        p = np.asarray(points68, float)
        return np.stack([self.pupil(bgr, p[36], p[39], flip=False), self.pupil(bgr, p[45], p[42], flip=True)])


_iris: list = []


def get_iris_model() -> "IrisModel":
    """The iris model (loaded once); LandmarkError naming the file when it is not installed."""
    with _lock:
        if not _iris:
            _iris.append(IrisModel())
        return _iris[0]