"""OUT/index.json: the enrolled avatars of an output folder, which a VR application watches
(paper §6.2).
"""
from __future__ import annotations

import json
import os
import time
from pathlib import Path
from avatarbooth.recording import now_iso, write_bytes_atomic

INDEX_NAME = "index.json"


# ---------------------------------------------------------------------------------------------
# OUT/index.json

def update_index(out_root, capture_id: str | None = None) -> dict:
    """Rewrite OUT/index.json listing the enrolled avatars (atomic, under a lock); returns it.

    Safe against concurrent exporters: the index is rewritten while holding an exclusive lock on
    OUT/.index.lock and renamed into place, so a reader (the VR application watching the folder)
    never sees a partial index. With `capture_id` (what an export does) only that capture's
    entry is refreshed and entries whose files are gone are dropped; without it, or when the
    index is missing or unreadable, the index is rebuilt from every OUT/*/avatar.json.
    """
    return update_index_file(out_root, capture_id)


def _index_entry(cap: Path) -> dict | None:
    try:
        meta = json.loads((cap / "avatar.json").read_text())
    except (OSError, ValueError):
        return None
    if not all((cap / f).is_file() for f in ("avatar.glb", "avatar.vrm")):
        return None
    entry = {
        "capture_id": meta.get("capture_id", cap.name),
        "subject": meta.get("subject", ""),
        "exported_at": meta.get("exported_at", ""),
        "height_m": meta.get("height_m"),
        "ipd_mm": meta.get("ipd_mm"),
        "helmet": meta.get("helmet"),
        "glb": f"{cap.name}/avatar.glb",
        "vrm": f"{cap.name}/avatar.vrm",
        "json": f"{cap.name}/avatar.json",
    }
    if (cap / "face.jpg").is_file():   # the avatar's face (its .vrm thumbnail), beside the photo
        entry["face"] = f"{cap.name}/face.jpg"
    return entry


def index_json(index: dict) -> bytes:
    """The index as written: one avatar per line. Each line is encoded by json's C encoder (an
    ``indent`` falls back to the pure-Python one, which took 90 % of an export's index update:
    113 ms per export with 5 000 avatars in OUT, now a tenth of that)."""
    head = {k: v for k, v in index.items() if k != "avatars"}
    lines = ",\n".join(json.dumps(e) for e in index["avatars"])
    return (json.dumps(head)[:-1] + ',\n"avatars": [\n' + lines + "\n]}\n").encode()


def update_index_file(out_root, capture_id: str | None = None) -> dict:
    """The work of :func:`update_index` (an exclusive flock on OUT/.index.lock, then an atomic rewrite)."""
    import fcntl

    root = Path(out_root)
    root.mkdir(parents=True, exist_ok=True)
    with open(root / ".index.lock", "a+b") as lock:
        deadline = time.monotonic() + 10.0
        while True:
            try:
                fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() > deadline:
                    raise TimeoutError(f"{root / '.index.lock'} held for over 10 s by another exporter")
                time.sleep(0.005)
        try:
            old = None
            if capture_id is not None:
                try:
                    old = json.loads((root / INDEX_NAME).read_text())["avatars"]
                except (OSError, ValueError, KeyError, TypeError):
                    old = None
            if old is not None:
                base = str(root)
                entries = [e for e in old if isinstance(e, dict) and e.get("capture_id") != capture_id
                           and os.path.isfile(os.path.join(base, str(e.get("glb", ""))))]
                new = _index_entry(root / capture_id)
                if new is not None:
                    entries.append(new)
            else:
                entries = [e for e in (_index_entry(side.parent) for side in sorted(root.glob("*/avatar.json")))
                           if e is not None]
            entries.sort(key=lambda e: (str(e.get("exported_at", "")), str(e.get("capture_id", ""))))
            index = {"version": 1, "updated_at": now_iso(), "avatars": entries}
            write_bytes_atomic(root / INDEX_NAME, [index_json(index)])
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)
    return index


