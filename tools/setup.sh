#!/usr/bin/env bash
# Sets up everything avatarbooth needs on a fresh machine, idempotently:
# a virtual environment in .venv with the package and its test extras, the npm tools under
# tools/js (Khronos glTF Validator, three.js, three-vrm, playwright-core) and, when running as
# root on Debian, Chromium for the browser test. Quick when already done.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
# the optional C extension avatarbooth.jpeg._turbo (cropped JPEG decodes) builds against the
# system's libjpeg-turbo: its headers and a C compiler (Debian: libjpeg62-turbo-dev, build-essential)
if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null &&
   { [ ! -f /usr/include/jpeglib.h ] || ! command -v cc >/dev/null; }; then
  echo "setup: installing libjpeg62-turbo-dev and build-essential (Debian packages) for avatarbooth.jpeg's C extension" >&2
  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libjpeg62-turbo-dev build-essential >/dev/null) ||
    echo "setup: could not install them; avatarbooth.jpeg falls back to whole-photo decodes (tests/test_jpeg.py fails naming it)" >&2
fi
stamp=.venv/.avatarbooth-installed
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ] || [ setup.py -nt "$stamp" ] ||
   [ avatarbooth/jpeg/_turbo.c -nt "$stamp" ]; then
  .venv/bin/python -m pip install -q --upgrade pip wheel setuptools
  .venv/bin/python -m pip install -q -e '.[test]'
  touch "$stamp"
fi
if [ -f tools/js/package.json ] && command -v npm >/dev/null; then
  if [ ! -d tools/js/node_modules ] || [ tools/js/package.json -nt tools/js/node_modules ]; then
    if [ -f tools/js/package-lock.json ]; then
      npm ci --prefix tools/js --no-audit --no-fund --loglevel=error
    else
      npm install --prefix tools/js --no-audit --no-fund --loglevel=error
    fi
  fi
fi
if ! command -v chromium >/dev/null && [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
  echo "setup: installing Chromium (Debian package) for the browser test" >&2
  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null) ||
    echo "setup: could not install chromium; the browser test will be skipped" >&2
fi
if ! command -v espeak-ng >/dev/null && [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
  echo "setup: installing espeak-ng (Debian package): speech for the room's browser test" >&2
  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq espeak-ng >/dev/null) ||
    echo "setup: could not install espeak-ng; the room's browser test will fail naming it" >&2
fi
