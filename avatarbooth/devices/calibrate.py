"""Station calibration (paper §3.2): chessboard stereo calibration of c1/c2, the depth sensor's
factory intrinsics, the background plate D_bg and the depth sensor's pose from the floor plane.

Stereo (Zhang's method, as the paper's checkerboard calibration [54]): find the inner corners in
every image (``cv2.findChessboardCorners`` + ``cv2.cornerSubPix``), calibrate each camera on its
own images (``cv2.calibrateCamera``), then the pair on the images both saw
(``cv2.stereoCalibrate`` with the intrinsics fixed) -> ``x_c2 = R x_c1 + T``.

Station frame (DESIGN "The station"): the pair is placed in it by one image pair of a *station
board* - the same chessboard stood vertically on the subject's floor mark, its plane through the
mark (z = 0), facing the cameras, centred left-right, with its top inner-corner row at a measured
height H above the floor. Its first inner corner (top left as the cameras see it) is then at
station (-(cols-1)/2 * s, H, 0), board +x = station +x, board +y (down the board) = station -y.
Without a station board, c1 is put at its reference pose (1.80 m high, 2.0 m out, toed in to
1.65 m) and c2 follows from the stereo extrinsics; the output says the frame is nominal.

Depth: ``fit_floor_plane`` runs RANSAC on the back-projected points of D_bg, then the sensor's
height above the floor and its tilt give its pose (its yaw and left-right offset are not
observable from the floor; the sensor is taken to face the mark from ``distance_m``).
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from avatarbooth.cameras import Calibration, Camera, look_at

IMAGE_EXTS = {".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp"}

#: Kinect v2 depth (IR) camera, typical factory values as libfreenect2 reads them from a device
#: (IrCameraParams: fx = fy = 365.456, cx = 254.878, cy = 205.395 for its mirrored image), given
#: here for the un-mirrored frame the Kinect adapter delivers (cx -> 511 - cx); used when no
#: sensor is attached to read its own (``avatarbooth calibrate depth`` with the sensor).
KINECT2_FACTORY = {"image_size": [512, 424], "fx": 365.456, "fy": 365.456, "cx": 511.0 - 254.878, "cy": 205.395,
                   "dist": [0.0905474, -0.26819, 0.0, 0.0, 0.0950862]}

#: reference poses of DESIGN "The station" (metres)
C1_REFERENCE = ((0.0, 1.80, 2.0), (0.0, 1.65, 0.0))
DEPTH_REFERENCE = ((0.0, 1.0, 1.9), (0.0, 1.0, 0.0))


class CalibrationInputError(ValueError):
    """Calibration input that cannot be used (the message names it and says what to do)."""


# --- chessboard ------------------------------------------------------------------------------
def parse_pattern(text: str) -> tuple[int, int]:
    """"9x6" -> (9, 6) inner corners (columns, rows)."""
    m = re.fullmatch(r"\s*(\d+)\s*[xX×]\s*(\d+)\s*", str(text))
    if not m or min(int(m.group(1)), int(m.group(2))) < 2:
        raise CalibrationInputError(f"--pattern {text!r}: give the inner corners as COLSxROWS, e.g. 9x6")
    return int(m.group(1)), int(m.group(2))


def board_points(pattern: tuple[int, int], square: float) -> np.ndarray:
    """(cols*rows, 3) float32 corner positions in the board frame (x along a row, y down, z = 0), units of ``square``."""
    cols, rows = pattern
    g = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2).astype(np.float32)
    return np.hstack([g * float(square), np.zeros((len(g), 1), np.float32)])


def find_board_corners(gray: np.ndarray, pattern: tuple[int, int]) -> np.ndarray | None:
    """(N, 2) float32 sub-pixel inner corners of a chessboard in a grey image, or None.

    Corners are ordered row by row starting top-left as seen in the image (the OpenCV order,
    flipped by 180 degrees when OpenCV started from the other end).
    """
    import cv2

    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    scale = 1.0
    img = gray
    if max(gray.shape) > 2000:  # DSLR frames: detect on a reduced image, refine at full size
        scale = 2000.0 / max(gray.shape)
        img = cv2.resize(gray, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    ok, corners = cv2.findChessboardCorners(img, pattern, flags)
    if not ok:
        return None
    corners = (corners.reshape(-1, 2) / scale).astype(np.float32)
    win = max(5, int(round(11 / scale)) // 2)
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 60, 1e-3)
    corners = cv2.cornerSubPix(gray, corners.reshape(-1, 1, 2), (win, win), (-1, -1), crit).reshape(-1, 2)
    # canonical order: the first row runs left to right in the image and lies above the last row
    if corners[-1, 1] < corners[0, 1] or (abs(corners[-1, 1] - corners[0, 1]) < 1e-6 and corners[-1, 0] < corners[0, 0]):
        corners = corners[::-1].copy()
    return corners


def _stem_key(path: Path) -> str:
    m = re.search(r"(\d+)(?!.*\d)", path.stem)
    return m.group(1).lstrip("0") or "0" if m else path.stem


def pair_images(dir1: str | Path, dir2: str | Path, glob1: str = "*", glob2: str = "*") -> list[tuple[Path, Path]]:
    """Pairs (c1 image, c2 image) matched by the last number in the file name (left07 <-> right07)."""
    def listing(d, pattern):
        d = Path(d)
        if not d.is_dir():
            raise CalibrationInputError(f"{d}: not a folder of chessboard images")
        return sorted(p for p in d.glob(pattern) if p.suffix.lower() in IMAGE_EXTS)

    a, b = listing(dir1, glob1), listing(dir2, glob2)
    if Path(dir1).resolve() == Path(dir2).resolve() and glob1 == glob2 == "*":
        # one folder for both (the OpenCV set): split left*/right* or c1*/c2*
        for p1, p2 in (("left", "right"), ("c1", "c2"), ("top", "bottom")):
            la = [p for p in a if p.name.lower().startswith(p1)]
            lb = [p for p in a if p.name.lower().startswith(p2)]
            if la and lb:
                a, b = la, lb
                break
        else:
            raise CalibrationInputError(f"{dir1}: --c1 and --c2 are the same folder; name the images left*/right*, "
                                        "c1*/c2* or top*/bottom*, or give each camera its own folder")
    kb = {_stem_key(p): p for p in b}
    pairs = [(p, kb[_stem_key(p)]) for p in a if _stem_key(p) in kb]
    if not pairs:
        raise CalibrationInputError(f"no image pairs: name the images of the two cameras with the same number "
                                    f"(c1: {dir1}, c2: {dir2})")
    return pairs


@dataclass
class StereoCalibrationResult:
    cam1: Camera
    cam2: Camera
    R: np.ndarray                   # (3, 3) c1 -> c2 rotation
    T: np.ndarray                   # (3,) c1 -> c2 translation, units of the square size
    rms_px: float                   # stereo RMS reprojection error over both cameras
    rms_c1_px: float
    rms_c2_px: float
    per_image: list[dict] = field(default_factory=list)
    rejected: list[dict] = field(default_factory=list)
    station_frame: str = "nominal"
    station_check: dict = field(default_factory=dict)

    @property
    def baseline(self) -> float:
        return float(np.linalg.norm(self.T))


def _read_gray(path: Path) -> np.ndarray:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise CalibrationInputError(f"{path}: not a readable image")
    return img


def calibrate_stereo(pairs: list[tuple[Path, Path]], pattern: tuple[int, int], square: float,
                     distortion: bool = True) -> StereoCalibrationResult:
    """Zhang calibration of both cameras and their relative pose (paper §3.2).

    Args:
        pairs: (c1 image, c2 image) paths taken at the same moment.
        pattern: inner corners (cols, rows).
        square: square size in the output length unit (metres for the station).
        distortion: estimate k1, k2, p1, p2 (k3 fixed at 0); False = the paper's distortion-free model.
    Returns:
        StereoCalibrationResult; cameras in the c1 frame (c1 at the origin) until placed by
        :func:`place_in_station`.
    """
    import cv2

    obj = board_points(pattern, square)
    found: list[tuple[int, np.ndarray | None, np.ndarray | None]] = []
    rejected = []
    size1 = size2 = None
    for i, (p1, p2) in enumerate(pairs):
        g1, g2 = _read_gray(p1), _read_gray(p2)
        size1 = size1 or (g1.shape[1], g1.shape[0])
        size2 = size2 or (g2.shape[1], g2.shape[0])
        for g, p, size, cam in ((g1, p1, size1, "c1"), (g2, p2, size2, "c2")):
            if (g.shape[1], g.shape[0]) != size:
                raise CalibrationInputError(f"{p}: {g.shape[1]}x{g.shape[0]} differs from the other {cam} images {size[0]}x{size[1]}")
        k1, k2 = find_board_corners(g1, pattern), find_board_corners(g2, pattern)
        for k, p, cam in ((k1, p1, "c1"), (k2, p2, "c2")):
            if k is None:
                rejected.append({"image": str(p), "camera": cam, "reason": f"no {pattern[0]}x{pattern[1]} chessboard found"})
        found.append((i, k1, k2))
    flags = cv2.CALIB_FIX_K3 if distortion else (cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST)

    def mono(which, size):
        pts = [(i, k) for i, *ks in found for k in [ks[which]] if k is not None]
        if len(pts) < 3:
            raise CalibrationInputError(f"camera c{which + 1}: the board was found in only {len(pts)} image(s); "
                                        "take at least 3 (better 10-20) views of the whole board")
        rms, K, dist, rvecs, tvecs = cv2.calibrateCamera([obj] * len(pts), [k for _, k in pts], size, None, None, flags=flags)
        return rms, K, dist.reshape(-1)[:5], {i: (r, t) for (i, _), r, t in zip(pts, rvecs, tvecs)}

    rms1, K1, d1, poses1 = mono(0, size1)
    rms2, K2, d2, _ = mono(1, size2)
    both = [(i, k1, k2) for i, k1, k2 in found if k1 is not None and k2 is not None]
    if len(both) < 3:
        raise CalibrationInputError(f"the board was seen by both cameras in only {len(both)} pair(s); take at least 3")
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-6)
    rms, K1, d1, K2, d2, R, T, _, _ = cv2.stereoCalibrate(
        [obj] * len(both), [b[1] for b in both], [b[2] for b in both], K1, d1, K2, d2, size1,
        criteria=crit, flags=cv2.CALIB_FIX_INTRINSIC)
    d1, d2 = np.asarray(d1, float).reshape(-1)[:5], np.asarray(d2, float).reshape(-1)[:5]
    d1, d2 = np.pad(d1, (0, 5 - len(d1))), np.pad(d2, (0, 5 - len(d2)))
    T = T.reshape(3)
    per_image = []
    for i, k1, k2 in both:
        r1, t1 = poses1[i]
        R1 = cv2.Rodrigues(r1)[0]
        R2, t2 = R @ R1, R @ t1.reshape(3) + T
        e1 = cv2.projectPoints(obj, r1, t1, K1, d1)[0].reshape(-1, 2) - k1
        e2 = cv2.projectPoints(obj, cv2.Rodrigues(R2)[0], t2, K2, d2)[0].reshape(-1, 2) - k2
        per_image.append({"c1": str(pairs[i][0]), "c2": str(pairs[i][1]),
                          "rms_c1_px": round(float(np.sqrt((e1 ** 2).sum(1).mean())), 4),
                          "rms_c2_px": round(float(np.sqrt((e2 ** 2).sum(1).mean())), 4),
                          "board_distance": round(float(np.linalg.norm(t1)), 4)})
    for i, k1, k2 in found:
        if (k1 is None) != (k2 is None):
            seen = "c1" if k1 is not None else "c2"
            for r in rejected:
                if r["image"] in (str(pairs[i][0]), str(pairs[i][1])):
                    r["note"] = f"pair left out of the stereo step (only {seen} saw the board); still used for {seen}'s intrinsics"
    cam1 = Camera(size1, K1, d1, np.eye(3), np.zeros(3))
    cam2 = Camera(size2, K2, d2, R, T)
    return StereoCalibrationResult(cam1, cam2, R, T, float(rms), float(rms1), float(rms2), per_image, rejected)


def station_board_pose(pattern: tuple[int, int], square: float, top_height: float) -> tuple[np.ndarray, np.ndarray]:
    """Board -> station transform (R_sb, o) of the station board of the documented procedure:
    x_station = R_sb @ x_board + o."""
    R_sb = np.diag([1.0, -1.0, -1.0])
    o = np.array([-(pattern[0] - 1) / 2.0 * square, float(top_height), 0.0])
    return R_sb, o


def place_in_station(res: StereoCalibrationResult, board_c1: Path | None, board_c2: Path | None,
                     pattern: tuple[int, int], square: float, top_height: float = 1.5) -> StereoCalibrationResult:
    """Express both cameras in the station frame: by the station board if given, else nominally."""
    import cv2

    if board_c1 is None:
        R1, t1 = look_at(np.array(C1_REFERENCE[0]), np.array(C1_REFERENCE[1]))
        res.station_frame = "nominal: c1 at its reference pose (1.80 m high, 2.0 m from the mark); " \
                            "give --station-board C1.jpg C2.jpg for the true station frame"
    else:
        obj = board_points(pattern, square)
        k1 = find_board_corners(_read_gray(Path(board_c1)), pattern)
        if k1 is None:
            raise CalibrationInputError(f"{board_c1}: no {pattern[0]}x{pattern[1]} chessboard found in the station-board image")
        ok, r, t = cv2.solvePnP(obj, k1, res.cam1.K, res.cam1.dist)
        R_b1 = cv2.Rodrigues(r)[0]
        R_sb, o = station_board_pose(pattern, square, top_height)
        R1 = R_b1 @ R_sb.T
        t1 = t.reshape(3) - R1 @ o
        res.station_frame = f"station board {board_c1} (top corner row {top_height:.3f} above the floor)"
        if board_c2 is not None:
            k2 = find_board_corners(_read_gray(Path(board_c2)), pattern)
            if k2 is None:
                raise CalibrationInputError(f"{board_c2}: no {pattern[0]}x{pattern[1]} chessboard found in the station-board image")
            X = (obj @ R_sb.T) + o
            R1, t1 = _refine_station_pose(R1, t1, res, X, k1, k2)
            res.station_frame += f" and {board_c2} (pose refined in both cameras)"
            errs = []
            for cam_R, cam_t, cam, k in ((R1, t1, res.cam1, k1), (res.R @ R1, res.R @ t1 + res.T, res.cam2, k2)):
                proj = Camera(cam.image_size, cam.K, cam.dist, cam_R, cam_t).project(X)
                errs.append(round(float(np.sqrt(((proj - k) ** 2).sum(1).mean())), 3))
            res.station_check = {"c1_station_board_rms_px": errs[0], "c2_station_board_rms_px": errs[1]}
    res.cam1 = Camera(res.cam1.image_size, res.cam1.K, res.cam1.dist, R1, t1)
    res.cam2 = Camera(res.cam2.image_size, res.cam2.K, res.cam2.dist, res.R @ R1, res.R @ t1 + res.T)
    return res


def _refine_station_pose(R1, t1, res: StereoCalibrationResult, X: np.ndarray, k1: np.ndarray, k2: np.ndarray):
    """Station -> c1 pose minimising the station board's reprojection error in both cameras at once
    (c2 tied to c1 by the stereo extrinsics): the 25 cm baseline pins down what one view leaves loose."""
    import cv2
    from scipy.optimize import least_squares

    def residual(x):
        Ra = cv2.Rodrigues(x[:3])[0]
        ta = x[3:]
        r = []
        for Rc, tc, cam, k in ((Ra, ta, res.cam1, k1), (res.R @ Ra, res.R @ ta + res.T, res.cam2, k2)):
            r.append((Camera(cam.image_size, cam.K, cam.dist, Rc, tc).project(X) - k).ravel())
        return np.concatenate(r)

    x0 = np.concatenate([cv2.Rodrigues(R1)[0].ravel(), t1])
    sol = least_squares(residual, x0, method="lm")
    return cv2.Rodrigues(sol.x[:3])[0], sol.x[3:]


# --- depth -----------------------------------------------------------------------------------
def depth_camera_from_factory(params: dict | None = None, pose: tuple[np.ndarray, np.ndarray] | None = None,
                              serial: str = "") -> Camera:
    """The depth CAM from factory intrinsics ({image_size, fx, fy, cx, cy, dist}); pose nominal unless given."""
    p = dict(KINECT2_FACTORY if params is None else params)
    w, h = p["image_size"]
    K = np.array([[p["fx"], 0, p["cx"]], [0, p["fy"], p["cy"]], [0, 0, 1.0]])
    R, t = pose if pose is not None else look_at(np.array(DEPTH_REFERENCE[0]), np.array(DEPTH_REFERENCE[1]))
    return Camera((int(w), int(h)), K, np.asarray(p.get("dist", [0] * 5), float)[:5], R, t, serial)


def median_plate(frames: list[np.ndarray], min_valid_fraction: float = 0.5) -> np.ndarray:
    """D_bg (paper §3.2): per-pixel median of the valid (non-zero) readings of several uint16 mm frames.

    Args:
        frames: K arrays (H, W) uint16 millimetres, 0 = no reading.
        min_valid_fraction: a pixel valid in fewer than this share of frames stays 0.
    Returns:
        (H, W) uint16 millimetres.
    """
    stack = np.stack([np.asarray(f, np.uint16) for f in frames]).astype(np.float32)
    stack[stack == 0] = np.nan
    valid = np.isfinite(stack).mean(0)
    with np.errstate(all="ignore"):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            med = np.nanmedian(stack, axis=0)
    med[~np.isfinite(med) | (valid < min_valid_fraction)] = 0
    return np.round(med).astype(np.uint16)


def backproject_depth(depth_mm: np.ndarray, K: np.ndarray, stride: int = 1) -> np.ndarray:
    """(H, W) uint16 mm -> (N, 3) camera-frame points in metres of the valid pixels (OpenCV camera axes)."""
    d = np.asarray(depth_mm)[::stride, ::stride].astype(np.float64) / 1000.0
    v, u = np.nonzero(d > 0)
    z = d[v, u]
    u, v = u * stride, v * stride
    return np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], axis=1)


def fit_floor_plane(points: np.ndarray, iterations: int = 400, threshold_m: float = 0.015,
                    max_tilt_deg: float = 35.0, seed: int = 0) -> tuple[np.ndarray, float, np.ndarray]:
    """RANSAC plane n.X + d = 0 through the floor points of a depth camera's cloud.

    Candidate planes must face the camera's up direction (camera -y) within ``max_tilt_deg``, so a
    wall is never taken for the floor. Refined by least squares on the inliers.

    Args:
        points: (N, 3) camera-frame points, metres.
    Returns:
        n (3,) unit normal pointing up (toward the camera side), d (= camera height above the
        plane, metres), inlier mask (N,).
    """
    pts = np.asarray(points, np.float64)
    if len(pts) < 100:
        raise CalibrationInputError("too few depth readings to find the floor; check the sensor sees the floor in front of the mark")
    rng = np.random.default_rng(seed)
    up = np.array([0.0, -1.0, 0.0])
    cos_max = math.cos(math.radians(max_tilt_deg))
    best, best_count = None, 0
    idx = rng.integers(0, len(pts), size=(iterations, 3))
    sample = pts[idx]                                      # (I, 3, 3)
    n = np.cross(sample[:, 1] - sample[:, 0], sample[:, 2] - sample[:, 0])
    norm = np.linalg.norm(n, axis=1)
    ok = norm > 1e-9
    n[ok] /= norm[ok, None]
    n[n @ up < 0] *= -1
    ok &= (n @ up) > cos_max
    sub = pts[rng.choice(len(pts), size=min(len(pts), 20000), replace=False)]
    for i in np.nonzero(ok)[0]:
        d = -n[i] @ sample[i, 0]
        count = int((np.abs(sub @ n[i] + d) < threshold_m).sum())
        if count > best_count:
            best, best_count = (n[i], d), count
    if best is None:
        raise CalibrationInputError("no floor plane found in the background plate: make sure the floor in front of "
                                    "the mark is in the depth sensor's view and nothing stands on it")
    nb, db = best
    for _ in range(3):
        inl = np.abs(pts @ nb + db) < threshold_m
        P = pts[inl]
        c = P.mean(0)
        _, _, vt = np.linalg.svd(P - c, full_matrices=False)
        nb = vt[2] if vt[2] @ up > 0 else -vt[2]
        db = -nb @ c
    inl = np.abs(pts @ nb + db) < threshold_m
    return nb, float(db), inl


def depth_pose_from_floor(n_cam: np.ndarray, height_m: float, distance_m: float = 1.9,
                          x_m: float = 0.0) -> tuple[np.ndarray, np.ndarray, float]:
    """Depth camera pose in the station frame from the floor normal seen by the camera.

    Args:
        n_cam: (3,) station up (+y) expressed in camera coordinates (the floor normal).
        height_m: camera centre above the floor.
        distance_m, x_m: its distance from the mark along +z and left-right offset (not observable
            from the floor; measured on the station).
    Returns:
        R (3, 3), t (3,) with x_cam = R x_station + t, and the tilt in degrees (+ = looking up).
    """
    up = np.asarray(n_cam, float) / np.linalg.norm(n_cam)
    fwd = np.array([0.0, 0.0, 1.0])
    h = fwd - (fwd @ up) * up
    if np.linalg.norm(h) < 1e-6:
        raise CalibrationInputError("the depth sensor looks straight down or up; it must face the subject")
    z_s = -h / np.linalg.norm(h)            # station +z (toward the sensor) in camera coordinates
    x_s = np.cross(up, z_s)
    R = np.stack([x_s, up, z_s], axis=1)    # columns: station axes in camera coordinates
    C = np.array([x_m, height_m, distance_m])
    tilt = math.degrees(math.asin(float(np.clip(fwd @ up, -1, 1))))
    return R, -R @ C, tilt


def calibrate_background(frames: list[np.ndarray], depth_cam: Camera, distance_m: float = 1.9,
                         x_m: float = 0.0) -> tuple[np.ndarray, Camera, dict]:
    """D_bg and the depth camera's station pose from background frames (nobody on the mark).

    Returns (plate (H, W) uint16 mm, depth Camera with the fitted pose, report dict).
    """
    plate = median_plate(frames)
    if (plate > 0).mean() < 0.2:
        raise CalibrationInputError(f"the background plate has readings in only {(plate > 0).mean():.0%} of pixels; "
                                    "check the sensor is uncovered and the room is not too bright for it")
    pts = backproject_depth(plate, depth_cam.K, stride=2)
    n, d, inl = fit_floor_plane(pts)
    R, t, tilt = depth_pose_from_floor(n, d, distance_m, x_m)
    cam = Camera(depth_cam.image_size, depth_cam.K, depth_cam.dist, R, t, depth_cam.serial)
    report = {"height_m": round(d, 4), "tilt_deg": round(tilt, 3), "floor_inliers": int(inl.sum()),
              "floor_fraction": round(float(inl.mean()), 3), "valid_fraction": round(float((plate > 0).mean()), 3),
              "frames": len(frames), "distance_m": distance_m,
              "floor_residual_mm": round(float(np.abs(pts[inl] @ n + d).mean() * 1e3), 2)}
    return plate, cam, report


def write_calibration(path: str | Path, c1: Camera | None = None, c2: Camera | None = None,
                      depth: Camera | None = None) -> Calibration:
    """Update calibration.json (DESIGN format): replace the given cameras, keep the others."""
    path = Path(path)
    old = Calibration.load(path) if path.is_file() else None
    if old is None and (c1 is None or c2 is None):
        raise CalibrationInputError(f"{path}: no calibration file yet; run `avatarbooth calibrate stereo` first")
    cams = dict(old.cameras) if old else {}
    for role, cam in (("c1", c1), ("c2", c2)):
        if cam is not None:
            if old and not cam.serial:
                cam.serial = old.cameras[role].serial
            cams[role] = cam
    dcam = depth if depth is not None else (old.depth if old else depth_camera_from_factory())
    if depth is not None and old and not depth.serial:
        dcam.serial = old.depth.serial
    calib = Calibration(cams, dcam)
    Calibration.from_dict(calib.to_dict())  # validate before writing
    path.parent.mkdir(parents=True, exist_ok=True)
    calib.save(path)
    return calib
