"""Commands of gender stylization: ``gender IMAGE...``, ``gender train``, ``gender eval``.
"""
from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from .fisher import evaluate_gender, fisher_c_max, fisher_chips, fisher_cross_validation, labelled_images, read_labels, train_fisherfaces
from .gender import C_MAX, DEFAULT_FISHER_MODEL, GenderClassifier, GenderError
from avatarbooth.cli import command_error


# --------------------------------------------------------------------------------------------
# commands


def register(subparsers) -> None:
    """``gender IMAGE...`` (classify), ``gender-train`` (Fisherfaces), ``gender-eval`` (accuracy)."""
    p = subparsers.add_parser("gender", help="classify gender from face photos (paper §5.3.2)")
    p.add_argument("images", nargs="+", metavar="IMAGE")
    p.add_argument("--json", action="store_true")
    p.add_argument("--method", choices=("onnx", "fisherfaces"), default="onnx")
    p.add_argument("--model", default=None, help="Fisherfaces model (default ~/.cache/avatarbooth/fisherfaces.yml)")
    p.set_defaults(func=_cmd_gender)

    t = subparsers.add_parser("gender-train", help="train the paper's Fisherfaces gender classifier on labelled photos")
    t.add_argument("--images", dest="images_dir", required=True, help="folder of labelled photos")
    t.add_argument("--labels", required=True, help="labels CSV (file name, gender)")
    t.add_argument("--out", default=None, help="where to write the model (default ~/.cache/avatarbooth/fisherfaces.yml)")
    t.add_argument("--json", action="store_true")
    t.set_defaults(func=_guarded(_cmd_train))

    v = subparsers.add_parser("gender-eval", help="gender accuracy and confusion matrix on labelled photos")
    v.add_argument("--images", dest="images_dir", required=True, help="folder of labelled photos")
    v.add_argument("--labels", required=True, help="labels CSV (file name, gender)")
    v.add_argument("--method", choices=("onnx", "fisherfaces"), default="onnx")
    v.add_argument("--folds", type=int, default=5, help="(fisherfaces) cross-validation folds")
    v.add_argument("--json", action="store_true")
    v.set_defaults(func=_guarded(_cmd_eval))


def _guarded(command):
    """``command`` with a GenderError (bad labels, no faces) reported as a one-line error."""
    def run(args) -> int:
        try:
            return command(args)
        except GenderError as exc:
            return command_error(str(exc))
    return run


def _cmd_gender(args) -> int:
    import cv2

    try:
        clf = GenderClassifier(args.method, args.model)
    except GenderError as exc:
        return command_error(str(exc))
    out = []
    for path in args.images:
        entry = {"image": path}
        img = cv2.imread(path, cv2.IMREAD_COLOR) if Path(path).is_file() else None
        if img is None:
            entry["error"] = "not a readable image file" if Path(path).exists() else "no such file"
        else:
            try:
                r = clf.classify_image(img)
                entry.update({"label": r.label, "p_female": round(r.p_female, 6), "c_g": round(r.c_g, 4),
                              "female_weight": round(r.female_weight, 6)})
            except GenderError as exc:
                entry["error"] = str(exc)
        out.append(entry)
    if args.json:
        print(json.dumps({"images": out}))
    else:
        for e in out:
            if "error" in e:
                print(f"{e['image']}: {e['error']}")
            else:
                print(f"{e['image']}: {e['label']} (p_female {e['p_female']:.3f}, c_g {e['c_g']:.1f}, "
                      f"female weight {e['female_weight']:.2f})")
    return 0 if all("error" not in e for e in out) else 1


def _cmd_train(args) -> int:
    items = labelled_images(args.images_dir, read_labels(args.labels))
    chips, labels, used, errors = fisher_chips(items)
    for e in errors:
        print(f"skipped {e}", file=sys.stderr)
    model = train_fisherfaces(chips, labels)
    out = Path(args.out) if args.out else DEFAULT_FISHER_MODEL
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp{os.getpid()}{out.suffix}")
    model.write(str(tmp))
    os.replace(tmp, out)
    # Eq. 5's c_max on this model's distance scale, from cross-validated predictions
    c_max, cv_acc = C_MAX, None
    if len(chips) >= 6:
        pred, dist = fisher_cross_validation(chips, labels, folds=min(5, len(chips) // 2))
        cv_acc = float((pred == labels).mean())
        c_max = fisher_c_max(labels, pred, dist)
    side = {"c_max": c_max, "cv_accuracy": cv_acc, "trained_on": len(used), "chip": "eye-aligned 64x64, equalised"}
    from avatarbooth.cameras import write_json_atomic

    write_json_atomic(out.with_suffix(".json"), side)
    res = {"model": str(out), "trained_on": len(used), "female": int(labels.sum()), "male": int((labels == 0).sum()),
           "skipped": len(errors), "c_max": c_max, "cv_accuracy": cv_acc}
    print(json.dumps(res) if args.json else f"wrote {out}: {len(used)} faces ({res['female']} female, "
          f"{res['male']} male), {len(errors)} skipped")
    return 0


def _cmd_eval(args) -> int:
    res = evaluate_gender(args.images_dir, args.labels, args.method, args.folds)
    if args.json:
        print(json.dumps(res))
    else:
        c = res["confusion"]
        print(f"{res['method']}: accuracy {100 * res['accuracy']:.1f}% on {res['n']} faces ({res['errors']} without a face)")
        print("            pred female  pred male")
        for t in ("female", "male"):
            print(f"true {t:6s}  {c[t]['female']:11d}  {c[t]['male']:9d}")
        print(f"largest female weight given to a male: {res['max_female_weight_for_male']}")
    return 0
