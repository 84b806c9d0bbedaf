"""`avatarbooth avatars OUT`: the enrolled avatars of an output folder, read from OUT/index.json.

The index is what a VR application watches (DESIGN.md, Outputs); this command shows an operator
the same list: subject, height, IPD and the files.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path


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


def format_table(avatars: list[dict], out_root: str | Path) -> str:
    """A plain-text table: subject, capture, height (m), IPD (mm), the .glb path."""
    rows = [("subject", "capture", "height_m", "ipd_mm", "file")]
    for a in avatars:
        h = a.get("height_m")
        ipd = a.get("ipd_mm")
        rows.append((
            str(a.get("subject") or "?"),
            str(a.get("capture_id", "")),
            f"{h:.3f}" if isinstance(h, (int, float)) else "-",
            f"{ipd:.1f}" if isinstance(ipd, (int, float)) else "-",
            str(Path(out_root) / a.get("glb", "")),
        ))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def _cmd_avatars(args) -> int:
    try:
        index = read_index(args.out)
    except (FileNotFoundError, ValueError) as exc:
        print(f"avatarbooth avatars: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(index))
    else:
        print(format_table(index["avatars"], args.out))
        print(f"{len(index['avatars'])} avatar(s) in {args.out}")
    return 0


def register(sub) -> None:
    p = sub.add_parser("avatars", help="list the avatars enrolled in an output folder (OUT/index.json)")
    p.add_argument("out", help="the output folder the exporter writes to")
    p.add_argument("--json", action="store_true", help="print OUT/index.json as it is")
    p.set_defaults(func=_cmd_avatars)
