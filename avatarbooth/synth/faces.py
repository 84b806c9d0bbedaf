"""Face photos for synthetic subjects, mapped into the rig's face-texture layout (paper §4.1, §5.1).

A real frontal photo (default: scikit-image's public-domain astronaut, Eileen Collins; or a
folder such as ``../shared/data/faces_london/``) gets its 68 iBUG landmarks from dlib (HOG
detector + the 68-point shape predictor of ``face_recognition_models``), is warped piecewise-
affinely (a Delaunay triangulation of the 68 points plus a ring of points that follows the
photo→layout similarity) onto the layout positions ``rig.p_ref``, and is composited over the
reference texture ``I_ref`` with the face mask ``I_mask`` (paper Eq. 1). The reference skin
outside the mask is tinted toward the photo's skin tone so the head has one complexion.
"""
from __future__ import annotations

import csv
import functools
import importlib.util
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp")


class FacePhotoError(ValueError):
    """A face photo or folder cannot be used; the message names it and what to do."""


@dataclass
class FacePhoto:
    """A face photo with its landmarks.

    Attributes:
        name: a short identifier (file stem, or "astronaut").
        image: (H, W, 3) uint8 BGR.
        points: (68, 2) float64 iBUG landmarks, pixels.
        gender: "female" | "male" | "unknown".
        source: where it came from (path or package), for capture.json notes.
    """

    name: str
    image: np.ndarray
    points: np.ndarray
    gender: str
    source: str


def dlib_model_path(name: str = "shape_predictor_68_face_landmarks.dat") -> str:
    """Path of a model file inside ``face_recognition_models`` (found without importing it: its
    ``__init__`` needs pkg_resources, which recent setuptools no longer ships)."""
    spec = importlib.util.find_spec("face_recognition_models")
    if spec is None or spec.origin is None:
        raise FacePhotoError("face_recognition_models is not installed; pip install face_recognition_models")
    path = os.path.join(os.path.dirname(spec.origin), "models", name)
    if not os.path.isfile(path):
        raise FacePhotoError(f"{path} is missing; reinstall face_recognition_models")
    return path


@functools.lru_cache(maxsize=1)
def _dlib_models():
    import dlib

    return dlib.get_frontal_face_detector(), dlib.shape_predictor(dlib_model_path())


def detect_photo_landmarks(bgr: np.ndarray, where: str = "photo") -> np.ndarray:
    """(68, 2) float64 dlib landmarks of the largest face in ``bgr``; FacePhotoError if none."""
    import cv2
    import dlib

    detector, predictor = _dlib_models()
    rgb = np.ascontiguousarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
    # detect on a copy of at most 640 px (HOG cost grows with area), predict at full resolution
    s = min(1.0, 640.0 / max(rgb.shape[:2]))
    small = rgb if s == 1.0 else np.ascontiguousarray(cv2.resize(rgb, None, fx=s, fy=s, interpolation=cv2.INTER_AREA))
    faces = list(detector(small, 1))
    if not faces:
        faces = list(detector(small, 2))
    if not faces:
        raise FacePhotoError(f"{where}: no face found by dlib; use a frontal photo of one face")
    box = max(faces, key=lambda r: r.width() * r.height())
    rect = dlib.rectangle(int(round(box.left() / s)), int(round(box.top() / s)),
                          int(round(box.right() / s)), int(round(box.bottom() / s)))
    shape = predictor(rgb, rect)
    return np.array([[p.x, p.y] for p in shape.parts()], dtype=np.float64)


def read_genders(folder: Path) -> dict[str, str]:
    """Genders from a CSV in ``folder`` (e.g. faces_london's london_info.csv: ``face_id``,
    ``face_gender``); keys are the ids as written (file stems start with them)."""
    out: dict[str, str] = {}
    for path in sorted(folder.glob("*.csv")):
        with open(path, newline="") as fh:
            reader = csv.DictReader(fh)
            fields = reader.fieldnames or []
            id_col = next((f for f in fields if f.lower() in ("face_id", "id", "name", "file")), None)
            g_col = next((f for f in fields if "gender" in f.lower() or f.lower() == "sex"), None)
            if id_col is None or g_col is None:
                continue
            for row in reader:
                g = str(row[g_col]).strip().lower()
                g = {"f": "female", "m": "male", "woman": "female", "man": "male"}.get(g, g)
                if g in ("female", "male"):
                    out[str(row[id_col]).strip()] = g
    return out


def _gender_for(stem: str, genders: dict[str, str]) -> str:
    if stem in genders:
        return genders[stem]
    for key, g in genders.items():
        if stem.startswith(key + "_") or stem.split("_")[0] == key:
            return g
    return "unknown"


@functools.lru_cache(maxsize=8)
def load_face_photos(folder: str | None = None) -> tuple[FacePhoto, ...]:
    """The face photos to map onto synthetic heads (cached per process).

    ``folder`` None gives scikit-image's astronaut (female). Otherwise every image directly in
    the folder with a detectable face; genders from a CSV beside them (see :func:`read_genders`).
    """
    import cv2

    if folder is None:
        import skimage.data

        bgr = cv2.cvtColor(skimage.data.astronaut(), cv2.COLOR_RGB2BGR)
        return (FacePhoto("astronaut", bgr, detect_photo_landmarks(bgr, "skimage astronaut"), "female",
                          "skimage.data.astronaut (public domain, NASA)"),)
    root = Path(folder)
    if not root.is_dir():
        raise FacePhotoError(f"{root}: no such folder of face photos; pass --faces with a folder of frontal photos")
    genders = read_genders(root)
    photos = []
    skipped = []
    for path in sorted(p for p in root.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES):
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            skipped.append(path.name)
            continue
        try:
            pts = detect_photo_landmarks(bgr, str(path))
        except FacePhotoError:
            skipped.append(path.name)
            continue
        photos.append(FacePhoto(path.stem, bgr, pts, _gender_for(path.stem, genders), str(path)))
    if not photos:
        raise FacePhotoError(f"{root}: no image with a detectable face (.jpg/.png); pass a folder of frontal face photos")
    return tuple(photos)


def _ring_points(size: int, n: int = 12) -> np.ndarray:
    """(4n, 2) points along the border of a size×size texture plus an inner ring, pixels."""
    s = size - 1
    t = np.linspace(0, s, n, endpoint=False)
    border = np.concatenate([np.stack([t, np.zeros(n)], 1), np.stack([np.full(n, s), t], 1),
                             np.stack([s - t, np.full(n, s)], 1), np.stack([np.zeros(n), s - t], 1)])
    return border


def face_extension_points(p: np.ndarray) -> np.ndarray:
    """(43, 2) points beyond the 68 landmarks ``p`` (68, 2): the brows (17–26) pushed up to the
    hairline and the jaw (0–16) pushed outward, both away from the nose tip (30), at two depths
    for the forehead. Built the same way in the photo and in the layout, so the warp between
    them stays one-to-one there."""
    c = p[30]
    brows, jaw = p[17:27], p[0:17]
    return np.concatenate([brows + 0.45 * (brows - c), brows + 0.9 * (brows - c), jaw + 0.18 * (jaw - c)])


def photo_warp_maps(points: np.ndarray, p_ref: np.ndarray, size: int, grid_step: int = 4
                    ) -> tuple[np.ndarray, np.ndarray]:
    """The layout→photo maps of :func:`warp_photo_to_layout` (paper §5.1's warp, with a Delaunay
    triangulation instead of MLS): piecewise-affine between the 68 landmarks plus extension and
    ring points, evaluated on a grid every ``grid_step`` pixels and resized to the full texture.

    Args:
        points: (68, 2) the photo's landmarks, pixels; p_ref: (68, 2) layout positions, texture px.
        size: texture side, pixels.
    Returns:
        (mx, my): two (size, size) float32 maps; layout pixel (x, y) shows photo pixel
        (mx[y, x], my[y, x]) (``cv2.remap`` convention).
    """
    import cv2
    from scipy.spatial import Delaunay

    src = np.asarray(points, np.float64)
    dst = np.asarray(p_ref, np.float64)
    A, _ = cv2.estimateAffinePartial2D(dst.astype(np.float32), src.astype(np.float32))  # layout -> photo
    # the same construction in both spaces extends the face beyond its 68 points without folds:
    # forehead above the brows, and a band outside the jaw line, away from the nose tip (30)
    ext_src = face_extension_points(src)
    ext_dst = face_extension_points(dst)
    ring_dst = _ring_points(size)
    ring_src = ring_dst @ A[:, :2].T + A[:, 2]
    D = np.concatenate([dst, ext_dst, ring_dst])
    S = np.concatenate([src, ext_src, ring_src])
    tri = Delaunay(D)
    g = np.arange(0, size + grid_step, grid_step, dtype=np.float64)
    g[-1] = size - 1
    gx, gy = np.meshgrid(g, g)
    q = np.stack([gx.ravel(), gy.ravel()], 1)
    simplex = tri.find_simplex(q)
    simplex[simplex < 0] = 0
    T = tri.transform[simplex]  # (N, 3, 2)
    b2 = np.einsum("nij,nj->ni", T[:, :2], q - T[:, 2])
    bary = np.concatenate([b2, 1 - b2.sum(1, keepdims=True)], 1)
    mapped = np.einsum("ni,nij->nj", bary, S[tri.simplices[simplex]])
    mx = mapped[:, 0].reshape(gx.shape).astype(np.float32)
    my = mapped[:, 1].reshape(gx.shape).astype(np.float32)
    # the grid covers 0..size-1 with nodes every grid_step: resize to the full map
    mx = cv2.resize(mx, (size, size), interpolation=cv2.INTER_LINEAR)
    my = cv2.resize(my, (size, size), interpolation=cv2.INTER_LINEAR)
    return mx, my


def warp_photo_to_layout(photo: np.ndarray, points: np.ndarray, p_ref: np.ndarray, size: int,
                         grid_step: int = 4) -> np.ndarray:
    """Warp a face photo into the face-texture layout, piecewise-affinely (paper §5.1's warp,
    with a Delaunay triangulation instead of MLS; the maps are :func:`photo_warp_maps`).

    Args:
        photo: (H, W, 3) uint8 BGR; points: (68, 2) its landmarks, pixels.
        p_ref: (68, 2) the landmark positions in the layout, texture pixels.
        size: texture side, pixels.
    Returns:
        (size, size, 3) uint8 BGR warped photo (I_warped).
    """
    import cv2

    mx, my = photo_warp_maps(points, p_ref, size, grid_step)
    return cv2.remap(photo, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def _bilinear(m: np.ndarray, x: float, y: float) -> float:
    """Bilinear sample of a (H, W) map at pixel (x, y) (pixel centres at integers, clamped)."""
    h, w = m.shape
    x = min(max(x, 0.0), w - 1.0)
    y = min(max(y, 0.0), h - 1.0)
    x0, y0 = min(int(x), w - 2), min(int(y), h - 2)
    fx, fy = x - x0, y - y0
    top = m[y0, x0] * (1 - fx) + m[y0, x0 + 1] * fx
    bot = m[y0 + 1, x0] * (1 - fx) + m[y0 + 1, x0 + 1] * fx
    return float(top * (1 - fy) + bot * fy)


def layout_points_of_photo_points(photo_pts: np.ndarray, maps: tuple[np.ndarray, np.ndarray],
                                  iterations: int = 20, tol_px: float = 1e-3) -> np.ndarray:
    """Invert the warp maps: the layout pixels that show the given photo pixels.

    The rendered texture at layout position q (bilinear texture sampling) is the photo at the
    bilinear interpolation of ``maps`` at q; this solves maps(q) = p by Newton's method (numerical
    Jacobian of the bilinear map), started at the nearest map pixel of a coarse search.

    Args:
        photo_pts: (N, 2) photo pixels; maps: (mx, my) from :func:`photo_warp_maps`.
    Returns:
        (N, 2) float64 layout pixels; NaN where no layout pixel maps within 0.01 photo px.
    """
    mx, my = (np.asarray(m, np.float64) for m in maps)
    out = np.full((len(photo_pts), 2), np.nan)
    step = 4
    cx, cy = mx[::step, ::step], my[::step, ::step]
    for i, p in enumerate(np.asarray(photo_pts, np.float64)):
        if not np.all(np.isfinite(p)):
            continue
        k = int(np.argmin((cx - p[0]) ** 2 + (cy - p[1]) ** 2))
        q = np.array([(k % cx.shape[1]) * step, (k // cx.shape[1]) * step], np.float64)
        for _ in range(iterations):
            f = np.array([_bilinear(mx, *q), _bilinear(my, *q)]) - p
            if np.hypot(*f) < tol_px:
                break
            h = 0.5
            J = np.array([[_bilinear(mx, q[0] + h, q[1]) - _bilinear(mx, q[0] - h, q[1]),
                           _bilinear(mx, q[0], q[1] + h) - _bilinear(mx, q[0], q[1] - h)],
                          [_bilinear(my, q[0] + h, q[1]) - _bilinear(my, q[0] - h, q[1]),
                           _bilinear(my, q[0], q[1] + h) - _bilinear(my, q[0], q[1] - h)]]) / (2 * h)
            try:
                q = q - np.linalg.solve(J, f)
            except np.linalg.LinAlgError:
                break
            q = np.clip(q, 0, mx.shape[0] - 1)
        f = np.array([_bilinear(mx, *q), _bilinear(my, *q)]) - p
        if np.hypot(*f) < 0.01:
            out[i] = q
    return out


def tint_to_skin(reference: np.ndarray, warped: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Per-channel gain (3,) that brings the reference skin to the photo's skin tone, measured
    over the mask's core (mask > 0.9)."""
    core = mask > 0.9
    if core.sum() < 100:
        return np.ones(3)
    ref = np.median(reference[core].astype(np.float64), axis=0)
    pho = np.median(warped[core].astype(np.float64), axis=0)
    return np.clip(pho / np.maximum(ref, 1.0), 0.4, 2.5)


def face_texture_from_photo(photo: FacePhoto, reference: np.ndarray, mask: np.ndarray, p_ref: np.ndarray
                            ) -> tuple[np.ndarray, np.ndarray]:
    """The synthetic subject's face texture: photo warped to the layout, composited over the
    reference texture tinted to the photo's skin (paper Eq. 1: I_mask·I_warped + (1−I_mask)·I_ref).

    Returns (texture (S, S, 3) uint8 BGR, skin gain (3,) to apply to other skin textures).
    """
    size = reference.shape[0]
    warped = warp_photo_to_layout(photo.image, photo.points, p_ref, size)
    gain = tint_to_skin(reference, warped, mask)
    ref = np.clip(reference.astype(np.float32) * gain.astype(np.float32), 0, 255)
    m = np.asarray(mask, np.float32)[..., None]
    tex = m * warped.astype(np.float32) + (1 - m) * ref
    return np.clip(tex + 0.5, 0, 255).astype(np.uint8), gain


def iris_model_pupils(bgr: np.ndarray, points: np.ndarray) -> np.ndarray | None:
    """(2, 2) pupil centres [subject's right (36–41), left (42–47)] of a face photo, pixels, from
    the MediaPipe iris model of the landmark part (``avatarbooth.nodes.landmark_detector.backends.
    get_iris_model``, which names the missing file when the model is not installed).

    Chosen over a darkest-disc search inside the eye landmarks: on the London photos that search
    lands 4–13 px (5–15 % of the eye width) up and outward of the iris centre, pulled by the lashes
    and pushed off the catchlight, while the iris model sits on the iris centre."""
    from avatarbooth.nodes.landmark_detector.iris import get_iris_model

    # a frontal studio photo: MediaPipe's own crop between its corners (as :mod:`.iris_centre`)
    return np.asarray(get_iris_model().pupils(bgr, points, recentre=0), np.float64)
