"""``avatarbooth synth``: write synthetic capture folders with ground truth."""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from avatarbooth.cli import command_error


def synthesize(out: str | Path, count: int, seed: int = 0, faces: str | None = None, dslr_scale: float = 1.0,
               start: int = 0, progress=None, same_station: bool = False, gaze: str = "camera",
               eye_model=None, depth_noise: str = "basic", photo_shape: bool = False,
               clothing: str = "none", head_turn_deg: float | None = None,
               side_light: float = 0.0, droop_lid_mm: float | None = None, hair: str = "auto",
               hair_depth: bool = False, glasses: bool = False, beard: float = 0.0) -> list[dict]:
    """Write ``count`` capture folders ``OUT/syn-SSSS-III`` (index ``start`` on); returns one
    summary dict per capture (folder, capture_id, truth highlights, timings)."""
    from avatarbooth.recording import write_capture
    from avatarbooth.rig import load_rig
    from avatarbooth.synth.options import SynthOptions
    from avatarbooth.synth.capture import synthesize_capture
    from avatarbooth.synth.faces import load_face_photos
    from avatarbooth.synth.gaze import EyeModel

    rig = load_rig()
    photos = load_face_photos(str(Path(faces).resolve()) if faces else None)
    options = SynthOptions(dslr_scale=dslr_scale, same_station=same_station, gaze=gaze,
                           eye_model=eye_model or EyeModel(), depth_noise=depth_noise,
                           photo_shape=photo_shape, clothing=clothing, head_turn_deg=head_turn_deg,
                           side_light=side_light, droop_lid_mm=droop_lid_mm, hair=hair, hair_depth=hair_depth,
                           glasses=glasses, beard=beard)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    from avatarbooth.progress import track

    for i in track(range(start, start + count), "synth"):
        t0 = time.perf_counter()
        capture, timings = synthesize_capture(i, seed, photos, rig, options)
        folder = write_capture(out / capture.capture_id, capture)
        timings["write_ms"] = (time.perf_counter() - t0) * 1e3 - timings["total_ms"]
        timings["total_ms"] += timings["write_ms"]
        t = capture.truth
        row = {"folder": str(folder), "capture_id": capture.capture_id, "subject": capture.subject,
               "height_m": t["height_m"], "ipd_mm": t["ipd_mm"], "gender": t["gender"],
               "face_photo": t["extras"]["face_photo"], "hair": t["hair"]["style"], "timings_ms": {k: round(v, 1) for k, v in timings.items()}}
        rows.append(row)
        if progress:
            progress(row)
    return rows


def cmd_synth(args) -> int:
    from avatarbooth.synth.faces import FacePhotoError

    if args.count < 1:
        print(f"synth: --count must be at least 1, got {args.count}", file=sys.stderr)
        return 2
    if not (0.05 <= args.scale <= 1.0):
        print(f"synth: --scale must be in 0.05..1.0 (1.0 = the real 18 MP), got {args.scale}", file=sys.stderr)
        return 2

    from avatarbooth.synth.gaze import EyeModel

    if not (0.8 <= args.eyeball_scale <= 1.2 and 0.7 <= args.iris_scale <= 1.3 and 0.0 <= args.cornea_bulge_mm <= 3.0):
        print("synth: the eye model is out of range: --eyeball-scale 0.8..1.2, --iris-scale 0.7..1.3, "
              f"--cornea-bulge-mm 0..3 (got {args.eyeball_scale}, {args.iris_scale}, {args.cornea_bulge_mm})",
              file=sys.stderr)
        return 2
    from avatarbooth.rig.hair_fit import NONE, style_names

    hair = str(args.hair).strip().lower()
    styles = style_names()
    if hair not in ("auto", NONE, *styles):
        return command_error(f"avatarbooth synth: --hair {args.hair!r}: choose auto, none or a style of assets/rig/hair "
                             f"({', '.join(styles) or 'none built: `avatarbooth rig hair --source DIR`'})", 2)
    if args.head_turn is not None and not 0.0 <= args.head_turn <= 40.0:
        print(f"synth: --head-turn must be 0..40 degrees (got {args.head_turn})", file=sys.stderr)
        return 2
    if not 0.0 <= args.side_light <= 0.9:
        print(f"synth: --side-light must be 0..0.9 (got {args.side_light})", file=sys.stderr)
        return 2
    if args.droop_lid is not None and not 0.0 <= args.droop_lid <= 3.0:
        print(f"synth: --droop-lid must be 0..3 mm (got {args.droop_lid})", file=sys.stderr)
        return 2
    if not 0.0 <= args.beard <= 1.0:
        print(f"synth: --beard must be 0..1 (got {args.beard})", file=sys.stderr)
        return 2
    eye_model = EyeModel(eyeball_scale=args.eyeball_scale, iris_scale=args.iris_scale,
                         cornea_bulge_mm=args.cornea_bulge_mm)

    def progress(row):
        if not args.json:
            print(f"{row['capture_id']}  {row['gender']:6s} height {row['height_m']:.3f} m  IPD {row['ipd_mm']:.1f} mm"
                  f"  face {row['face_photo']}  hair {row['hair']}  {row['timings_ms']['total_ms'] / 1000:.1f} s", flush=True)

    try:
        rows = synthesize(args.out, args.count, args.seed, args.faces, args.scale, args.start, progress,
                          args.same_station, args.gaze, eye_model, args.depth_noise, args.photo_shape,
                          args.clothing, args.head_turn, args.side_light, args.droop_lid, hair, args.hair_depth,
                          args.glasses, args.beard)
    except FacePhotoError as exc:
        return command_error(f"avatarbooth synth: {exc}")
    except ModuleNotFoundError as exc:
        if exc.name and exc.name.startswith("avatarbooth.rig"):
            print("synth: the template rig (avatarbooth.rig) is not available in this checkout; build it first",
                  file=sys.stderr)
            return 1
        raise
    totals = [r["timings_ms"]["total_ms"] for r in rows]
    if args.json:
        print(json.dumps({"out": str(Path(args.out).resolve()), "count": len(rows), "seed": args.seed,
                          "mean_s_per_capture": round(sum(totals) / len(totals) / 1000, 3), "captures": rows}))
    else:
        print(f"wrote {len(rows)} captures to {args.out} ({sum(totals) / len(totals) / 1000:.1f} s per capture)")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("synth", help="write synthetic captures with ground truth (truth.json)",
                              description="Render synthetic captures of rig-made subjects with real face photos "
                                          "in the station of paper §3, in the recording format, with truth.json.")
    p.add_argument("--out", required=True, help="folder to write the capture folders into")
    p.add_argument("--count", type=int, default=1, help="number of captures (default 1)")
    p.add_argument("--seed", type=int, default=0, help="random seed; the same seed gives the same captures")
    p.add_argument("--faces", default=None,
                   help="folder of frontal face photos (e.g. ../shared/data/faces_london); default: "
                        "scikit-image's public-domain astronaut")
    p.add_argument("--scale", type=float, default=1.0,
                   help="DSLR resolution factor (1.0 = 3456x5184, the default; less for fast tests)")
    p.add_argument("--start", type=int, default=0, help="index of the first capture (default 0)")
    p.add_argument("--same-station", action="store_true",
                   help="one jittered station for all captures of the seed (default: a new jitter per capture)")
    p.add_argument("--gaze", choices=("camera", "parallel"), default="camera",
                   help="the eyes fixate a point between the DSLRs (camera, the default: as in the booth) or look "
                        "straight ahead (parallel: the gaze at infinity); truth.json ipd_mm is the eyes' "
                        "rotation-centre distance either way")
    p.add_argument("--eyeball-scale", type=float, default=1.0, help="eye model: eyeball radius factor (0.8..1.2)")
    p.add_argument("--iris-scale", type=float, default=1.0, help="eye model: iris diameter factor (0.7..1.3)")
    p.add_argument("--cornea-bulge-mm", type=float, default=0.0,
                   help="eye model: corneal bulge in front of the pupil, mm (0..3)")
    p.add_argument("--depth-noise", choices=("basic", "kinect_v2"), default="basic",
                   help="depth sensor model: basic (Gaussian noise, dropouts) or kinect_v2 (also holes, wide "
                        "flying pixels, multipath near the wall, a floor off level; avatarbooth.synth.depth_noise)")
    p.add_argument("--photo-shape", action="store_true",
                   help="give each subject the face photo's proportions (face weights fitted to its landmarks) "
                        "instead of random face weights: the subject looks like the person (for eval likeness)")
    p.add_argument("--clothing", choices=("none", "loose"), default="none",
                   help="loose: the depth map sees a loose shirt over the trunk (1-3 cm of ease, hanging from the "
                        "chest; avatarbooth.synth.clothing); truth.json keeps the body's own torso widths")
    p.add_argument("--hair", default="auto",
                   help="the subjects' hair: auto (the default: the style the station's classifier reads in each "
                        "source photo, tinted to the colour measured there), none (bald) or a style of "
                        "assets/rig/hair (short04, short01, short03, bob02, bob01, ponytail01, long01, braid01)")
    p.add_argument("--hair-depth", action="store_true",
                   help="the depth map sees the hair too (default: the DSLR photos only; truth.json's height is "
                        "the scalp's top, which hair would hide from the depth sensor)")
    p.add_argument("--head-turn", type=float, default=None, metavar="DEG",
                   help="turn every head DEG degrees (0..40), left and right in turn, to test the landmarks "
                        "on turned heads (`eval landmarks --captures`); default: facing the cameras")
    p.add_argument("--glasses", action="store_true",
                   help="every subject wears full-rim glasses (a random frame and tint, painted on the face; "
                        "avatarbooth.synth.accessories), a hard view for `eval landmarks`")
    p.add_argument("--beard", type=float, default=0.0, metavar="F",
                   help="every subject has a beard and moustache of density F (0 shaven, the default, .. 1 full), "
                        "in the colour of the subject's brows")
    p.add_argument("--side-light", type=float, default=0.0, metavar="F",
                   help="strong side light for `eval landmarks`: a hard light 80° to the subject's left of "
                        "0.9 F while the soft boxes dim (F 0..0.9; avatarbooth.synth.dslr.soft_box_shading); "
                        "default 0 (the booth's balanced soft boxes)")
    p.add_argument("--droop-lid", type=float, default=None, metavar="MM",
                   help="a partly closed eye: the subject's right upper lid lowered to MM above the pupil "
                        "(0..3; 0 = on the pupil) for `eval landmarks` and `eval captures`; default: both eyes open")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_synth)
