"""The likeness evaluation of a set of captures and their exported avatars: per subject the
descriptor distance, verification and rank of the avatar render against the subject's own photo
and the same for the capture's c1 photo (the floor), the shape NME, the colour seam and the
face's mean colour difference; the summary beside the targets; the contact sheet."""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import metrics

#: what the avatar renders should reach on the London set
TARGETS = {"distance_mean": 0.40, "verified_all": True, "rank1_all": True, "shape_nme_mean": 0.03,
           "seam_de_mean": 3.0, "face_colour_de_mean": 6.0}
RENDER_PX = 512        # side of the square render and photo crops
WINDOW_SCALE = 2.0     # crop side over the 68 landmarks' larger extent in the c1 photo
SOURCE_WORK_PX = 640   # the subject photos are read at about this size


class LikenessError(RuntimeError):
    """The captures or avatars cannot be evaluated; the message says what to do."""


@dataclass
class Subject:
    """One capture of the set: its id, the source photo's name and image (BGR), the c1 camera and
    photo, the window of c1 rendered (x0, y0, w, h), the c1 crop (RENDER_PX², BGR) and the avatar."""

    capture_id: str
    photo_name: str
    photo: np.ndarray
    camera: object
    window: tuple[int, int, int, int]
    c1_crop: np.ndarray
    avatar: Path | None
    gender: str | None = None


def source_photo(name: str, faces_dir: Path | None, notes: str) -> np.ndarray:
    """The subject's own photo: skimage's astronaut, or ``faces_dir/name.*``, or the path named in
    the capture's notes ("face photo: PATH"). Returns BGR uint8."""
    import cv2

    if name == "astronaut":
        import skimage.data

        return cv2.cvtColor(skimage.data.astronaut(), cv2.COLOR_RGB2BGR)
    candidates = []
    if faces_dir is not None:
        candidates += sorted(faces_dir.glob(f"{name}.*"))
    m = re.search(r"face photo: (.+)$", notes or "")
    if m:
        candidates.append(Path(m.group(1).strip()))
    for c in candidates:
        if c.is_file() and c.suffix.lower() in (".jpg", ".jpeg", ".png"):
            img = cv2.imread(str(c))
            if img is not None:
                return img
    raise LikenessError(f"the source photo {name!r} was not found; pass --faces with the folder given to synth")


def c1_window(c1_bgr: np.ndarray, truth_points: np.ndarray | None = None) -> tuple[int, int, int, int]:
    """A square window (x0, y0, w, h) of the c1 photo round the face (dlib on a quarter-size
    copy), WINDOW_SCALE × the 68 landmarks' larger extent. Where dlib finds no face (hair over
    part of it), the window is placed on ``truth_points`` (68, 2): the truth's 68 landmark
    vertices projected into c1; the c1 photo's own readings then show the face as not found."""
    import cv2

    f = 0.25
    small = cv2.resize(c1_bgr, None, fx=f, fy=f, interpolation=cv2.INTER_AREA)
    reading = metrics.read_face(small)
    if reading is None and truth_points is None:
        raise LikenessError("no face found in the capture's c1 photo")
    pts = np.asarray(truth_points, np.float64) if reading is None else reading.landmarks / f
    lo, hi = pts.min(0), pts.max(0)
    side = int(round(WINDOW_SCALE * max(hi - lo)))
    c = (lo + hi) / 2
    return (int(round(c[0] - side / 2)), int(round(c[1] - side / 2)), side, side)


def crop_window(img: np.ndarray, window, size: int = RENDER_PX) -> np.ndarray:
    """The window (x0, y0, w, h) of ``img`` (edge-replicated outside), resized to size²."""
    import cv2

    x0, y0, w, h = window
    pad = max(0, -x0, -y0, x0 + w - img.shape[1], y0 + h - img.shape[0])
    if pad:
        img = cv2.copyMakeBorder(img, pad, pad, pad, pad, cv2.BORDER_REPLICATE)
        x0, y0 = x0 + pad, y0 + pad
    return cv2.resize(img[y0:y0 + h, x0:x0 + w], (size, size), interpolation=cv2.INTER_AREA)


def load_subject(folder: Path, avatars_dir: Path | None, faces_dir: Path | None, fmt: str = "vrm") -> Subject:
    import cv2

    from avatarbooth.recording import read_capture

    cap = read_capture(folder)
    truth = cap.truth or {}
    name = (truth.get("extras") or {}).get("face_photo")
    if not name:
        raise LikenessError(f"{folder}: truth.json names no face photo; make the captures with `avatarbooth synth --faces DIR`")
    photo = source_photo(name, faces_dir, cap.meta.get("notes", ""))
    s = SOURCE_WORK_PX / max(photo.shape[:2])
    if s < 1:
        photo = cv2.resize(photo, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
    c1 = cv2.imdecode(np.frombuffer(cap.c1_jpeg, np.uint8), cv2.IMREAD_COLOR)
    truth_points = cap.calibration.c1.project(np.asarray(truth["landmarks_3d"], np.float64)) \
        if truth.get("landmarks_3d") else None
    window = c1_window(c1, truth_points)
    avatar = None
    if avatars_dir is not None:
        p = avatars_dir / cap.capture_id / f"avatar.{fmt}"
        avatar = p if p.is_file() else None
    return Subject(cap.capture_id, name, photo, cap.calibration.c1, window, crop_window(c1, window), avatar,
                   truth.get("gender"))


def evaluate_subjects(subjects: list[Subject], renders: list[dict]) -> dict:
    """Per-subject rows and the summary (see the module docstring)."""
    n = len(subjects)
    src = [metrics.read_face(s.photo) for s in subjects]
    for s, r in zip(subjects, src):
        if r is None:
            raise LikenessError(f"{s.capture_id}: no face found in the source photo {s.photo_name}")
    c1 = [metrics.read_face(s.c1_crop) for s in subjects]
    av = []
    for s, c, r in zip(subjects, c1, renders):
        if "error" in r:
            av.append(None)
            continue
        fallback = metrics.rect_of_points(c.landmarks) if c is not None else None
        av.append(metrics.read_face(r["front"], fallback))
    gallery = np.stack([r.descriptor for r in src])

    def block(readings):
        ok = [i for i, r in enumerate(readings) if r is not None]
        d = np.full((n, n), np.nan)
        if ok:
            d[ok] = metrics.descriptor_distances(np.stack([readings[i].descriptor for i in ok]), gallery)
        rk = np.full(n, -1)
        for i in ok:
            rk[i] = int(1 + (d[i] < d[i, i]).sum())
        return d, rk

    d_av, rk_av = block(av)
    d_c1, rk_c1 = block(c1)
    rows = []
    for i, s in enumerate(subjects):
        row = {"capture_id": s.capture_id, "photo": s.photo_name, "avatar": str(s.avatar) if s.avatar else None}
        for key, d, rk, rd in (("avatar", d_av, rk_av, av[i]), ("c1", d_c1, rk_c1, c1[i])):
            if rd is None:
                row[key] = {"distance": None, "verified": False, "rank": None, "detected": False, "shape_nme": None}
                continue
            row[key] = {"distance": round(float(d[i, i]), 4), "verified": bool(d[i, i] < metrics.VERIFY_THRESHOLD),
                        "rank": int(rk[i]), "detected": rd.detected,
                        "shape_nme": round(metrics.shape_nme(rd.landmarks, src[i].landmarks), 4)}
        if av[i] is not None and c1[i] is not None:  # the pipeline's own shape error: the render against its photo
            row["avatar"]["shape_nme_vs_c1"] = round(metrics.shape_nme(av[i].landmarks, c1[i].landmarks), 4)
        r = renders[i]
        if "error" in r:
            row["render_error"] = r["error"]
        else:
            seam = metrics.colour_seam(r["front"], r["id"])
            row["seam_de"] = None if seam["mean"] is None else round(seam["mean"], 3)
            fc = metrics.face_colour_difference(r["front"], s.c1_crop, r["id"])
            row["face_colour_de"] = None if fc is None else round(fc, 3)
        rows.append(row)
    return {"count": n, "summary": summarize(rows), "targets": TARGETS, "subjects": rows}


def summarize(rows: list[dict]) -> dict:
    def part(key):
        vals = [r[key] for r in rows]
        d = [v["distance"] for v in vals if v["distance"] is not None]
        nme = [v["shape_nme"] for v in vals if v["shape_nme"] is not None]
        nme_c1 = [v["shape_nme_vs_c1"] for v in vals if v.get("shape_nme_vs_c1") is not None]
        return {"distance_mean": round(float(np.mean(d)), 4) if d else None,
                "distance_max": round(float(np.max(d)), 4) if d else None,
                "verified": sum(v["verified"] for v in vals), "rank1": sum(v["rank"] == 1 for v in vals),
                "shape_nme_mean": round(float(np.mean(nme)), 4) if nme else None,
                "shape_nme_vs_c1_mean": round(float(np.mean(nme_c1)), 4) if nme_c1 else None,
                "detected": sum(bool(v["detected"]) for v in vals), "n": len(vals)}

    out = {"avatar": part("avatar"), "c1": part("c1")}
    seam = [r["seam_de"] for r in rows if r.get("seam_de") is not None]
    fc = [r["face_colour_de"] for r in rows if r.get("face_colour_de") is not None]
    out["seam_de_mean"] = round(float(np.mean(seam)), 3) if seam else None
    out["face_colour_de_mean"] = round(float(np.mean(fc)), 3) if fc else None
    a = out["avatar"]
    met = {}
    if a["distance_mean"] is not None:
        met["distance_mean"] = a["distance_mean"] <= TARGETS["distance_mean"]
    met["verified_all"] = a["verified"] == a["n"]
    met["rank1_all"] = a["rank1"] == a["n"]
    if a["shape_nme_mean"] is not None:
        met["shape_nme_mean"] = a["shape_nme_mean"] <= TARGETS["shape_nme_mean"]
    if out["seam_de_mean"] is not None:
        met["seam_de_mean"] = out["seam_de_mean"] <= TARGETS["seam_de_mean"]
    if out["face_colour_de_mean"] is not None:
        met["face_colour_de_mean"] = out["face_colour_de_mean"] <= TARGETS["face_colour_de_mean"]
    out["met"] = met
    return out


def contact_sheet(subjects: list[Subject], renders: list[dict], rows: list[dict], tile: int = 256) -> np.ndarray:
    """One row per subject: source photo | c1 photo | avatar front | avatar three-quarter, each
    ``tile``² with its distance written on it. Returns BGR uint8."""
    import cv2

    def fit(img):
        if img is None:
            return np.full((tile, tile, 3), 40, np.uint8)
        h, w = img.shape[:2]
        s = tile / max(h, w)
        img = cv2.resize(img, (max(1, int(w * s)), max(1, int(h * s))), interpolation=cv2.INTER_AREA)
        out = np.full((tile, tile, 3), 40, np.uint8)
        y, x = (tile - img.shape[0]) // 2, (tile - img.shape[1]) // 2
        out[y:y + img.shape[0], x:x + img.shape[1]] = img
        return out

    def label(img, text):
        cv2.putText(img, text, (6, tile - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(img, text, (6, tile - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
        return img

    lines = []
    for s, r, row in zip(subjects, renders, rows):
        tiles = [label(fit(s.photo), f"{s.capture_id} {s.photo_name}"),
                 label(fit(s.c1_crop), f"c1 d={row['c1']['distance']} rank {row['c1']['rank']}")]
        front = r.get("front") if "error" not in r else None
        tiles.append(label(fit(front), f"avatar d={row['avatar']['distance']} rank {row['avatar']['rank']}"))
        tiles.append(label(fit(r.get("three_quarter") if "error" not in r else None),
                           f"NME {row['avatar']['shape_nme']} seam {row.get('seam_de')}"))
        lines.append(np.concatenate(tiles, 1))
    return np.concatenate(lines, 0)
