"""dlib's HOG face detector and 68-point shape predictor as a landmark backend (paper §5.1),
with the detector run on DCT-scaled decodes and the predictor on the face's full-resolution
region; where HOG is unsure, MediaPipe's detector supplies the boxes and, when dlib's shape
model disagrees with its mesh, the points.
"""
from __future__ import annotations

from pathlib import Path
import numpy as np
from .backends import Face, LandmarkError, OUTER_EYE_CORNERS, ObjectPool, _lock, get_backend
from .roll import detect_rolled

# ----------------------------------------------------------------------------- dlib

_predictors: dict[str, object] = {}

def dlib_model_path(kind: str = "68") -> Path:
    """Path of dlib's shape predictor ``kind`` ("68" or "5"); LandmarkError naming how to install it."""
    from avatarbooth.models import ModelMissing, dlib_shape_predictor

    try:
        return dlib_shape_predictor(int(kind))
    except ModelMissing as exc:
        raise LandmarkError(f"{exc} (or choose --backend mediapipe / licence_clean: true)") from None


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
    #: when HOG finds no face at all, try the photo turned (heads rolled, roll.py)
    roll_sweep = True

    def __init__(self) -> None:
        import dlib

        self.predictor = dlib_shape_predictor("68")
        # HOG detectors are not thread-safe and take ≈0.25 s to build: a pool shared by all threads
        self._detectors = ObjectPool(dlib.get_frontal_face_detector)

    def _run_detector(self, gray: np.ndarray, upsample: int, threshold: float = 0.0):
        with self._detectors.take() as det:
            return det.run(gray, upsample, threshold)

    def detect(self, bgr: np.ndarray, timings: dict | None = None, roll: bool = True) -> list[Face]:
        """(H, W, 3) uint8 BGR -> faces with 68 points, largest first (``roll``: with the
        turned-photo sweep of :mod:`.roll` when HOG is unsure)."""
        import cv2

        def reduced(factor):
            small = bgr if factor == 1 else cv2.resize(bgr, (bgr.shape[1] // factor, bgr.shape[0] // factor),
                                                       interpolation=cv2.INTER_AREA)
            return cv2.cvtColor(small, cv2.COLOR_BGR2GRAY)

        return self.detect_views(bgr.shape[:2], reduced, lambda x0, y0, x1, y1: cv2.cvtColor(
            bgr[y0:y1, x0:x1], cv2.COLOR_BGR2GRAY), timings, full=lambda: bgr, roll=roll)

    def detect_views(self, size_hw: tuple[int, int], reduced, region, timings: dict | None = None,
                     full=None, roll: bool = True) -> list[Face]:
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
        if roll and self.roll_sweep and full is not None:
            # no upright HOG face at all (none, or only MediaPipe's boxes): the photo turned both
            # ways (a rolled head, roll.py); a weak HOG face is kept without the sweep's cost
            t2 = time.perf_counter()
            faces = detect_rolled(lambda img: self.detect(img, roll=False), full, faces, self.weak_threshold)
            timings["roll_ms"] = timings.get("roll_ms", 0.0) + 1000 * (time.perf_counter() - t2)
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
