#!/usr/bin/env bash
# Sets up (tools/setup.sh) and runs the test suite with pytest. Extra arguments go to pytest,
# e.g. `bash tools/test.sh -m slow` for the slow tests.
set -euo pipefail
cd "$(dirname "$0")/.."
bash tools/setup.sh
exec .venv/bin/python -m pytest "$@"
