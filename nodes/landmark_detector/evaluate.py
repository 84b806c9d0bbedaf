"""Landmark accuracy on annotated photos: NME (DESIGN budgets).

NME = mean over the 68 points of the point error, divided by the distance between the outer
eye corners of the annotation (0-based points 36 and 45, the 1-based 37 and 46 of 300-W).
Annotations: iBUG ``.pts`` (1-based pixel coordinates: 1 is subtracted) or menpo ``.ljson``
(version 3, points stored as [row, column], 0-based). A synthetic capture folder (``synth``:
``truth.json`` with ``landmarks_3d`` and ``calibration.json``) counts as two annotated photos,
c1 and c2, the truth projected by each camera (:func:`capture_views`); ``synth --head-turn``
gives such captures with the head turned.
"""
from __future__ import annotations

import json
import os
import re
from pathlib import Path

import numpy as np

from avatarbooth.progress import track

from .backends import OUTER_EYE_CORNERS, Face, LandmarkError, get_backend, read_image_file
from .misses import is_miss, write_miss_picture
from .skin_tone import ITA_GROUPS, cheek_ita_deg, ita_group

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".ppm", ".bmp")


def read_pts(path: str | os.PathLike) -> np.ndarray:
    """iBUG .pts file -> (68, 2) 0-based pixel coordinates."""
    lines = Path(path).read_text().split("{", 1)[1].split("}", 1)[0].split()
    pts = np.array(lines, dtype=np.float64).reshape(-1, 2)
    return pts - 1.0


def read_ljson(path: str | os.PathLike) -> np.ndarray:
    """menpo .ljson (v3: groups -> first group -> landmarks.points as [y, x]) -> (68, 2) [x, y]."""
    d = json.loads(Path(path).read_text())
    if "groups" in d:
        group = next(iter(d["groups"].values()))
        pts = np.array(group["landmarks"]["points"], dtype=np.float64)
    else:  # ljson v1/v2
        pts = np.array(d["landmarks"]["points"], dtype=np.float64)
    return pts[:, ::-1].copy()


def find_annotated_images(root: str | os.PathLike) -> list[tuple[Path, Path]]:
    """(image, annotation) pairs under ``root`` (recursive), sorted by path."""
    pairs = []
    for img in sorted(Path(root).rglob("*")):
        if img.suffix.lower() not in IMAGE_SUFFIXES:
            continue
        for ext in (".pts", ".ljson"):
            ann = img.with_suffix(ext)
            if ann.is_file():
                pairs.append((img, ann))
                break
    return pairs


def capture_views(root: str | os.PathLike) -> list[tuple[Path, np.ndarray, str]]:
    """(photo, (68, 2) truth px, label) for c1 and c2 of every synthetic capture under ``root``.

    The truth is ``truth.json``'s 68 landmark points (rig vertices, metres, world frame) projected
    by the capture's calibrated camera (with its lens distortion). On a turned head the jaw-line
    points stay the rig's vertices, which a detector places on the visible outline instead, so
    the inner 51 points are the fairer figure there (:func:`nme` ``points``). The label names
    the head's yaw, any side light (``synth --side-light``), a partly closed eye (``--droop-lid``),
    glasses (``--glasses``) and a beard (``--beard``).
    """
    from avatarbooth.cameras import Calibration

    views = []
    for truth_path in sorted(Path(root).rglob("truth.json")):
        folder = truth_path.parent
        truth = json.loads(truth_path.read_text())
        if "landmarks_3d" not in truth or not (folder / "calibration.json").is_file():
            continue
        calib = Calibration.load(folder / "calibration.json")
        X = np.asarray(truth["landmarks_3d"], np.float64)
        head = truth.get("extras", {}).get("subject", {}).get("pose_deg", {}).get("Head")
        turn = f" yaw {head[0]:+.0f}" if head else ""
        side = truth.get("extras", {}).get("render", {}).get("side_light") or 0.0
        turn += f" side light {side:g}" if side else ""
        turn += " right lid low" if "droop_blink_right" in (truth.get("eyelids") or {}) else ""
        worn = truth.get("extras", {}).get("accessories") or {}
        turn += " glasses" if "glasses" in worn else ""
        turn += f" beard {worn['beard']['density']:g}" if "beard" in worn else ""
        for name, cam in (("c1", calib.c1), ("c2", calib.c2)):
            photo = folder / f"{name}.jpg"
            if photo.is_file():
                views.append((photo, np.asarray(cam.project(X), np.float64), f"{folder.name}/{name}{turn}"))
    return views


#: the 51 inner points (brows, nose, eyes, mouth): 0-based 17..67
INNER_POINTS = np.arange(17, 68)


def nme(pred: np.ndarray, truth: np.ndarray, points: np.ndarray | None = None) -> float:
    """Normalised mean error of (68, 2) points against truth, by the outer-eye-corner distance;
    over the indices ``points`` only when given (e.g. :data:`INNER_POINTS`)."""
    d = np.linalg.norm(truth[OUTER_EYE_CORNERS[0]] - truth[OUTER_EYE_CORNERS[1]])
    err = np.linalg.norm(pred - truth, axis=1)
    return float(np.mean(err if points is None else err[points]) / d)


def match_face(faces: list[Face], truth: np.ndarray) -> Face | None:
    """The detected face whose points lie nearest the annotated ones (photos may show several);
    None when no detected face has its centre inside the annotation's bounding box."""
    lo, hi = truth.min(0), truth.max(0)
    inside = [f for f in faces if np.all((f.points.mean(0) >= lo) & (f.points.mean(0) <= hi))]
    if not inside:
        return None
    return min(inside, key=lambda f: float(np.mean(np.linalg.norm(f.points - truth, axis=1))))


def rolled(img: np.ndarray, points: np.ndarray, degrees: float) -> tuple[np.ndarray, np.ndarray]:
    """The photo turned in its plane by ``degrees`` (counter-clockwise as seen) about its centre
    (:func:`.roll.turned`) and its (68, 2) annotation turned alike: a head rolled that far,
    with exact landmarks."""
    from .roll import turned

    out, A = turned(img, degrees)
    return out, np.asarray(points, np.float64) @ A[:, :2].T + A[:, 2]


def evaluate_backends(root: str | os.PathLike, backends=("dlib", "mediapipe"), out: str | os.PathLike | None = None,
                      rolls: tuple[float, ...] = ()) -> dict:
    """NME per image and backend over the annotated photos under ``root``; the misses
    (:mod:`.misses`) per backend, and with ``out`` a picture of each written there.

    Returns ``{"images": [{"image", "nme": {backend: value|None}, "faces": {backend: n},
    "error": {backend: str}, "ita_deg", "skin"}], "mean_nme": {backend: value}, "mean_nme_inner" (the 51 inner points), "detected": {backend: n},
    "best": backend, "misses": {backend: [{"image", "nme", "picture"}]}, "by_skin": [...] (:func:`by_skin_tone`)}``; the mean is over the
    images every backend detected. ``rolls``: each photo is also evaluated turned in its plane
    by each of these angles (degrees, :func:`rolled`), as "IMAGE@ANGLE".
    """
    pairs = [(img, (lambda a=ann: read_pts(a) if a.suffix == ".pts" else read_ljson(a)), str(img))
             for img, ann in find_annotated_images(root)]
    pairs += [(img, (lambda t=truth: t), label) for img, truth, label in capture_views(root)]
    if not pairs:
        raise LandmarkError(f"{root}: no annotated images (IMAGE + IMAGE.pts or .ljson) and no synthetic "
                            "captures (truth.json + calibration.json) found")
    rows = []
    misses: dict[str, list] = {name: [] for name in backends}
    views = [(i, a, lab, p) for i, a, lab in pairs for p in (None, *rolls)]
    for img_path, annotation, label, roll in track(views, "eval landmarks"):
        truth = annotation()
        img = read_image_file(img_path)
        if roll is not None:
            img, truth = rolled(img, truth, roll)
            label = f"{label}@{roll:+g}"
        ita = cheek_ita_deg(img, truth)
        row = {"image": label, "nme": {}, "nme_inner": {}, "faces": {}, "error": {},
               "ita_deg": None if ita is None else round(ita, 1), "skin": ita_group(ita)}
        for name in backends:
            faces = get_backend(name).detect(img)
            row["faces"][name] = len(faces)
            f = match_face(faces, truth)
            row["nme"][name] = None if f is None else round(nme(f.points, truth), 5)
            row["nme_inner"][name] = None if f is None else round(nme(f.points, truth, INNER_POINTS), 5)
            if f is None:
                row["error"][name] = "annotated face not found" if faces else "no face found"
            if is_miss(row["nme"][name]):
                miss = {"image": label, "nme": row["nme"][name], "picture": None}
                if out is not None:
                    # one picture per view: the label names the capture and camera, or the photo and roll
                    stem = (Path(label).name.replace(img_path.name, img_path.stem) if label.startswith(str(img_path))
                            else label)
                    named = img_path.with_name(re.sub(r"[^\w@+.-]+", "_", stem) + img_path.suffix)
                    miss["picture"] = write_miss_picture(out, named, name, img, truth,
                                                         None if f is None else f.points, row["nme"][name])
                misses[name].append(miss)
        rows.append(row)
    common = [r for r in rows if all(r["nme"][b] is not None for b in backends)]
    mean = {b: (round(float(np.mean([r["nme"][b] for r in common])), 5) if common else None) for b in backends}
    mean_inner = {b: (round(float(np.mean([r["nme_inner"][b] for r in common])), 5) if common else None)
                  for b in backends}
    detected = {b: sum(r["nme"][b] is not None for r in rows) for b in backends}
    # the default is chosen by accuracy on the photos every backend found the annotated face in
    best = min(backends, key=lambda b: mean[b] if mean[b] is not None else 9.0)
    return {"root": str(root), "images": rows, "mean_nme": mean, "mean_nme_inner": mean_inner, "detected": detected,
            "n_images": len(rows), "n_common": len(common), "best": best, "misses": misses,
            "by_skin": by_skin_tone(rows, backends)}


def by_skin_tone(rows: list[dict], backends) -> list[dict]:
    """Per skin-tone group (:mod:`.skin_tone`, lightest first, then the grey photos): the views,
    each backend's mean NME over the views it found and its misses there."""
    groups = []
    for name in [g for _, g in ITA_GROUPS] + [None]:
        members = [r for r in rows if r["skin"] == name]
        if not members:
            continue
        found = {b: [r["nme"][b] for r in members if r["nme"][b] is not None] for b in backends}
        groups.append({"skin": name or "grey photo", "views": len(members),
                       "ita_deg": [r["ita_deg"] for r in members if r["ita_deg"] is not None],
                       "mean_nme": {b: (round(float(np.mean(v)), 5) if v else None) for b, v in found.items()},
                       "misses": {b: sum(is_miss(r["nme"][b]) for r in members) for b in backends}})
    return groups
