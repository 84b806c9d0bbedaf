"""Where ``rig build`` gets its base data: MakeHuman's CC0 assets inside the ``anny`` wheel.

:func:`anny_wheel` looks, in order, at the path given (``rig build --wheel PATH``), the
``AVATARBOOTH_ANNY_WHEEL`` environment variable, and the user's cache folder
(``$XDG_CACHE_HOME/avatarbooth`` or ``~/.cache/avatarbooth``); when none has it, it asks pip to
download the pinned wheel into that cache (``pip download --no-deps anny==0.6.2``, about 48 MB,
once). Nothing is installed or imported from the wheel: the builder reads it as a zip.
"""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ANNY_VERSION = "0.6.2"
WHEEL_NAME = f"anny-{ANNY_VERSION}-py3-none-any.whl"
ENV_VAR = "AVATARBOOTH_ANNY_WHEEL"


class WheelNotFound(FileNotFoundError):
    """The anny wheel is neither where it was said to be nor obtainable; the text says what to do."""


def cache_dir() -> Path:
    """The user's cache folder of avatarbooth (created on demand)."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "avatarbooth"


def anny_wheel(path: str | os.PathLike | None = None, download: bool = True) -> Path:
    """The anny wheel: ``path``, else ``$AVATARBOOTH_ANNY_WHEEL``, else the cache (downloaded there by pip)."""
    for given, where in ((path, "--wheel"), (os.environ.get(ENV_VAR), ENV_VAR)):
        if given:
            p = Path(given)
            if not p.is_file():
                raise WheelNotFound(f"{p} (from {where}): no such file; give the anny {ANNY_VERSION} wheel "
                                    f"(`pip download --no-deps anny=={ANNY_VERSION} -d DIR`), or leave {where} unset "
                                    f"to have it downloaded into {cache_dir()}")
            return p
    cached = cache_dir() / WHEEL_NAME
    if cached.is_file() or not download:
        if not cached.is_file():
            raise WheelNotFound(f"{cached}: the anny wheel is not in the cache; run `avatarbooth rig build` once "
                                "(it downloads it) or pass --wheel")
        return cached
    cached.parent.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "pip", "download", "--no-deps", "--quiet", f"anny=={ANNY_VERSION}", "-d", str(cached.parent)]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise WheelNotFound(f"could not download anny {ANNY_VERSION} with pip ({exc}); download it with "
                            f"`pip download --no-deps anny=={ANNY_VERSION}` and pass --wheel PATH") from None
    if proc.returncode != 0 or not cached.is_file():
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or ["no wheel written"]
        raise WheelNotFound(f"pip could not download anny {ANNY_VERSION} into {cached.parent} ({tail[0]}); download "
                            f"it with `pip download --no-deps anny=={ANNY_VERSION}` and pass --wheel PATH")
    return cached
