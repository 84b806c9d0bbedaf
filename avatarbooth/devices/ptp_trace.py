"""Read the USB packets out of a ``gphoto2 --debug`` log (the real EOS traces in ``../shared/data/ptp/``).

libgphoto2 logs every bulk transfer as ``Writing N=0x.. bytes to port`` or ``Reading N=0x..
bytes from port`` followed by ``Hexdump of N = 0x.. bytes follows:`` and rows of
``OOOO  xx xx .. xx-xx .. xx  ascii``. One log here was saved from a web paste, so its lines carry
list numbers (``  320. ``) and the ASCII column wraps onto the next line; rows are therefore
accepted only at the next expected offset, read at fixed width.

A data phase longer than one read arrives as several reads; :func:`read_packets` joins the reads
of one container (using its length field) so each returned packet is one whole container.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

from avatarbooth.devices.ptp_codec import DATA, HEADER_SIZE, decode_header

_DIR = re.compile(r"gphoto2-port\(\d\): (Writing|Reading) (\d+)=0x[0-9a-f]+ ")
_HEX = re.compile(r"gphoto2-port\(\d\): Hexdump of (\d+) = 0x[0-9a-f]+ bytes follows")
_ROW = re.compile(r"^\s*(?:\d+\.\s+)?([0-9a-f]{4})  (.*)$")


@dataclass
class Packet:
    """One container as it crossed the bus: ``out`` host -> camera, ``in`` camera -> host."""

    direction: str
    data: bytes
    line: int  # 1-based line of the (first) hexdump in the log


def _parse_rows(lines: list[str], start: int, n: int) -> tuple[bytes, int]:
    out = bytearray()
    i = start
    while len(out) < n and i < len(lines):
        m = _ROW.match(lines[i])
        if m and int(m.group(1), 16) == len(out):
            hexpart = m.group(2)[:47]
            want = min(16, n - len(out))
            vals = re.findall(r"[0-9a-f]{2}", hexpart)[:want]
            if len(vals) != want:
                raise ValueError(f"line {i + 1}: expected {want} hex bytes, found {len(vals)}")
            out += bytes(int(v, 16) for v in vals)
        i += 1
    if len(out) != n:
        raise ValueError(f"hexdump starting near line {start}: got {len(out)} of {n} bytes")
    return bytes(out), i


def read_transfers(path: str | Path) -> list[Packet]:
    """Every bulk transfer of the log in order, one Packet per hexdump (reads not yet joined)."""
    lines = Path(path).read_text(errors="replace").splitlines()
    out: list[Packet] = []
    direction = None
    i = 0
    while i < len(lines):
        line = lines[i]
        m = _DIR.search(line)
        if m:
            direction = "out" if m.group(1) == "Writing" else "in"
            i += 1
            continue
        m = _HEX.search(line)
        if m and direction:
            n = int(m.group(1))
            data, i = _parse_rows(lines, i + 1, n)
            out.append(Packet(direction, data, i))
            continue
        i += 1
    return out


def read_packets(path: str | Path) -> list[Packet]:
    """Whole containers in order: consecutive reads of one data phase joined by its length field."""
    joined: list[Packet] = []
    pending: Packet | None = None
    need = 0
    for p in read_transfers(path):
        if pending is not None and p.direction == pending.direction:
            pending = Packet(pending.direction, pending.data + p.data, pending.line)
            if len(pending.data) >= need:
                joined.append(pending)
                pending = None
            continue
        if pending is not None:  # an unfinished container (log cut short): keep what we have
            joined.append(pending)
            pending = None
        if len(p.data) >= HEADER_SIZE:
            length, ctype, _, _ = decode_header(p.data)
            if ctype == DATA and length > len(p.data):
                pending, need = p, length
                continue
        joined.append(p)
    if pending is not None:
        joined.append(pending)
    return joined


@dataclass
class Transaction:
    """One PTP transaction from a trace: the command, its data phase (if any), the response."""

    command: bytes
    data: bytes | None
    data_direction: str | None
    response: bytes | None
    line: int


def read_transactions(path: str | Path) -> list[Transaction]:
    """Group a trace's containers into transactions (command [data] response)."""
    from avatarbooth.devices.ptp_codec import COMMAND, RESPONSE

    out: list[Transaction] = []
    cur: Transaction | None = None
    for p in read_packets(path):
        if len(p.data) < HEADER_SIZE:
            continue
        _, ctype, _, _ = decode_header(p.data)
        if ctype == COMMAND:
            if cur is not None:
                out.append(cur)
            cur = Transaction(p.data, None, None, None, p.line)
        elif cur is not None and ctype == DATA and cur.data is None:
            cur.data, cur.data_direction = p.data, p.direction
        elif cur is not None and ctype == RESPONSE:
            cur.response = p.data
            out.append(cur)
            cur = None
    if cur is not None:
        out.append(cur)
    return out


_SECTION = re.compile(r"(Supported operations|Events Supported|Device Properties Supported):\s*$")
_CODE = re.compile(r"^(?:[\d.]+ \S+: )?\s+(0x[0-9a-fA-F]{4})\b")


def read_summary(path: str | Path) -> dict:
    """A ``gphoto2 --summary`` (or --debug) dump -> {model, operations, events, properties} (first block of each)."""
    out: dict = {"model": "", "operations": [], "events": [], "properties": []}
    key = None
    names = {"Supported operations": "operations", "Events Supported": "events", "Device Properties Supported": "properties"}
    done: set[str] = set()
    for line in Path(path).read_text(errors="replace").splitlines():
        m = re.search(r"Model:\s*(.+?)\s*$", line)
        if m and not out["model"]:
            out["model"] = m.group(1)
        m = _SECTION.search(line)
        if m:
            key = names[m.group(1)]
            key = None if key in done else key
            continue
        if key:
            m = _CODE.match(line)
            if m:
                out[key].append(int(m.group(1), 16))
            else:
                done.add(key)
                key = None
    return out
