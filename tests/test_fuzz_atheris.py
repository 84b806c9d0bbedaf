"""The long fuzz run (``-m fuzz``): each decoder under atheris for 60 s in its own process.

Passes when libFuzzer found no input that raises anything but the target's typed error, runs
over 10 s or pushes RSS over 2 GB, and RSS grew by at most 50 MB after the warm-up. The table of
inputs tried per target is printed (``-s``) and is what ``tools/fuzz.sh`` prints too.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.fuzz_targets import targets

REPO = Path(__file__).resolve().parents[1]
SECONDS = int(os.environ.get("AVATARBOOTH_FUZZ_SECONDS", "60"))   # per target


@pytest.mark.fuzz
@pytest.mark.timeout(SECONDS * 3 + 180)
@pytest.mark.parametrize("name", sorted(targets()))
def test_atheris_finds_no_crash_hang_or_growth(name, tmp_path):
    p = subprocess.run([sys.executable, str(REPO / "tools" / "fuzz.py"), "--seconds", str(SECONDS), "--target", name,
                        "--out", str(tmp_path), "--json"], capture_output=True, text=True, timeout=SECONDS * 3 + 150)
    assert p.returncode in (0, 1), p.stderr[-2000:]
    r = json.loads(p.stdout)["targets"][0]
    print(f"\n{name}: {r['inputs']} inputs in {SECONDS} s, RSS {r['rss_start_mb']} -> {r['rss_end_mb']} MB")
    assert r["exit_code"] == 0, f"{r.get('crash')}: {r['artifacts']} (log {r['log']})"
    assert r["inputs"] > 0
    assert r["rss_growth_mb"] is not None and r["rss_growth_mb"] <= 50, r
