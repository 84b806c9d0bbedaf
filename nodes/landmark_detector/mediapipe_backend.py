"""MediaPipe's BlazeFace detector and 468-point face mesh (Apache-2.0), run by OpenCV's TFLite
importer, mapped to the 68 iBUG points: the licence-clean landmark backend (paper §5.1).
"""
from __future__ import annotations

import math
from pathlib import Path
import numpy as np
from .backends import Face, ObjectPool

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
