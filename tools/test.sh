#!/usr/bin/env bash
# Sets up (tools/setup.sh) and runs the test suite with pytest. Extra arguments go to pytest,
# e.g. `bash tools/test.sh -m slow` for the slow tests. The tests run in two worker processes
# (pytest-xdist); `bash tools/test.sh -n 0` runs them in this one.
set -euo pipefail
cd "$(dirname "$0")/.."
bash tools/setup.sh
# two workers, one per core, each taking whole test files (module fixtures stay in one process)
exec .venv/bin/python -m pytest -n 2 --dist loadfile "$@"
