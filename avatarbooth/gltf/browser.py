"""A real consumer of the exported files: three.js + @pixiv/three-vrm in headless Chromium.

`browser_check(files, shots_dir)` serves tools/js (viewer.html, the npm packages) and the files'
folders from a local HTTP server on 127.0.0.1 (random port), runs tools/js/browser_check.mjs
(playwright-core driving Debian's /usr/bin/chromium) and returns the page's report: humanoid
bones and expressions found, pixels changed by posing an arm and by setting a viseme, and
screenshot paths.
"""
from __future__ import annotations

import contextlib
import functools
import http.server
import json
import os
import shutil
import subprocess
import tempfile
import threading
from pathlib import Path

from .validate import js_tools_dir

CHROMIUM = os.environ.get("CHROMIUM", "/usr/bin/chromium")


def browser_available() -> tuple[bool, str]:
    tools = js_tools_dir()
    if not Path(CHROMIUM).exists():
        return False, f"{CHROMIUM} is missing (apt-get install -y chromium)"
    if shutil.which("node") is None:
        return False, "node is not on PATH"
    for pkg in ("three", "@pixiv/three-vrm", "playwright-core"):
        if not (tools / "node_modules" / pkg).is_dir():
            return False, f"npm package {pkg} is missing (npm ci --prefix {tools})"
    return True, ""


class _Handler(http.server.SimpleHTTPRequestHandler):
    extensions_map = {**http.server.SimpleHTTPRequestHandler.extensions_map,
                      ".js": "text/javascript", ".mjs": "text/javascript", ".glb": "model/gltf-binary",
                      ".vrm": "model/gltf-binary", ".json": "application/json"}

    def log_message(self, *args):  # quiet
        pass


@contextlib.contextmanager
def serve(root: Path):
    """An HTTP server for `root` on 127.0.0.1 with a random free port; yields the base URL."""
    handler = functools.partial(_Handler, directory=str(root))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.1}, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}"
    finally:
        server.shutdown()
        server.server_close()
        thread.join(timeout=5)


def browser_check(files, shots_dir, timeout_s: float = 240.0) -> dict:
    """Load each .glb/.vrm in three.js (+ three-vrm) in headless Chromium; returns the report."""
    ok, why = browser_available()
    if not ok:
        raise RuntimeError(why)
    tools = js_tools_dir()
    shots = Path(shots_dir)
    shots.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="avb-serve-") as tmp:
        root = Path(tmp)
        (root / "js").symlink_to(tools.resolve())
        rel = []
        for i, f in enumerate(files):
            d = root / f"a{i}"
            d.mkdir()
            (d / Path(f).name).symlink_to(Path(f).resolve())
            rel.append(f"../a{i}/{Path(f).name}")
        with serve(root) as base:
            proc = subprocess.run(["node", str(tools / "browser_check.mjs"), base, ",".join(rel), str(shots)],
                                  cwd=tools, capture_output=True, text=True, timeout=timeout_s)
    if proc.returncode != 0:
        raise RuntimeError(f"browser check failed (exit {proc.returncode}): {proc.stderr.strip()[-1500:]}")
    return json.loads(proc.stdout)
