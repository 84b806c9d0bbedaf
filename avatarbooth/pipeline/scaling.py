"""``avatarbooth bench scaling``: how the landmark stage's time and memory grow with the number of
subjects in flight and with the photo size, for both decode paths (paper §5.1's costliest step).

For each photo size (a folder of captures made by ``avatarbooth synth --scale``) and each number
N of subjects in flight, N captures are handed at once to N landmark detectors in this process
(one thread each, with its own two photo threads: what N replicas do, sharing the two cores),
once with the naive full decode and once decoding for the purpose, in alternating order. Each
row gives the wall time until all N are done, the per-capture time (p50, p95), the throughput
and the peak RSS of the process (psutil, sampled every 5 ms) while they ran.
"""
from __future__ import annotations

import json
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from .bench import percentile
from .compare import PATHS, RssSampler


def _captures(folder: Path, factor: float = 1.0) -> list[tuple[str, bytes, bytes, dict]]:
    """(name, c1 JPEG, c2 JPEG, calibration dict) of each capture; ``factor`` > 1 enlarges the
    photos in memory (re-encoded at JPEG quality 95, the calibration scaled to match) for sizes
    beyond the synthesizer's 18 MP."""
    from avatarbooth.cameras import Calibration
    from avatarbooth.nodes.landmark_detector.synthetic import scaled_calibration
    from avatarbooth.recording import list_captures

    out = []
    for f in list_captures(folder):
        c1, c2 = (f / "c1.jpg").read_bytes(), (f / "c2.jpg").read_bytes()
        cal = json.loads((f / "calibration.json").read_text())
        if factor != 1.0:
            c1, c2 = _enlarged(c1, factor), _enlarged(c2, factor)
            cal = scaled_calibration(Calibration.from_dict(cal), 1.0 / factor).to_dict()
        out.append((f.name, c1, c2, cal))
    if not out:
        raise FileNotFoundError(f"{folder}: no capture folders; make some with `avatarbooth synth --out DIR --count 2 --scale S`")
    return out


def _enlarged(jpeg: bytes, factor: float) -> bytes:
    import cv2

    img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    img = cv2.resize(img, (int(round(img.shape[1] * factor)), int(round(img.shape[0] * factor))),
                     interpolation=cv2.INTER_CUBIC)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 95])
    return buf.tobytes()


def _one(capture, decode: str) -> float:
    from avatarbooth.nodes.landmark_detector.stereo import detect_stereo_landmarks

    _, c1, c2, cal = capture
    t = time.perf_counter()
    with ThreadPoolExecutor(2, thread_name_prefix="landmarks") as photos:
        detect_stereo_landmarks(c1, c2, cal, pool=photos, decode=decode)
    return 1000 * (time.perf_counter() - t)


def scaling_table(sizes: dict[str, tuple[Path, float]], subjects=(1, 2, 4, 8, 16), max_subjects: dict | None = None,
                  repeats: int = 3, progress=None) -> list[dict]:
    """Rows {megapixels, subjects, decode, wall_ms, p50_ms, p95_ms, per_min, peak_rss_mb}: the
    median wall time of ``repeats`` rounds (both paths in alternating order in each round), the
    per-capture percentiles over all rounds, the highest peak RSS.

    ``sizes``: {label (e.g. "18"): (folder of captures, enlargement factor)}; ``max_subjects``: {label: the largest N
    to run at that size} (memory: 16 full 45 MP decodes in flight hold ≈ 4 GB)."""
    rows = []
    with RssSampler() as sampler:
        for label, (folder, factor) in sizes.items():
            caps = _captures(Path(folder), factor)
            for path in PATHS:   # warm: models loaded, first-touch allocations
                _one(caps[0], path)
            mp = round(_megapixels(caps[0][3]), 1)
            for k, n in enumerate(subjects):
                if max_subjects and n > max_subjects.get(label, n):
                    continue
                batch = [caps[i % len(caps)] for i in range(n)]
                got = {path: {"wall": [], "times": [], "rss": []} for path in PATHS}
                for r in range(repeats):
                    for path in (PATHS if (k + r) % 2 == 0 else PATHS[::-1]):
                        t0 = time.time()
                        with ThreadPoolExecutor(n, thread_name_prefix="subject") as subjects_pool:
                            got[path]["times"] += list(subjects_pool.map(lambda c: _one(c, path), batch))
                        t1 = time.time()
                        got[path]["wall"].append(1000 * (t1 - t0))
                        got[path]["rss"].append(sampler.peak(t0, t1) or 0.0)
                for path in PATHS:
                    wall = float(np.median(got[path]["wall"]))
                    row = {"megapixels": mp, "subjects": n, "decode": path, "repeats": repeats,
                           "wall_ms": round(wall, 1), "p50_ms": percentile(got[path]["times"], 50),
                           "p95_ms": percentile(got[path]["times"], 95), "per_min": round(60000.0 * n / wall, 1),
                           "peak_rss_mb": max(got[path]["rss"])}
                    rows.append(row)
                    if progress:
                        progress(row)
    return rows


def _megapixels(calibration: dict) -> float:
    w, h = calibration["cameras"]["c1"]["image_size"]
    return w * h / 1e6


def plot_scaling(rows: list[dict], png: str | Path) -> Path:
    """Two panels drawn with OpenCV: wall time for N subjects and peak RSS vs N (log2 axis), one
    line per photo size and decode path (solid: purpose, thin: naive)."""
    import cv2

    W, H, pad = 1100, 490, 60
    img = np.full((H, W, 3), 255, np.uint8)
    ns = sorted({r["subjects"] for r in rows})
    sizes = sorted({r["megapixels"] for r in rows})
    colours = [(200, 80, 0), (0, 140, 0), (0, 0, 200), (120, 0, 120)]
    panels = [("wall_ms", "time for N subjects (s)", 1e-3), ("peak_rss_mb", "peak RSS (MB)", 1.0)]
    pw = (W - 3 * pad) // 2
    for p, (key, title, scale) in enumerate(panels):
        x0, y0, x1, y1 = pad + p * (pw + pad), pad, pad + p * (pw + pad) + pw, H - pad
        cv2.rectangle(img, (x0, y0), (x1, y1), (0, 0, 0), 1)
        cv2.putText(img, title, (x0, y0 - 15), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
        vmax = max((r[key] or 0) * scale for r in rows) or 1.0

        def xy(n, v):
            fx = (np.log2(n) - np.log2(ns[0])) / max(np.log2(ns[-1]) - np.log2(ns[0]), 1e-9)
            return int(x0 + 10 + fx * (pw - 20)), int(y1 - (v / vmax) * (y1 - y0 - 10))
        for n in ns:
            x, _ = xy(n, 0)
            cv2.putText(img, str(n), (x - 6, y1 + 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
        for frac in (0.0, 0.5, 1.0):
            _, y = xy(ns[0], frac * vmax)
            cv2.putText(img, f"{frac * vmax:.0f}" if vmax >= 10 else f"{frac * vmax:.1f}", (x0 - 50, y + 5),
                        cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.putText(img, "subjects in flight", (x0 + pw // 2 - 70, y1 + 42), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                    (0, 0, 0), 1, cv2.LINE_AA)
        for si, mp in enumerate(sizes):
            for path in PATHS:
                pts = [xy(r["subjects"], (r[key] or 0) * scale) for r in sorted(rows, key=lambda r: r["subjects"])
                       if r["megapixels"] == mp and r["decode"] == path]
                thick = 3 if path == "purpose" else 1
                for a, b in zip(pts, pts[1:]):
                    cv2.line(img, a, b, colours[si % len(colours)], thick, cv2.LINE_AA)
                for a in pts:
                    cv2.circle(img, a, 4 if path == "purpose" else 2, colours[si % len(colours)], -1, cv2.LINE_AA)
    for si, mp in enumerate(sizes):
        cv2.putText(img, f"{mp:g} MP", (W - 170, pad + 20 + 20 * si), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                    colours[si % len(colours)], 2, cv2.LINE_AA)
    cv2.putText(img, "thick: decode for the purpose, thin: naive full decode", (pad, 18),
                cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    png = Path(png)
    png.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(png), img):
        raise OSError(f"cannot write {png}")
    return png


def cmd_scaling(args) -> int:
    import contextlib
    import sys

    from .compare import CpuHog

    sizes = {}
    for item in args.sizes:
        label, _, folder = item.partition("=")
        folder, _, factor = folder.partition("@")
        try:
            sizes[label] = (Path(folder), float(factor or 1.0))
        except ValueError:
            folder = ""
        if not folder:
            print(f"bench scaling: --sizes takes LABEL=FOLDER or LABEL=FOLDER@FACTOR (e.g. 18=caps 45=caps@1.58), "
                  f"not {item!r}", file=sys.stderr)
            return 2

    def progress(row):
        if not args.json:
            print(f"  {row['megapixels']:5.1f} MP  {row['subjects']:3d} subjects  {row['decode']:8s} "
                  f"wall {row['wall_ms']:8.0f} ms  p50 {row['p50_ms']:7.0f}  p95 {row['p95_ms']:7.0f}  "
                  f"{row['per_min']:6.1f}/min  RSS {row['peak_rss_mb']} MB", flush=True)
    try:
        with CpuHog() if args.load else contextlib.nullcontext():
            rows = scaling_table(sizes, tuple(args.subjects), {k: args.max_subjects_large for k in sizes
                                                               if float(k) > 30}, max(1, args.repeats), progress)
    except FileNotFoundError as exc:
        print(f"bench scaling: {exc}", file=sys.stderr)
        return 1
    png = plot_scaling(rows, args.plot) if args.plot else None
    if args.json:
        print(json.dumps({"rows": rows, "plot": str(png) if png else None}))
    elif png:
        print(f"plot: {png}")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("bench-scaling", help="landmark stage time and memory vs subjects in flight and photo size, "
                                                    "naive and purposeful decode")
    p.add_argument("--sizes", nargs="+", required=True, metavar="MP=FOLDER",
                   help="photo size label and a folder of captures of that size (avatarbooth synth --scale); "
                        "FOLDER@FACTOR enlarges its photos FACTOR times in memory (45 MP from 18 MP: @1.58)")
    p.add_argument("--subjects", nargs="+", type=int, default=[1, 2, 4, 8, 16])
    p.add_argument("--max-subjects-large", type=int, default=8,
                   help="the most subjects in flight for sizes over 30 MP (memory; default 8)")
    p.add_argument("--repeats", type=int, default=3, help="rounds per configuration (default 3; the median wall time)")
    p.add_argument("--plot", default=None, help="write the PNG plot here")
    p.add_argument("--load", action="store_true", help="keep one core busy with a CPU hog meanwhile")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_scaling)
