"""Coverage-guided fuzzing (atheris / libFuzzer) of every decoder of bytes from outside.

    python tools/fuzz.py --seconds 60                 # every target of tests/fuzz_targets.py, 60 s each
    python tools/fuzz.py --seconds 10 --target photo --target mcap_recording --json

Each target runs in its own process (libFuzzer owns it) starting from the target's seed inputs;
an input that raises anything but the target's typed error, runs over 10 s or pushes RSS over
2 GB is a crash: libFuzzer stops, saves it as crash-*/timeout-*/oom-* in the artifacts folder and
this script reports it. Printed per target: inputs tried, rate, RSS after the warm-up (the first
2,000 inputs) and at the end, and the crash if any. Exit status 1 if any target crashed or grew
its RSS by more than --max-growth-mb.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
WARMUP = 2000


def rss_mb() -> float:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def child(name: str, seconds: int, status: Path, work: Path) -> None:
    """Run one target under atheris until libFuzzer's -max_total_time ends the process."""
    os.environ.setdefault("OPENCV_LOG_LEVEL", "OFF")
    import atheris

    sys.path.insert(0, str(REPO))
    with atheris.instrument_imports(include=["avatarbooth", "mcap", "yaml", "tests"]):
        from tests import fuzz_targets as F

        target = F.targets()[name]
        seeds = target.seeds()
    corpus = work / "corpus"
    corpus.mkdir(parents=True, exist_ok=True)
    for i, s in enumerate(seeds):
        (corpus / f"seed{i}").write_bytes(s)
    state = {"target": name, "inputs": 0, "rss_start_mb": None, "rss_mb": rss_mb(), "t0": time.time()}
    last_write = [0.0]

    def write_status():
        state["rss_mb"] = round(rss_mb(), 1)
        state["elapsed_s"] = round(time.time() - state["t0"], 1)
        tmp = status.with_suffix(".tmp")
        tmp.write_text(json.dumps(state))
        os.replace(tmp, status)

    def one_input(data: bytes) -> None:
        state["inputs"] += 1
        if state["inputs"] == WARMUP:
            state["rss_start_mb"] = round(rss_mb(), 1)
        now = time.time()
        if now - last_write[0] > 1.0:
            last_write[0] = now
            write_status()
        F.run_one(target, data)

    write_status()
    atheris.Setup([sys.argv[0], f"-max_total_time={seconds}", "-timeout=10", "-rss_limit_mb=2048",
                   "-max_len=65536", f"-artifact_prefix={work}/", "-print_final_stats=1", str(corpus)], one_input)
    atheris.Fuzz()


def run_target(name: str, seconds: int, out: Path) -> dict:
    work = out / name
    work.mkdir(parents=True, exist_ok=True)
    status = work / "status.json"
    log = work / "libfuzzer.log"
    t0 = time.time()
    with open(log, "wb") as fh:
        p = subprocess.run([sys.executable, __file__, "--child", name, "--seconds", str(seconds), "--status", str(status),
                            "--work", str(work)], stdout=fh, stderr=subprocess.STDOUT, timeout=seconds * 3 + 120)
    st = json.loads(status.read_text()) if status.is_file() else {}
    text = log.read_text(errors="replace")
    runs = [line for line in text.splitlines() if line.startswith("Done ") and " runs in " in line]
    artifacts = sorted(str(a) for a in work.iterdir() if a.name.split("-")[0] in ("crash", "timeout", "oom", "leak"))
    rss0 = st.get("rss_start_mb") or st.get("rss_mb")
    result = {"target": name, "inputs": int(runs[-1].split()[1]) if runs else st.get("inputs", 0),
              "seconds": round(time.time() - t0, 1), "rss_start_mb": rss0, "rss_end_mb": st.get("rss_mb"),
              "rss_growth_mb": round(st["rss_mb"] - rss0, 1) if rss0 is not None and "rss_mb" in st else None,
              "exit_code": p.returncode, "artifacts": artifacts, "log": str(log)}
    if p.returncode != 0:
        tail = [ln for ln in text.splitlines() if "Error" in ln or "Exception" in ln or "==ERROR" in ln or "Traceback" in ln]
        result["crash"] = (tail[-1] if tail else text.strip().splitlines()[-1] if text.strip() else "no output")[:400]
    return result


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=int, default=60, help="time per target (default 60)")
    ap.add_argument("--target", action="append", help="a target name (repeatable); default: all")
    ap.add_argument("--out", help="folder for corpora, logs and crash artifacts (default: a temporary folder)")
    ap.add_argument("--max-growth-mb", type=float, default=50.0, help="RSS growth after the warm-up counted as a leak")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--list", action="store_true", help="list the targets and exit")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    ap.add_argument("--status", help=argparse.SUPPRESS)
    ap.add_argument("--work", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        child(args.child, args.seconds, Path(args.status), Path(args.work))
        return 0
    sys.path.insert(0, str(REPO))
    try:
        import atheris  # noqa: F401
    except ImportError:
        print("fuzz: atheris is not installed; pip install -e '.[test]' (it ships wheels for CPython 3.8-3.12 on x86-64 Linux)",
              file=sys.stderr)
        return 2
    from tests.fuzz_targets import targets

    names = args.target or sorted(targets())
    unknown = [n for n in names if n not in targets()]
    if unknown:
        print(f"fuzz: unknown target(s) {', '.join(unknown)}; known: {', '.join(sorted(targets()))}", file=sys.stderr)
        return 2
    if args.list:
        print("\n".join(names))
        return 0
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="avatarbooth-fuzz-"))
    results = []
    if not args.json:
        print(f"{'target':28s} {'inputs':>9s} {'per s':>7s} {'RSS MB start→end':>18s} {'growth':>7s}  result")
    for name in names:
        r = run_target(name, args.seconds, out)
        results.append(r)
        if not args.json:
            rate = r["inputs"] / max(args.seconds, 1)
            rss = f"{r['rss_start_mb']}→{r['rss_end_mb']}"
            verdict = "ok" if r["exit_code"] == 0 else f"CRASH {r.get('crash', '')} ({', '.join(r['artifacts'])})"
            print(f"{name:28s} {r['inputs']:9d} {rate:7.0f} {rss:>18s} {r['rss_growth_mb']!s:>7s}  {verdict}", flush=True)
    bad = [r for r in results if r["exit_code"] != 0 or (r["rss_growth_mb"] or 0) > args.max_growth_mb]
    if args.json:
        print(json.dumps({"seconds_per_target": args.seconds, "out": str(out), "targets": results}, indent=2))
    else:
        print(f"{sum(r['inputs'] for r in results)} inputs in all, {len(bad)} target(s) failed; artifacts and logs in {out}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
