"""Files served only from a given root, named only by validated ids and path segments.

A path is never joined from raw text: an id must match :data:`ID_PATTERN` and each segment of a
relative path :data:`SEGMENT_PATTERN` (letters, digits, ``. _ - @ + ~``, not starting with a dot),
so ``..``, ``.``, empty segments, absolute paths, backslashes, drive letters and NUL cannot be
expressed at all. The joined path is then resolved and must still lie inside the resolved root
(a symbolic link pointing out of it is refused too) and be a regular file.

The text handed in is used as it is: it is never percent-decoded again (the server decoded the
URL once), so ``%2e%2e`` in a URL reaches here as ``..`` and is refused, and ``%252e`` reaches
here as ``%2e`` and names no file.
"""
from __future__ import annotations

import mimetypes
import re
from pathlib import Path

from starlette.responses import FileResponse

from .responses import WebError

#: a capture id (or any other id naming one folder): what ``avatarbooth.store`` makes, at most 128 characters
ID_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}")
#: one segment of a relative file path
SEGMENT_PATTERN = re.compile(r"[A-Za-z0-9_@+~-][A-Za-z0-9._@+~-]{0,254}")

CONTENT_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
                 ".mjs": "text/javascript; charset=utf-8", ".css": "text/css; charset=utf-8",
                 ".json": "application/json", ".glb": "model/gltf-binary", ".vrm": "model/gltf-binary",
                 ".png": "image/png", ".jpg": "image/jpeg", ".jpeg": "image/jpeg", ".svg": "image/svg+xml",
                 ".map": "application/json", ".wasm": "application/wasm"}


def valid_id(text) -> bool:
    """True when ``text`` is a string that can name one folder (see :data:`ID_PATTERN`)."""
    return isinstance(text, str) and ID_PATTERN.fullmatch(text) is not None


def check_id(text, what: str = "capture id") -> str:
    """``text`` when :func:`valid_id`, else WebError(404) naming the rule."""
    if not valid_id(text):
        raise WebError(404, f"{what} {str(text)[:80]!r} cannot name anything here: use letters, digits, "
                            f"'.', '_' and '-' (at most 128, not starting with a dot)")
    return text


def segments(rel) -> list[str] | None:
    """The segments of relative path ``rel`` (a ``/``-separated string or a sequence of
    segments) when every one matches :data:`SEGMENT_PATTERN`, else None."""
    parts = rel.split("/") if isinstance(rel, str) else list(rel)
    if not parts or not all(isinstance(p, str) and SEGMENT_PATTERN.fullmatch(p) for p in parts):
        return None
    return parts


def safe_path(root, rel) -> Path | None:
    """``root/rel`` resolved when ``rel`` is made of valid segments and names a regular file
    inside ``root`` (also after following links), else None."""
    parts = segments(rel)
    if root is None or parts is None:
        return None
    try:
        base = Path(root).resolve()
        path = base.joinpath(*parts).resolve()
        path.relative_to(base)
    except (ValueError, OSError):
        return None
    return path if path.is_file() else None


def content_type(path: Path) -> str:
    return CONTENT_TYPES.get(path.suffix.lower()) or mimetypes.guess_type(path.name)[0] or "application/octet-stream"


def file_response(path: Path, cache_control: str = "no-cache") -> FileResponse:
    """A response streaming ``path`` (one that :func:`safe_path` returned) with its content type."""
    return FileResponse(path, media_type=content_type(path), headers={"cache-control": cache_control})


def serve_from(root, rel, cache_control: str = "no-cache", what: str = "file") -> FileResponse:
    """The file ``rel`` inside ``root`` as a response; WebError(404) when there is none or the
    path is not one :func:`safe_path` accepts."""
    path = safe_path(root, rel)
    if path is None:
        shown = rel if isinstance(rel, str) else "/".join(map(str, rel))
        raise WebError(404, f"{what} {shown[:200]!r}: not found")
    return file_response(path, cache_control)


def serve_vendor(vendor_dir, rel: str, packages: tuple[str, ...], who: str = "this page") -> FileResponse:
    """A file of one of ``packages`` (npm package names) inside ``vendor_dir`` (``tools/js/node_modules``):
    the pages load three.js and its kin from there, never from a CDN. Anything else is a 404."""
    if not any(rel.startswith(pkg + "/") for pkg in packages):
        raise WebError(404, f"/vendor/{rel[:200]}: not a library {who} serves ({', '.join(packages)})")
    return serve_from(vendor_dir, rel, cache_control="max-age=3600", what="library file")   # they never change
