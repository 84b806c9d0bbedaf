"""A real consumer of the exported files: three.js + @pixiv/three-vrm in headless Chromium.

`browser_check(files, shots_dir)` serves tools/js (viewer.html, the npm packages) and the files
from a local web server on 127.0.0.1 (random port; Starlette + uvicorn via ``avatarbooth.web``), runs tools/js/browser_check.mjs
(playwright-core driving Debian's /usr/bin/chromium) and returns the page's report: humanoid
bones and expressions found, pixels changed by posing an arm and by setting a viseme, and
screenshot paths.
"""
from __future__ import annotations

import contextlib
import json
import os
import shutil
import subprocess
from pathlib import Path

from starlette.applications import Starlette
from starlette.routing import Route

from avatarbooth.web import EXCEPTION_HANDLERS, WebError, file_response, serve_from
from avatarbooth.web import serve as web_serve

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


@contextlib.contextmanager
def serve(tools: Path, files: dict[tuple[str, str], Path]):
    """A web server on 127.0.0.1 (random free port) for ``/js/...`` (``tools``: the viewer and its
    ``node_modules``) and ``/<folder>/<name>`` for each ``files[(folder, name)]``; yields the base URL."""
    def named(request):
        path = files.get((request.path_params["folder"], request.path_params["name"]))
        if path is None:
            raise WebError(404, f"{request.url.path}: not one of the files under test")
        return file_response(path)

    app = Starlette(routes=[
        Route("/js/node_modules/{rel:path}", lambda r: serve_from(tools / "node_modules", r.path_params["rel"])),
        Route("/js/{rel:path}", lambda r: serve_from(tools, r.path_params["rel"])),
        Route("/{folder}/{name}", named)], exception_handlers=EXCEPTION_HANDLERS)
    server = web_serve(app, "127.0.0.1", 0).start()
    try:
        yield server.url.rstrip("/")
    finally:
        server.stop()


def browser_check(files, shots_dir, timeout_s: float = 240.0) -> dict:
    """Load each .glb/.vrm in three.js (+ three-vrm) in headless Chromium; returns the report."""
    ok, why = browser_available()
    if not ok:
        raise RuntimeError(why)
    tools = js_tools_dir()
    shots = Path(shots_dir)
    shots.mkdir(parents=True, exist_ok=True)
    served, rel = {}, []
    for i, f in enumerate(files):
        served[(f"a{i}", Path(f).name)] = Path(f).resolve()
        rel.append(f"../a{i}/{Path(f).name}")
    with serve(tools, served) as base:
        proc = subprocess.run(["node", str(tools / "browser_check.mjs"), base, ",".join(rel), str(shots)],
                              cwd=tools, capture_output=True, text=True, timeout=timeout_s)
    if proc.returncode != 0:
        raise RuntimeError(f"browser check failed (exit {proc.returncode}): {proc.stderr.strip()[-1500:]}")
    return json.loads(proc.stdout)
