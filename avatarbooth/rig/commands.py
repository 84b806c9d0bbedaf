"""`avatarbooth rig build | hair | info | preview` (paper §4: the template rig)."""
from __future__ import annotations

import json
import sys
from pathlib import Path

def register(subparsers) -> None:
    p = subparsers.add_parser("rig", help="template rig: build, hair, info, preview")
    sub = p.add_subparsers(dest="rig_command", metavar="SUBCOMMAND")
    b = sub.add_parser("build", help="build assets/rig/ from the anny wheel (MakeHuman CC0 data)")
    b.add_argument("--wheel", default=None, help="the anny 0.6.2 wheel (default: $AVATARBOOTH_ANNY_WHEEL, else the "
                   "user cache, where pip downloads it once; see avatarbooth/rig/wheel.py)")
    b.add_argument("--out", default=None, help="output folder (default: assets/rig/ of this checkout)")
    b.add_argument("--json", action="store_true", help="print the build summary as JSON")
    b.add_argument("--hair-source", metavar="DIR", default=None,
                   help="then rebuild the hair assets for the new rig from this folder of MakeHuman proxies "
                        "(as `rig hair --source DIR`; the hair assets belong to one rig version)")
    b.set_defaults(func=cmd_build)
    h = sub.add_parser("hair", help="build assets/rig/hair/ from MakeHuman's CC0 hair, eyebrow and eyelash proxies")
    h.add_argument("--source", required=True, help="folder of MakeHuman proxies with hair/, eyebrows/, eyelashes/ "
                   "(e.g. ../shared/data/makehuman_hair)")
    h.add_argument("--wheel", default=None, help="the anny wheel the rig was built from (default as `rig build`)")
    h.add_argument("--rig", default=None, help="rig folder (default assets/rig/)")
    h.add_argument("--out", default=None, help="output folder (default: hair/ inside the rig folder)")
    h.add_argument("--json", action="store_true", help="print the summary as JSON")
    h.set_defaults(func=cmd_hair)
    i = sub.add_parser("info", help="what the rig holds")
    i.add_argument("--rig", default=None, help="rig folder (default assets/rig/)")
    i.add_argument("--json", action="store_true")
    i.set_defaults(func=cmd_info)
    v = sub.add_parser("preview", help="render preview PNGs (landmarks, visemes, shapes, textures)")
    v.add_argument("--out", required=True, help="folder for the PNGs")
    v.add_argument("--rig", default=None)
    v.add_argument("--only", default=None,
                   help="comma-separated groups: landmarks,texture,below,visemes,identity,body (default all)")
    v.add_argument("--json", action="store_true")
    v.set_defaults(func=cmd_preview)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def cmd_build(args) -> int:
    from . import build, default_asset_dir
    from .wheel import anny_wheel

    out = Path(args.out) if args.out else default_asset_dir()
    try:
        summary = build.build_rig(anny_wheel(args.wheel), out, log=(lambda *a: None) if args.json else
                                  (lambda *a: print(*a, file=sys.stderr)))
    except (FileNotFoundError, KeyError, ValueError) as exc:
        print(f"rig build: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(summary, sort_keys=True))
    else:
        print(f"built {out}: version {summary['version']}, {summary['vertices']} vertices, "
              f"{summary['triangles']} triangles, height {summary['height_measured_m']} m, "
              f"{summary['build_seconds']} s")
    if args.hair_source:
        from types import SimpleNamespace

        return cmd_hair(SimpleNamespace(source=args.hair_source, wheel=args.wheel, rig=str(out), out=None,
                                        json=args.json))
    return 0


def cmd_hair(args) -> int:
    from .hair import build_hair
    from .wheel import WheelNotFound, anny_wheel

    rig = _load(args, "hair")
    if rig is None:
        return 1
    out = Path(args.out) if args.out else Path(rig.asset_dir) / "hair"
    try:
        meta = build_hair(anny_wheel(args.wheel), args.source, rig, out,
                          log=(lambda *a: None) if args.json else (lambda *a: print(*a, file=sys.stderr)))
    except (WheelNotFound, FileNotFoundError, KeyError, ValueError) as exc:
        print(f"rig hair: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(meta, sort_keys=True))
    else:
        total = sum(f["bytes"] for f in meta["files"].values())
        print(f"built {out}: {len(meta['proxies'])} proxies, {total / 1e6:.2f} MB, for rig {meta['rig_version']}")
    return 0


def _load(args, command: str):
    """The rig of `--rig` (default assets/rig/), or None after printing why it does not load."""
    from . import RigError, load_rig
    try:
        return load_rig(args.rig)
    except RigError as exc:
        print(f"rig {command}: {exc}", file=sys.stderr)
        return None


def cmd_info(args) -> int:
    rig = _load(args, "info")
    if rig is None:
        return 1
    info = rig.info()
    if args.json:
        print(json.dumps(info, sort_keys=True))
        return 0
    print(f"rig {info['version']} at {info['asset_dir']}")
    print(f"  height {info['height_m']} m (measured {info['height_measured_m']} m), "
          f"{info['vertices']} vertices, {info['triangles']} triangles")
    for n, p in info["parts"].items():
        print(f"  part {n:10s} {p['vertices']:6d} vertices {p['triangles']:6d} triangles ({p['material']})")
    print(f"  joints ({len(info['joints'])}): {' '.join(info['joints'])}")
    print(f"  face identity ({len(info['face_identity'])}): {' '.join(info['face_identity'])}")
    print(f"  body identity ({len(info['body_identity'])}): {' '.join(info['body_identity'])}")
    print(f"  animation ({len(info['animation'])}): {' '.join(info['animation'])}")
    print(f"  landmarks {info['landmarks']}, face texture {info['face_texture']}, body texture {info['body_texture']}")
    print(f"  landmark Jacobian condition {info['landmark_condition']}")
    return 0


def cmd_preview(args) -> int:
    from .preview import write_previews
    rig = _load(args, "preview")
    if rig is None:
        return 1
    files = write_previews(rig, Path(args.out), set(args.only.split(",")) if args.only else None)
    if args.json:
        print(json.dumps({"files": [str(f) for f in files]}))
    else:
        for f in files:
            print(f)
    return 0
