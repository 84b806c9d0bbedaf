#!/usr/bin/env bash
# Install the Node.js tools the exporter's validation and browser tests use (pinned by
# package-lock.json): gltf-validator, three, @pixiv/three-vrm, playwright-core.
# Chromium itself comes from Debian: apt-get install -y chromium (playwright's own browser
# download is never used: browser_check.mjs points playwright-core at /usr/bin/chromium).
set -euo pipefail
cd "$(dirname "$0")"
PLAYWRIGHT_SKIP_BROWSER_DOWNLOAD=1 npm ci --no-audit --no-fund
