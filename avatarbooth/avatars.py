"""`avatarbooth avatars OUT`: the enrolled avatars of an output folder, read from OUT/index.json.

The index is what a VR application watches (DESIGN.md, Outputs); this command shows an operator
the same list: subject, height, IPD, the avatar file and the avatar's face picture (face.jpg,
the .vrm's thumbnail) to compare with the subject's photo; with `--store` also the photo the
capture's face came from (the landmark detector's face crop).
"""
from __future__ import annotations

import json
from pathlib import Path
from avatarbooth.cli import command_error


def read_index(out_root: str | Path) -> dict:
    """Parse OUT/index.json; raises FileNotFoundError / ValueError with a message naming the file."""
    path = Path(out_root) / "index.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no index yet — no avatar has been exported to {out_root}")
    try:
        index = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(index, dict) or not isinstance(index.get("avatars"), list):
        raise ValueError(f"{path}: expected an object with an 'avatars' list")
    return index


#: the landmark detector's face crop of the best camera, in STORE/<capture_id>/
PHOTO_FILE = "landmarks_preview.jpg"


def photo_path(store_root: str | Path | None, capture_id: str) -> Path | None:
    """STORE/<capture_id>/landmarks_preview.jpg when it exists, else None."""
    if not store_root or not capture_id or "/" in capture_id or capture_id in (".", ".."):
        return None
    path = Path(store_root) / capture_id / PHOTO_FILE
    return path if path.is_file() else None


def format_table(avatars: list[dict], out_root: str | Path, store_root: str | Path | None = None) -> str:
    """A plain-text table: subject, capture, height (m), IPD (mm), the .glb path, the avatar's face
    picture and (given the store) the subject's photo."""
    head = ("subject", "capture", "height_m", "ipd_mm", "file", "face")
    rows = [head + (("photo",) if store_root else ())]
    for a in avatars:
        h = a.get("height_m")
        ipd = a.get("ipd_mm")
        row = (
            str(a.get("subject") or "?"),
            str(a.get("capture_id", "")),
            f"{h:.3f}" if isinstance(h, (int, float)) else "-",
            f"{ipd:.1f}" if isinstance(ipd, (int, float)) else "-",
            str(Path(out_root) / a.get("glb", "")),
            str(Path(out_root) / a["face"]) if a.get("face") else "-",
        )
        if store_root:
            photo = photo_path(store_root, str(a.get("capture_id", "")))
            row += (str(photo) if photo else "-",)
        rows.append(row)
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def _cmd_avatars(args) -> int:
    try:
        index = read_index(args.out)
    except (FileNotFoundError, ValueError) as exc:
        return command_error(f"avatarbooth avatars: {exc}")
    if args.json:
        print(json.dumps(index))
    else:
        print(format_table(index["avatars"], args.out, args.store))
        print(f"{len(index['avatars'])} avatar(s) in {args.out}")
    return 0


def register(sub) -> None:
    p = sub.add_parser("avatars", help="list the avatars enrolled in an output folder (OUT/index.json)")
    p.add_argument("out", help="the output folder the exporter writes to")
    p.add_argument("--json", action="store_true", help="print OUT/index.json as it is")
    p.add_argument("--store", default=None,
                   help="the capture store (STORE): also list each subject's photo (face crop) path")
    p.set_defaults(func=_cmd_avatars)
