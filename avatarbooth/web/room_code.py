"""The room code of a capture: the six characters a visitor types to find their avatar in the VR room.

``room_code(capture_id)`` is a pure function of the capture id, so the console (which shows it
next to each exported capture) and the room (which looks it up among the exported avatars) agree
without sharing any state: the first 30 bits of SHA-256(capture id, UTF-8) written as 6 symbols
of 5 bits, most significant first, in :data:`ALPHABET` (digits and capitals without 0/O and 1/I,
which are misread on a badge). 2^30 codes: among 500 captures a day two share a code with
probability about 1e-4; the room must therefore answer a code held by several avatars by listing
them, not by picking one. A code is a name, not a secret: it lets a visitor find their avatar,
it does not grant access (the servers' guard does that).
"""
from __future__ import annotations

import hashlib

ALPHABET = "23456789ABCDEFGHJKLMNPQRSTUVWXYZ"
LENGTH = 6


def room_code(capture_id: str) -> str:
    """The 6-character room code of ``capture_id`` (see the module docstring)."""
    n = int.from_bytes(hashlib.sha256(str(capture_id).encode("utf-8")).digest()[:4], "big") >> 2
    return "".join(ALPHABET[(n >> (5 * (LENGTH - 1 - i))) & 31] for i in range(LENGTH))


def parse_room_code(text: str) -> str | None:
    """A typed code in canonical form (capitals, spaces and dashes dropped), or None when it
    cannot be a room code."""
    if not isinstance(text, str):
        return None
    code = text.strip().upper().replace(" ", "").replace("-", "")
    return code if len(code) == LENGTH and all(c in ALPHABET for c in code) else None
