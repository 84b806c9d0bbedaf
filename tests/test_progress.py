"""Progress of the long commands: a rich bar on a terminal, plain lines otherwise; stdout untouched.

Both tests run the real ``avatarbooth synth --count 2`` in a subprocess: once with stderr on a
pseudo-terminal (``pty``), once with stderr on a pipe and ``--json``.
"""
from __future__ import annotations

import json
import os
import pty
import re
import select
import subprocess

import pytest

from tests.runtime_helpers import PY, env

pytestmark = pytest.mark.timeout(240)
SYNTH = ["-m", "avatarbooth.cli", "synth", "--count", "2", "--scale", "0.1"]


def test_not_a_terminal_plain_lines_on_stderr_and_pure_json_on_stdout(tmp_path):
    p = subprocess.run([PY, *SYNTH, "--out", str(tmp_path / "syn"), "--json"], env=env(), capture_output=True,
                       text=True, timeout=200)
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout)["count"] == 2                   # stdout is exactly one JSON object
    lines = [ln for ln in p.stderr.splitlines() if ln.startswith("synth ")]
    assert re.fullmatch(r"synth 1/2  \d+\.\d s  ETA \d+\.\d s", lines[0]), lines
    assert re.fullmatch(r"synth 2/2  \d+\.\d s  ETA 0\.0 s", lines[-1]), lines
    assert "\x1b[" not in p.stderr and "━" not in p.stderr       # no terminal control codes, no bar


def test_on_a_terminal_a_rich_bar_with_counts_and_eta(tmp_path):
    master, slave = pty.openpty()
    e = env()
    e.update(COLUMNS="100", TERM="xterm-256color")
    proc = subprocess.Popen([PY, *SYNTH, "--out", str(tmp_path / "syn")], env=e, stdout=subprocess.PIPE,
                            stderr=slave, stdin=subprocess.DEVNULL)
    os.close(slave)
    chunks = []
    while True:
        ready, _, _ = select.select([master], [], [], 1.0)
        if ready:
            try:
                data = os.read(master, 65536)
            except OSError:   # the child closed the terminal
                break
            if not data:
                break
            chunks.append(data)
        elif proc.poll() is not None:
            break
    out, _ = proc.communicate(timeout=200)
    os.close(master)
    tty = b"".join(chunks).decode("utf-8", "replace")
    assert proc.returncode == 0, tty[-2000:]
    assert "synth" in tty and "2/2" in tty and "ETA" in tty and "━" in tty   # label, count, ETA, bar
    assert "\x1b[" in tty                                                    # drawn with terminal codes
    assert not re.search(r"synth \d/2  \d", tty)                             # not the plain lines
    assert b"wrote 2 captures" in out                                        # stdout keeps the result
