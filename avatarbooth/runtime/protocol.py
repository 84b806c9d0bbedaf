"""The bus protocol between nodes and the broker (DESIGN.md Messages rule 4; zguide ch. 4 and 7).

Work socket: every node has one DEALER connected to the bus's ROUTER. Frames (after the routing id):

| node -> bus | meaning |
|---|---|
| ``HELLO`` json | register: {node, group, replica, pid, inputs, join, window, join_deadline_s} |
| ``PUT`` seq work_id *message | store this message (``work_id`` = the work item it derives from, or empty) |
| ``FREE`` work_id | the work item's ``process`` is over and its outputs are sent, not yet ACKed: send this replica its next item (the item stays in flight, redelivered if the replica dies) |
| ``DONE`` work_id | the work item is finished and all its outputs were ACKed: forget it |
| ``BYE`` | clean disconnect: requeue anything still in flight now |

| bus -> node | meaning |
|---|---|
| ``WELCOME`` json | registered; {heartbeat_s} |
| ``ACK`` seq | the message is stored (and will be delivered to every consuming group) |
| ``BUSY`` seq | the bus's byte budget is full: send the same message again later (backpressure) |
| ``NACK`` seq reason | the message is malformed; ``reason`` names the problem (not retried) |
| ``WORK`` work_id json(parts, ready_at, sent_at) *messages | one work item: one message, or a joined bundle (parts = frame counts; when it was ready and sent, epoch s) |

Heartbeat socket (a second DEALER, driven by a thread, so liveness never waits behind 10 MB
frames): ``HB`` worker_key json(stats) -> ``HB`` ``ok``|``unknown`` (unknown = register again).

Control socket (ROUTER, REQ clients): one JSON request -> one JSON reply: ``{"cmd": "stats"}``,
``{"cmd": "workers"}``, ``{"cmd": "runs"}`` (the capture runs a journalled bus holds).

Telemetry socket (PUB): ``topic`` + the message frames, for every message the bus stores
(topic = schema name) and for ``Log``/``Heartbeat`` records. Lossy by design: taps only.
"""
from __future__ import annotations

import math
import os
import tempfile
from pathlib import Path

HELLO, WELCOME, PUT, ACK, BUSY, NACK, DONE, WORK, BYE, HB, TEL, FREE = (
    b"HELLO", b"WELCOME", b"PUT", b"ACK", b"BUSY", b"NACK", b"DONE", b"WORK", b"BYE", b"HB", b"TEL", b"FREE")

ENDPOINT_NAMES = ("work", "hb", "ctl", "pub", "coordinator")

#: longest path libzmq accepts for ipc:// (sockaddr_un.sun_path minus the NUL)
IPC_PATH_MAX = 107


class ProtocolError(ValueError):
    """A bus control frame (HELLO, WORK header, heartbeat stats) that does not match the protocol;
    the text names the frame and the field."""


#: a HELLO's fields: name -> (accepted types, required); inputs/outputs are lists of schema names
_HELLO_FIELDS = {"node": (str, True), "group": (str, False), "replica": (int, False), "pid": (int, False),
                 "inputs": (list, False), "outputs": (list, False), "join": (bool, False), "window": (int, False),
                 "join_deadline_s": ((int, float, type(None)), False)}
#: the most work items one replica may hold at once (credit window)
MAX_WINDOW = 1024


def _json_frame(frame: bytes, what: str):
    import json

    try:
        return json.loads(bytes(frame))
    except (ValueError, RecursionError) as exc:   # UnicodeDecodeError is a ValueError
        raise ProtocolError(f"{what}: not JSON ({exc})") from None


def parse_hello(frame: bytes) -> dict:
    """A HELLO frame -> its checked JSON object (see the table above); ProtocolError naming the field."""
    info = _json_frame(frame, "HELLO")
    if not isinstance(info, dict):
        raise ProtocolError(f"HELLO must be a JSON object, got {type(info).__name__}")
    for name, (types, required) in _HELLO_FIELDS.items():
        if name not in info:
            if required:
                raise ProtocolError(f"HELLO.{name} is missing")
            continue
        v = info[name]
        if not isinstance(v, types) or (types is int and isinstance(v, bool)):
            raise ProtocolError(f"HELLO.{name} has the wrong type ({type(v).__name__})")
        if isinstance(v, list) and not all(isinstance(x, str) for x in v):
            raise ProtocolError(f"HELLO.{name} must be a list of schema names")
    if not info["node"]:
        raise ProtocolError("HELLO.node is empty")
    if not 1 <= info.get("window", 1) <= MAX_WINDOW:
        raise ProtocolError(f"HELLO.window must be 1..{MAX_WINDOW}, got {info['window']}")
    if not 0 <= info.get("replica", 0) < 1 << 31 or not 0 <= info.get("pid", 0) < 1 << 31:
        raise ProtocolError("HELLO.replica and HELLO.pid must be non-negative 32-bit integers")
    return info


def parse_work_header(frame: bytes, n_frames: int) -> tuple[list[int], float, float]:
    """A WORK item's JSON header -> (the frame count of each part, which must add up to
    ``n_frames``; ``ready_at`` and ``sent_at``: epoch seconds when the bus held all the item's
    inputs and when it sent it, 0.0 where absent — the queue wait is their difference)."""
    header = _json_frame(frame, "WORK header")
    parts = header.get("parts") if isinstance(header, dict) else None
    if not isinstance(parts, list) or not all(isinstance(c, int) and not isinstance(c, bool) and c >= 2 for c in parts):
        raise ProtocolError("WORK header.parts must be a list of frame counts (at least 2 each)")
    if sum(parts) != n_frames:
        raise ProtocolError(f"WORK header.parts adds up to {sum(parts)} frames, the item has {n_frames}")
    times = [header.get(k, 0.0) for k in ("ready_at", "sent_at")]
    times = [float(t) if isinstance(t, (int, float)) and not isinstance(t, bool) and math.isfinite(t) else 0.0 for t in times]
    return parts, times[0], times[1]


def parse_stats(frame: bytes) -> dict:
    """A heartbeat's JSON stats -> a flat dict of finite numbers and short strings (anything else dropped)."""
    stats = _json_frame(frame, "HB stats")
    if not isinstance(stats, dict):
        raise ProtocolError(f"HB stats must be a JSON object, got {type(stats).__name__}")
    return {str(k)[:64]: v for k, v in stats.items()
            if isinstance(v, (bool, int)) and abs(v) < 1 << 63 or isinstance(v, float) and math.isfinite(v)
            or isinstance(v, str) and len(v) <= 256}


def default_run_dir() -> Path:
    """Where a station keeps its sockets and state file: $AVATARBOOTH_RUN or /tmp/avatarbooth-$UID."""
    env = os.environ.get("AVATARBOOTH_RUN")
    if env:
        return Path(env)
    return Path(tempfile.gettempdir()) / f"avatarbooth-{os.getuid()}"


def ipc_endpoints(run_dir: str | os.PathLike) -> dict[str, str]:
    """ipc:// endpoints of one station under ``run_dir``."""
    run_dir = Path(run_dir).resolve()
    out = {}
    for name in ENDPOINT_NAMES:
        path = run_dir / f"{name}.sock"
        if len(str(path)) > IPC_PATH_MAX:
            raise ValueError(f"{path}: ipc socket path longer than {IPC_PATH_MAX} characters; "
                             f"use a shorter --run directory or tcp://127.0.0.1 endpoints")
        out[name] = f"ipc://{path}"
    return out


def check_endpoint(endpoint: str, curve: bool = False) -> str:
    """DESIGN.md Messages rule 7: ipc:// or tcp://127.0.0.1 unless CURVE is configured."""
    if endpoint.startswith("ipc://") or endpoint.startswith("inproc://"):
        return endpoint
    if endpoint.startswith("tcp://"):
        host = endpoint[6:].rsplit(":", 1)[0]
        if host in ("127.0.0.1", "localhost", "[::1]") or curve:
            return endpoint
        raise ValueError(f"{endpoint}: a tcp:// endpoint off loopback needs CURVE keys and an allow-list "
                         f"(set station.curve in the launch file); use ipc:// or tcp://127.0.0.1 otherwise")
    raise ValueError(f"{endpoint}: endpoints must be ipc://PATH or tcp://127.0.0.1:PORT")


def set_common(sock, linger_ms: int = 200) -> None:
    """Linger on every socket (DESIGN.md rule 6) so ``ctx.term()`` never hangs."""
    import zmq

    sock.setsockopt(zmq.LINGER, linger_ms)


# ---------------------------------------------------------------------------- CURVE (rule 7)
# A station spanning hosts sets ``station.curve: {keys: DIR}`` in its launch file; DIR is made by
# ``avatarbooth bus keys DIR``: server.key / server.key_secret (the bus and the coordinator),
# client.key / client.key_secret (nodes and the CLI) and allowed/ (the public keys admitted).
# Every socket then uses CURVE, and each server runs a ZAP authenticator that admits only the
# keys in allowed/ (CURVE alone admits anyone who knows the server key).

def make_keys(folder: str | os.PathLike) -> dict:
    """Create a server and a client key pair and allow the client; returns the paths."""
    import shutil

    import zmq.auth

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "allowed").mkdir(exist_ok=True)
    server_pub, server_sec = zmq.auth.create_certificates(folder, "server")
    client_pub, client_sec = zmq.auth.create_certificates(folder, "client")
    shutil.copy(client_pub, folder / "allowed" / "client.key")
    os.chmod(server_sec, 0o600)
    os.chmod(client_sec, 0o600)
    return {"server": server_pub, "client": client_pub, "allowed": str(folder / "allowed")}


def make_client_keys(folder: str | os.PathLike, server_key: str | os.PathLike) -> dict:
    """A processing host's key folder: its own client key pair and a copy of the bus host's public
    ``server.key``. Its ``client.key`` must then be copied into the bus host's ``allowed/``."""
    import shutil

    import zmq.auth

    folder, server_key = Path(folder), Path(server_key)
    pub, sec = _load(server_key, False)
    if sec is not None:
        raise ValueError(f"{server_key}: holds the server's secret key; give the public server.key (the secret stays on the bus host)")
    folder.mkdir(parents=True, exist_ok=True)
    client_pub, client_sec = zmq.auth.create_certificates(folder, "client")
    os.chmod(client_sec, 0o600)
    shutil.copy(server_key, folder / "server.key")
    return {"client": client_pub, "server": str(folder / "server.key")}


def _load(path: Path, secret: bool):
    import zmq.auth

    if not path.is_file():
        raise FileNotFoundError(f"{path}: missing CURVE key; create the key folder with `avatarbooth bus keys DIR`")
    pub, sec = zmq.auth.load_certificate(str(path))
    if secret and sec is None:
        raise ValueError(f"{path}: not a secret key file")
    return pub, sec


_AUTHENTICATORS = {}


def curve_server(sock, curve: dict | None) -> None:
    """Make ``sock`` a CURVE server admitting only the allowed client keys (no-op without curve)."""
    if not curve:
        return
    import zmq
    from zmq.auth.thread import ThreadAuthenticator

    folder = Path(curve["keys"])
    pub, sec = _load(folder / "server.key_secret", True)
    ctx = sock.context
    if id(ctx) not in _AUTHENTICATORS:
        auth = ThreadAuthenticator(ctx)
        auth.start()
        auth.configure_curve(domain="*", location=str(folder / "allowed"))
        _AUTHENTICATORS[id(ctx)] = auth
    sock.setsockopt(zmq.CURVE_SERVER, 1)
    sock.setsockopt(zmq.CURVE_PUBLICKEY, pub)
    sock.setsockopt(zmq.CURVE_SECRETKEY, sec)


def curve_client(sock, curve: dict | None) -> None:
    """Give ``sock`` the client key pair and the server's public key (no-op without curve)."""
    if not curve:
        return
    import zmq

    folder = Path(curve["keys"])
    server_pub, _ = _load(folder / "server.key", False)
    pub, sec = _load(folder / "client.key_secret", True)
    sock.setsockopt(zmq.CURVE_SERVERKEY, server_pub)
    sock.setsockopt(zmq.CURVE_PUBLICKEY, pub)
    sock.setsockopt(zmq.CURVE_SECRETKEY, sec)


def stop_authenticators() -> None:
    for auth in _AUTHENTICATORS.values():
        try:
            auth.stop()
        except Exception:  # noqa: BLE001
            pass
    _AUTHENTICATORS.clear()
