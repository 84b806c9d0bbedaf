"""What the operator console shows and sends, as pure functions of catalogue rows and form bodies.

``capture_view`` shapes one catalogue row (the coordinator's status) for the page, with its QA
advice, file URLs, landmark preview URL and room code; ``capture_request``/``retake_request``
turn a form into the coordinator's ``capture`` request, refusing bad fields by name.
"""
from __future__ import annotations

import os
import urllib.parse
from pathlib import Path

from avatarbooth.uncertainty import sidecar_uncertainties
from avatarbooth.web import WebError, room_code, safe_path, valid_id

MAX_SUBJECT_CHARS = 120
GENDERS = ("female", "male")


class ConsoleError(WebError):
    """A request the console refuses: ``status`` is the HTTP code, the message says what to do."""


def qa_entries(qa) -> list[dict]:
    """The QA advice of a capture as ``[{check, ok, value, limit, advice}]`` (DESIGN.md, QA);
    entries that are not objects are dropped, missing keys get neutral values."""
    out = []
    for q in qa or []:
        if not isinstance(q, dict):
            continue
        out.append({"check": str(q.get("check", "")), "ok": bool(q.get("ok", True)), "value": q.get("value"),
                    "limit": q.get("limit"), "advice": str(q.get("advice") or "")})
    return out


def out_url(path: str, out_root: Path | None) -> str | None:
    """``/out/<relative path>`` of a file inside the avatar folder, else None."""
    if not path or out_root is None:
        return None
    try:
        rel = Path(path).resolve().relative_to(out_root.resolve())
    except (ValueError, OSError):
        return None
    return "/out/" + urllib.parse.quote(rel.as_posix())


#: the landmark detector node's preview image in a capture's store folder
PREVIEW_FILE = "landmarks_preview.jpg"


def preview_file(store_root: Path | None, capture_id: str) -> Path | None:
    """``STORE/<capture_id>/landmarks_preview.jpg`` when it exists (inside the store), else None;
    an id that is not a valid capture id (``avatarbooth.web.valid_id``: no ``/``, ``\\``, ``..``,
    NUL, leading dot) is None too."""
    if store_root is None or not valid_id(capture_id):
        return None
    return safe_path(store_root, [capture_id, PREVIEW_FILE])


def preview_url(store_root: Path | None, capture_id: str) -> str | None:
    """``/api/preview/<id>?v=<mtime>`` of a capture's landmark preview once it exists (the version
    changes when a reprocess rewrites it), else None."""
    path = preview_file(store_root, capture_id)
    if path is None:
        return None
    try:
        version = path.stat().st_mtime_ns
    except OSError:
        return None
    return f"/api/preview/{urllib.parse.quote(capture_id, safe='')}?v={version}"


def capture_view(row: dict, out_root: Path | None, store_root: Path | None = None) -> dict:
    """One catalogue row (the coordinator's status) as the page shows it: state, stage, reason,
    the QA advice list, the failing checks' advice, warnings, subject, files and their URLs, the
    landmark preview's URL (None until the landmark detector wrote it into ``store_root``) and,
    once exported, the ``room_code`` a visitor types in the VR room (``avatarbooth.web.room_code``)."""
    avatar = row.get("avatar") or {}
    files = dict(avatar.get("files") or row.get("files") or {})
    qa = qa_entries(row.get("qa"))
    return {
        "capture_id": str(row.get("capture_id", "")),
        "subject": str(row.get("subject", "")),
        "state": str(row.get("state", "")),
        "stage": str(row.get("stage") or ""),
        "reason": str(row.get("reason") or ""),
        "qa": qa,
        "advice": [q["advice"] or f"{q['check']} outside its limit" for q in qa if not q["ok"]],
        "warnings": [str(w) for w in row.get("warnings") or []],
        "overrides": row.get("overrides") or {},
        "recording": str(row.get("recording") or ""),
        "runs": row.get("runs", 1),
        "requested_at": row.get("requested_at"),
        "updated_at": row.get("updated_at"),
        "finished_at": row.get("finished_at"),
        "files": files,
        "urls": {k: u for k, u in ((k, out_url(v, out_root)) for k, v in files.items()) if u},
        "height_m": avatar.get("height_m"),
        "ipd_mm": avatar.get("ipd_mm"),
        # one standard deviation each, from the avatar's sidecar (avatarbooth.uncertainty)
        **sidecar_uncertainties(files.get("json"), out_root),
        "preview_url": preview_url(store_root, str(row.get("capture_id", ""))),
        "room_code": room_code(str(row["capture_id"])) if row.get("state") == "exported" and row.get("capture_id") else None,
    }


def capture_request(body: dict, recordings: list[Path]) -> dict:
    """The coordinator's ``capture`` request for a console form ``body``; raises ConsoleError(400)
    naming the bad field. ``recording`` must be one of ``recordings`` (the folders the console
    offers), so the page cannot make the station read an arbitrary path."""
    if not isinstance(body, dict):
        raise ConsoleError(400, "the request body must be a JSON object like {\"subject\": \"Ada\"}")
    unknown = sorted(set(body) - {"subject", "gender", "body_preset", "generic_face", "helmet", "recording", "notes"})
    if unknown:
        raise ConsoleError(400, f"unknown field(s) {', '.join(unknown)}; use subject, gender, body_preset, "
                                f"generic_face, helmet, recording, notes")
    subject = body.get("subject")
    if not isinstance(subject, str) or not subject.strip():
        raise ConsoleError(400, "subject: enter the visitor's name")
    subject = subject.strip()
    if len(subject) > MAX_SUBJECT_CHARS or any(ord(ch) < 32 for ch in subject):
        raise ConsoleError(400, f"subject: a name of at most {MAX_SUBJECT_CHARS} printable characters")
    overrides: dict = {}
    gender = body.get("gender") or ""
    if gender:
        if gender not in GENDERS:
            raise ConsoleError(400, f"gender: {gender!r} is not one of female, male (or leave it empty for automatic)")
        overrides["gender"] = gender
    preset = body.get("body_preset") or ""
    if preset:
        if not isinstance(preset, str) or len(preset) > 64:
            raise ConsoleError(400, "body_preset: the name of a preset of the launch file")
        overrides["body_preset"] = preset.strip()
    for key in ("generic_face", "helmet"):
        if key in body and body[key] is not None:
            if not isinstance(body[key], bool):
                raise ConsoleError(400, f"{key}: true or false")
    if body.get("generic_face"):
        overrides["generic_face"] = True
    if body.get("helmet") is False:
        overrides["helmet"] = False
    req = {"cmd": "capture", "subject": subject, "overrides": overrides, "notes": str(body.get("notes") or "")[:500]}
    rec = body.get("recording") or ""
    if rec:
        if not isinstance(rec, str):
            raise ConsoleError(400, "recording: the name of one of the offered recordings")
        by_name = {p.name: p for p in recordings}
        by_path = {str(p): p for p in recordings}
        chosen = by_name.get(rec) or by_path.get(rec)
        if chosen is None:
            raise ConsoleError(400, f"recording {rec!r} is not one the console offers "
                                    f"({', '.join(sorted(by_name)) or 'none: start the console with --recordings DIR'})")
        req["recording"] = str(chosen)
    return req


def retake_request(row: dict, note: str = "") -> dict:
    """A new capture of the subject of catalogue ``row``: same overrides and recording (DESIGN.md
    QA: a failed or badly advised capture is taken again)."""
    req = {"cmd": "capture", "subject": row["subject"], "overrides": row.get("overrides") or {},
           "notes": note or f"retake of {row['capture_id']}"}
    if row.get("recording"):
        req["recording"] = row["recording"]
    return req


def body_presets_of(launch_file: str | os.PathLike | None) -> list[str]:
    """Names of the body presets in the launch file's body_fitter params (the form offers them)."""
    if not launch_file:
        return []
    try:
        import yaml

        doc = yaml.safe_load(Path(launch_file).read_text()) or {}
    except Exception:  # noqa: BLE001 — an unreadable launch file only loses the suggestions
        return []
    for node in doc.get("nodes") or []:
        if isinstance(node, dict) and node.get("name") == "body_fitter":
            presets = (node.get("params") or {}).get("body_presets") or {}
            return sorted(str(k) for k in presets) if isinstance(presets, dict) else []
    return []
