"""Training and evaluating the gender classifiers on labelled face photos (paper §5.3.2).
"""
from __future__ import annotations

import csv
import os
import time
from pathlib import Path
import numpy as np
from avatarbooth.progress import track
from .gender import C_MAX, GenderClassifier, GenderError, detect_face_crop_image, eq5_female_weight, eye_aligned_chip, reduce_face


# --------------------------------------------------------------------------------------------
# Fisherfaces training and evaluation


def read_labels(csv_path: str | os.PathLike) -> dict[str, str]:
    """A labels CSV -> {image key: "female"|"male"}.

    Accepted columns: an image key (``image``, ``file``, ``filename``, ``face_id`` or ``id``) and a
    label (``gender``, ``face_gender``, ``label`` or ``sex``) with values female/male (or f/m, 1/0).
    Keys match an image file by its name, its stem, or the stem's part before the first ``_``.
    """
    path = Path(csv_path)
    try:
        rows = list(csv.DictReader(path.open(newline="")))
    except FileNotFoundError:
        raise GenderError(f"{path}: no such labels file") from None
    if not rows:
        raise GenderError(f"{path}: the labels CSV has no rows")
    cols = rows[0].keys()
    key = next((c for c in ("image", "file", "filename", "face_id", "id") if c in cols), None)
    lab = next((c for c in ("gender", "face_gender", "label", "sex") if c in cols), None)
    if key is None or lab is None:
        raise GenderError(f"{path}: needs an image column (image/file/face_id) and a label column (gender/label); "
                          f"found {list(cols)}")
    norm = {"female": "female", "f": "female", "woman": "female", "1": "female",
            "male": "male", "m": "male", "man": "male", "0": "male"}
    out = {}
    for i, r in enumerate(rows, start=2):
        v = norm.get(str(r[lab]).strip().lower())
        if v is None:
            raise GenderError(f"{path}:{i}: label {r[lab]!r} is not female or male")
        out[str(r[key]).strip()] = v
    return out


def labelled_images(images_dir: str | os.PathLike, labels: dict[str, str]) -> list[tuple[Path, str]]:
    """Pair the image files of a folder with their labels (see :func:`read_labels`)."""
    d = Path(images_dir)
    if not d.is_dir():
        raise GenderError(f"{d}: no such image folder")
    out = []
    for p in sorted(d.iterdir()):
        if p.suffix.lower() not in (".jpg", ".jpeg", ".png", ".bmp"):
            continue
        for k in (p.name, p.stem, p.stem.split("_")[0]):
            if k in labels:
                out.append((p, labels[k]))
                break
    if not out:
        raise GenderError(f"{d}: no image matches a key of the labels CSV")
    return out


def fisher_chips(items: list[tuple[Path, str]]) -> tuple[np.ndarray, np.ndarray, list[Path], list[str]]:
    """Eye-aligned chips of labelled photos -> (N, 64, 64) uint8, (N,) labels (1 = female),
    the used paths and the errors of the skipped ones."""
    import cv2

    chips, labels, used, errors = [], [], [], []
    for path, label in items:
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        try:
            crop, pts = detect_face_crop_image(img)
            small, spts = reduce_face(crop, pts)
        except GenderError as exc:
            errors.append(f"{path}: {exc}")
            continue
        chips.append(eye_aligned_chip(cv2.cvtColor(small, cv2.COLOR_BGR2GRAY), spts))
        labels.append(1 if label == "female" else 0)
        used.append(path)
    return np.array(chips), np.array(labels, np.int32), used, errors


def fisher_c_max(labels: np.ndarray, pred: np.ndarray, dist: np.ndarray) -> float:
    """Eq. 5's c_max on a Fisherfaces model's distance scale, from cross-validated predictions.

    The 90th percentile of the distances of correct predictions, lowered so that no male that
    was classified female gets v_4 > 0.5 (c_max ≤ 2 d for each such false positive): the paper
    prefers a neutral body for a woman to a feminine one for a man.
    """
    ok = pred == labels
    c = float(np.percentile(dist[ok], 90)) if ok.any() else C_MAX
    fp = (pred == 1) & (labels == 0)
    if fp.any():
        c = min(c, 2.0 * float(dist[fp].min()))
    return max(1.0, c)


def fisher_cross_validation(chips: np.ndarray, labels: np.ndarray, folds: int = 5, seed: int = 0
                            ) -> tuple[np.ndarray, np.ndarray]:
    """k-fold predictions on labelled chips -> (predicted labels, distances) per chip."""
    order = np.random.default_rng(seed).permutation(len(chips))
    fold_of = np.empty(len(chips), int)
    fold_of[order] = np.arange(len(chips)) % folds
    pred = np.zeros(len(chips), int)
    dist = np.zeros(len(chips))
    for k in range(folds):
        train, test = fold_of != k, fold_of == k
        if not test.any() or len(set(labels[train].tolist())) < 2:
            continue
        model = train_fisherfaces(chips[train], labels[train])
        for i in np.flatnonzero(test):
            lab, d = model.predict(chips[i])
            pred[i], dist[i] = int(lab), float(d)
    return pred, dist


def train_fisherfaces(chips: np.ndarray, labels: np.ndarray):
    """Train cv2.face.FisherFaceRecognizer on eye-aligned chips (§5.3.2); labels 1 = female."""
    import cv2

    if len(set(labels.tolist())) < 2:
        raise GenderError("Fisherfaces needs faces of both labels to train")
    model = cv2.face.FisherFaceRecognizer_create()
    model.train(list(chips), labels)
    return model


def confusion(truth: list[str], pred: list[str]) -> dict:
    """Confusion matrix {truth: {pred: count}} over female/male and the accuracy."""
    m = {t: {p: 0 for p in ("female", "male")} for t in ("female", "male")}
    for t, p in zip(truth, pred):
        if p in ("female", "male"):
            m[t][p] += 1
    n = len(truth)
    correct = sum(m[k][k] for k in m)
    return {"accuracy": correct / n if n else 0.0, "n": n, "confusion": m}


def evaluate_gender(images_dir, labels_csv, method: str = "onnx", folds: int = 5) -> dict:
    """Accuracy and confusion matrix on a labelled folder (§5.3.2).

    onnx: every image through the node's path (HOG face → crop + 68 points → chip → net).
    fisherfaces: k-fold cross-validation (it would be tested on its own training set otherwise).
    Also reports the largest female weight given to a male (must stay ≤ 0.5).
    """
    import cv2

    items = labelled_images(images_dir, read_labels(labels_csv))
    rows = []
    if method == "onnx":
        clf = GenderClassifier("onnx")
        times = []
        for path, label in track(items, "eval gender"):
            img = cv2.imread(str(path), cv2.IMREAD_COLOR)
            try:
                crop, pts = detect_face_crop_image(img)
                t0 = time.perf_counter()
                r = clf.classify(crop, pts)
                times.append(1e3 * (time.perf_counter() - t0))
                rows.append({"image": str(path), "truth": label, "label": r.label, "p_female": r.p_female,
                             "c_g": r.c_g, "female_weight": r.female_weight})
            except GenderError as exc:
                rows.append({"image": str(path), "truth": label, "error": str(exc)})
        timing = {"classify_ms_p50": float(np.median(times)) if times else None}
    else:
        chips, labels, used, errors = fisher_chips(items)
        pred, dist = fisher_cross_validation(chips, labels, folds)
        # c_max from the other folds' answers would be cleaner; one value over all keeps it simple
        c_max = fisher_c_max(labels, pred, dist)
        for i in range(len(chips)):
            g = 1 if pred[i] == 1 else 0
            rows.append({"image": str(used[i]), "truth": "female" if labels[i] == 1 else "male",
                         "label": "female" if g else "male", "p_female": float(g), "c_g": float(dist[i]),
                         "female_weight": eq5_female_weight(g, float(dist[i]), c_max)})
        rows += [{"image": e.split(":")[0], "error": e} for e in errors]
        timing = {}
    ok = [r for r in rows if "label" in r]
    res = confusion([r["truth"] for r in ok], [r["label"] for r in ok])
    males = [r["female_weight"] for r in ok if r["truth"] == "male"]
    res.update({"method": method, "images": rows, "errors": len(rows) - len(ok),
                "max_female_weight_for_male": max(males) if males else None, **timing})
    if method == "fisherfaces":
        res["folds"] = folds
        res["c_max"] = c_max
    return res


