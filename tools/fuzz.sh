#!/usr/bin/env bash
# Coverage-guided fuzzing of every decoder of bytes from outside (atheris), N seconds per target:
#   tools/fuzz.sh            # 60 s per target, prints inputs tried, RSS start→end and crashes
#   tools/fuzz.sh 10 --target photo --json
set -euo pipefail
cd "$(dirname "$0")/.."
seconds="${1:-60}"
[ $# -gt 0 ] && shift
exec .venv/bin/python tools/fuzz.py --seconds "$seconds" "$@"
