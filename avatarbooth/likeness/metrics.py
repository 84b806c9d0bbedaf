"""Likeness measures of a render against a photo: dlib's face descriptor (the library's
ResNet, ``dlib_face_recognition_resnet_model_v1``), the 68-landmark shape error after a
similarity alignment, the CIEDE2000 colour seam across the face mask's boundary and the face's
mean colour difference."""
from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

#: dlib's verification threshold for its 128-D descriptor (same person when the distance is below)
VERIFY_THRESHOLD = 0.6
SECTORS = 24           # angular sectors round the face mask for the seam
BAND_PX = 8            # width of the bands either side of the mask boundary, render pixels


@functools.lru_cache(maxsize=1)
def _models():
    import dlib

    from avatarbooth.synth.faces import dlib_model_path

    return (dlib.get_frontal_face_detector(), dlib.shape_predictor(dlib_model_path()),
            dlib.face_recognition_model_v1(dlib_model_path("dlib_face_recognition_resnet_model_v1.dat")))


@dataclass
class FaceReading:
    """What dlib reads off one image: the 128-D descriptor, the 68 landmarks (68, 2) px, and
    whether the face detector found the face (False: the fallback rectangle was used)."""

    descriptor: np.ndarray
    landmarks: np.ndarray
    detected: bool


def read_face(bgr: np.ndarray, fallback_rect: tuple[int, int, int, int] | None = None) -> FaceReading | None:
    """dlib's frontal detector (upsampled once), the 68-point predictor and the face descriptor
    (computed by the library) of the largest face in ``bgr`` (H, W, 3) uint8. ``fallback_rect``
    (left, top, right, bottom) is used when no face is detected; None then returns None."""
    import cv2
    import dlib

    detector, predictor, net = _models()
    rgb = np.ascontiguousarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
    rects = list(detector(rgb, 1))
    detected = bool(rects)
    if rects:
        rect = max(rects, key=lambda r: r.area())
    elif fallback_rect is not None:
        rect = dlib.rectangle(*[int(v) for v in fallback_rect])
    else:
        return None
    shape = predictor(rgb, rect)
    pts = np.array([[p.x, p.y] for p in shape.parts()], np.float64)
    desc = np.array(net.compute_face_descriptor(rgb, shape), np.float64)
    return FaceReading(desc, pts, detected)


def rect_of_points(points: np.ndarray) -> tuple[int, int, int, int]:
    """A dlib-like face rectangle (left, top, right, bottom) round 68 landmarks (68, 2)."""
    lo, hi = points.min(0), points.max(0)
    side = float(max(hi - lo)) * 1.07
    c = (lo + hi) / 2 + np.array([0.0, -0.09 * side])
    return (int(c[0] - side / 2), int(c[1] - side / 2), int(c[0] + side / 2), int(c[1] + side / 2))


def descriptor_distances(queries: np.ndarray, gallery: np.ndarray) -> np.ndarray:
    """(n, m) Euclidean distances between (n, 128) and (m, 128) descriptors."""
    return np.linalg.norm(queries[:, None, :] - gallery[None, :, :], axis=-1)


def ranks(distances: np.ndarray) -> np.ndarray:
    """Rank of the true match (the diagonal) of each row of an (n, n) distance matrix among all
    n subjects: 1 = the right person is the nearest. Returns (n,) int."""
    d = np.asarray(distances, float)
    diag = np.diag(d)
    return 1 + (d < diag[:, None]).sum(1)


def similarity_transform(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """The least-squares similarity (scale s, rotation R (2, 2), translation t (2,)) with
    s R src + t ≈ dst for (N, 2) point sets (Umeyama 1991)."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    u, sv, vt = np.linalg.svd(b.T @ a / len(src))
    D = np.diag([1.0, np.sign(np.linalg.det(u @ vt))])
    R = u @ D @ vt
    scale = float(np.trace(np.diag(sv) @ D) / (a ** 2).sum(1).mean())
    return scale, R, mu_d - scale * R @ mu_s


def similarity_align(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """``src`` (N, 2) moved by :func:`similarity_transform` onto ``dst`` (N, 2). Returns (N, 2)."""
    s, R, t = similarity_transform(src, dst)
    return s * src @ R.T + t


def shape_nme(points: np.ndarray, photo_points: np.ndarray) -> float:
    """68-landmark shape error: mean point distance after :func:`similarity_align` of ``points``
    onto ``photo_points`` (both (68, 2)), over the photo's outer-eye-corner distance (36–45)."""
    aligned = similarity_align(np.asarray(points, float), np.asarray(photo_points, float))
    d = float(np.linalg.norm(photo_points[36] - photo_points[45]))
    return float(np.mean(np.linalg.norm(aligned - photo_points, axis=1)) / d)


def id_masks(id_bgr: np.ndarray, face_blue: int = 128, body_blue: int = 255, tol: int = 24,
             outside_below: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """From an id render (H, W, 3) BGR: the face-mask value (H, W) float in [0, 1] (0 off the face
    material) and (H, W) bool where the render shows skin outside the face mask (mask below
    ``outside_below``)."""
    b, g, r = (id_bgr[..., k].astype(np.int32) for k in range(3))
    face = np.abs(b - face_blue) <= tol
    body = np.abs(b - body_blue) <= tol
    mask = np.where(face, r / 255.0, 0.0)
    outside_skin = (g >= 128) & ((face & (mask < outside_below)) | body)
    return mask, outside_skin


def _lab(bgr: np.ndarray) -> np.ndarray:
    from skimage.color import rgb2lab

    return rgb2lab(bgr[..., ::-1].astype(np.float64) / 255.0)


def colour_seam(render_bgr: np.ndarray, id_bgr: np.ndarray, band_px: int = BAND_PX, sectors: int = SECTORS
                ) -> dict:
    """Colour seam across the face mask's boundary in a render: for each of ``sectors`` angular
    sectors round the mask's centroid, CIEDE2000 between the mean CIELAB colour of the face band
    (mask > 0.95, the ``band_px`` nearest the outside skin) and of the skin band just outside the
    mask's half level (mask < 0.5, the ``band_px`` nearest the face); returns {"mean", "max", "sectors"} (None when no sector
    has both bands)."""
    import cv2
    from skimage.color import deltaE_ciede2000

    mask, outside = id_masks(id_bgr, outside_below=0.5)
    inner = mask > 0.95
    if not inner.any() or not outside.any():
        return {"mean": None, "max": None, "sectors": 0}
    d_out = cv2.distanceTransform((~outside).astype(np.uint8), cv2.DIST_L2, 3)
    d_in = cv2.distanceTransform((~inner).astype(np.uint8), cv2.DIST_L2, 3)
    # the bands start where each side begins (the mask's own feather lies between them)
    band_in = inner & (d_out <= d_out[inner].min() + band_px)
    band_out = outside & (d_in <= d_in[outside].min() + band_px)
    ys, xs = np.nonzero(inner)
    cy, cx = ys.mean(), xs.mean()
    yy, xx = np.mgrid[0:mask.shape[0], 0:mask.shape[1]]
    sector = ((np.arctan2(yy - cy, xx - cx) + np.pi) / (2 * np.pi) * sectors).astype(int) % sectors
    lab = _lab(render_bgr)
    des = []
    for k in range(sectors):
        a, b = band_in & (sector == k), band_out & (sector == k)
        if a.sum() >= 10 and b.sum() >= 10:
            des.append(float(deltaE_ciede2000(lab[a].mean(0), lab[b].mean(0))))
    if not des:
        return {"mean": None, "max": None, "sectors": 0}
    return {"mean": float(np.mean(des)), "max": float(np.max(des)), "sectors": len(des)}


def face_colour_difference(render_bgr: np.ndarray, photo_bgr: np.ndarray, id_bgr: np.ndarray,
                           erode_px: int = 4) -> float | None:
    """CIEDE2000 between the mean CIELAB colour of the face (the face mask > 0.95, eroded by
    ``erode_px``) in the render and in the pixel-aligned photo. None without a face region."""
    import cv2
    from skimage.color import deltaE_ciede2000

    mask, _ = id_masks(id_bgr)
    inner = cv2.erode((mask > 0.95).astype(np.uint8), np.ones((2 * erode_px + 1,) * 2, np.uint8)) > 0
    if inner.sum() < 50:
        return None
    return float(deltaE_ciede2000(_lab(render_bgr)[inner].mean(0), _lab(photo_bgr)[inner].mean(0)))


def srgb_difference(rgb_a, rgb_b) -> float:
    """CIEDE2000 between two sRGB colours (3,) 0–255 (e.g. the hair colour the station measured
    and the one a synthetic subject's hair was tinted to)."""
    from skimage.color import deltaE_ciede2000, rgb2lab

    lab = rgb2lab(np.array([[rgb_a, rgb_b]], np.float64) / 255.0)[0]
    return float(deltaE_ciede2000(lab[0], lab[1]))
