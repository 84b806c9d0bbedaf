"""Launch files: parse and check one (DESIGN.md "Launch files"); the format is in ``launcher.py``.

Every field is checked where it is read, so a file that is not a launch file — bad YAML, a list
where a mapping belongs, a word where a number belongs, a path with a NUL byte — gives a
:class:`LaunchError` naming the file, the node and the field, and nothing starts.
"""
from __future__ import annotations

import copy
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from avatarbooth.runtime import protocol as P

#: impl words of the device nodes -> implementation (module, or module:Class)
IMPLS = {
    "dslr_trigger": {"player": "avatarbooth.nodes.dslr_trigger.player:DslrPlayer",
                     "ptp": "avatarbooth.nodes.dslr_trigger.ptp",
                     "gphoto2": "avatarbooth.nodes.dslr_trigger.gphoto2"},
    "depth_grabber": {"player": "avatarbooth.nodes.depth_grabber.player:DepthPlayer",
                      "orbbec": "avatarbooth.nodes.depth_grabber.orbbec",
                      "azure-kinect": "avatarbooth.nodes.depth_grabber.azure_kinect",
                      "realsense": "avatarbooth.nodes.depth_grabber.realsense",
                      "kinect": "avatarbooth.nodes.depth_grabber.kinect"},
    "coordinator": {"default": "avatarbooth.nodes.coordinator.node:Coordinator"},
    "recorder": {"mcap": "avatarbooth.nodes.recorder.node:Recorder"},
}

RESTART_POLICIES = ("always", "on-failure", "never")
PACKAGE_LAUNCH_DIR = Path(__file__).resolve().parent


class LaunchError(ValueError):
    """A launch file that cannot be started; the text names the file, the node and the field."""


@dataclass
class NodeSpec:
    name: str
    target: str
    replicas: int = 1
    params: dict = field(default_factory=dict)
    restart: str = "on-failure"
    max_restarts: int = 10            # consecutive quick crashes before giving up
    ready_timeout_s: float = 120.0
    window: int = 1
    env: dict = field(default_factory=dict)
    timeout_s: float | None = None      # health kill: a process() running longer exits the replica
    remote: bool = False                # runs on another host (its launch file has station.attach): declared to the bus only


@dataclass
class Station:
    path: Path
    name: str
    run_dir: Path
    out: Path
    store: Path
    endpoints: dict
    bus: dict
    nodes: list[NodeSpec]
    capture_deadline_s: float = 120.0
    curve: dict | None = None
    attach: bool = False                # no bus here: the nodes join the bus of another host at ``endpoints``
    log_max_bytes: int = 10 << 20
    log_keep: int = 3
    threads_per_node: int = 1           # OpenCV / BLAS / OpenMP threads in each node process (0: the libraries' own choice)


def resolve_launch_path(path: str | os.PathLike) -> Path:
    """A launch file path, or the name of one shipped in avatarbooth.launch ("replay", "station.yaml")."""
    p = Path(path)
    if p.is_file():
        return p
    for cand in (PACKAGE_LAUNCH_DIR / p.name, PACKAGE_LAUNCH_DIR / f"{p.name}.yaml"):
        if cand.is_file():
            return cand
    raise LaunchError(f"{path}: no such launch file (shipped ones: "
                      f"{', '.join(sorted(x.name for x in PACKAGE_LAUNCH_DIR.glob('*.yaml')))})")


def load_launch(path: str | os.PathLike, *, out: str | None = None, store: str | None = None,
                run_dir: str | None = None, replace: dict | None = None, drop: list | None = None) -> Station:
    """Parse and check a launch file. ``replace`` = {node name: implementation}, ``drop`` = node names to leave out."""
    path = resolve_launch_path(path)
    try:
        doc = yaml.safe_load(path.read_bytes()) or {}   # bytes: yaml detects the encoding, rejects bad text
    except (yaml.YAMLError, RecursionError) as exc:
        raise LaunchError(f"{path}: not valid YAML ({str(exc)[:300]})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("nodes"), list):
        raise LaunchError(f"{path}: a launch file needs a `nodes:` list")
    st = _mapping(doc.get("station"), f"{path}: station")
    name = str(st.get("name") or path.stem)
    try:
        run = Path(run_dir or st.get("run_dir") or (P.default_run_dir() / name))
        out_dir = Path(out or st.get("out") or "out").resolve()
        store_dir = Path(store or st.get("store") or "captures").resolve()
        if any("\0" in str(p) for p in (run, out_dir, store_dir)):
            raise ValueError("a folder name holds a NUL byte")
        endpoints = P.ipc_endpoints(run)
    except (TypeError, ValueError) as exc:   # a folder that is not a path (a list, a NUL byte, too long for ipc)
        raise LaunchError(f"{path}: station.run_dir/out/store: {exc}") from None
    for k, v in _mapping(doc.get("endpoints"), f"{path}: endpoints").items():
        if k not in P.ENDPOINT_NAMES:
            raise LaunchError(f"{path}: endpoints.{k} is not one of {', '.join(P.ENDPOINT_NAMES)}")
        try:
            endpoints[k] = P.check_endpoint(str(v), curve=bool(st.get("curve")))
        except ValueError as exc:
            raise LaunchError(f"{path}: endpoints.{k}: {exc}") from None
    attach = st.get("attach", False)
    if not isinstance(attach, bool):
        raise LaunchError(f"{path}: station.attach must be true or false, got {attach!r:.80}")
    if attach and not (doc.get("endpoints") and st.get("curve")):
        raise LaunchError(f"{path}: station.attach joins the bus of another host: give its endpoints (work, hb) "
                          f"and station.curve (keys made by `avatarbooth bus keys DIR --client-of SERVER_KEY`)")
    curve = st.get("curve") or None
    if curve is not None:
        if not isinstance(curve, dict) or not curve.get("keys"):
            raise LaunchError(f"{path}: station.curve must be {{keys: DIR}} (a folder made by `avatarbooth bus keys DIR`)")
        try:
            keys = Path(str(curve["keys"])).resolve()      # relative to the working directory, like out and store
        except (OSError, ValueError) as exc:
            raise LaunchError(f"{path}: station.curve.keys: {exc}") from None
        needed = ("server.key", "client.key", "client.key_secret") if attach else (
            "server.key", "server.key_secret", "client.key", "client.key_secret", "allowed")
        for f in needed:
            if not (keys / f).exists():
                raise LaunchError(f"{path}: station.curve.keys: {keys / f} is missing; create the folder with `avatarbooth bus keys {keys}`")
        curve = {"keys": str(keys.resolve())}
    subst = {"${out}": str(out_dir), "${store}": str(store_dir), "${run}": str(run)}
    deadline = _number(st.get("capture_deadline_s", 120.0), f"{path}: station.capture_deadline_s")
    station_params = {"out": str(out_dir), "store": str(store_dir), "run_dir": str(run), "capture_deadline_s": deadline}
    nodes, seen = [], set()
    for i, nd in enumerate(doc["nodes"]):
        where = f"{path}: nodes[{i}]"
        if not isinstance(nd, dict) or not nd.get("name"):
            raise LaunchError(f"{where}: each node needs a `name`")
        nname = str(nd["name"])
        where = f"{path}: node {nname}"
        if nname in seen:
            raise LaunchError(f"{where}: the name is used twice")
        seen.add(nname)
        if drop and nname in drop:
            continue
        target = (replace or {}).get(nname) or nd.get("module")
        impl = nd.get("impl")
        if impl is not None and not isinstance(impl, str):
            raise LaunchError(f"{where}: impl must be a word, got {type(impl).__name__}")
        if (replace or {}).get(nname) in (IMPLS.get(nname) or {}):
            target, impl = None, replace[nname]
        if not target:
            choices = IMPLS.get(nname) or {}
            impl = impl or ("default" if "default" in choices else None)
            if impl not in choices:
                raise LaunchError(f"{where}: give `module: package.module:Class` or `impl:` one of "
                                  f"{', '.join(choices) or '(none known for this node)'}")
            target = choices[impl]
        restart = str(nd.get("restart", "on-failure"))
        if restart not in RESTART_POLICIES:
            raise LaunchError(f"{where}: restart must be one of {', '.join(RESTART_POLICIES)}, got {restart!r:.80}")
        remote = nd.get("remote", False)
        if not isinstance(remote, bool) or (remote and attach):
            raise LaunchError(f"{where}: remote must be true or false (and only in the bus host's file), got {remote!r:.80}")
        replicas = nd.get("replicas", 1)
        if not isinstance(replicas, int) or isinstance(replicas, bool) or not 1 <= replicas <= MAX_REPLICAS:
            raise LaunchError(f"{where}: replicas must be a positive integer (at most {MAX_REPLICAS}), got {replicas!r:.80}")
        params = _substitute(copy.deepcopy(nd.get("params") or {}), subst)
        if not isinstance(params, dict):
            raise LaunchError(f"{where}: params must be a mapping")
        params.setdefault("station", station_params)
        nodes.append(NodeSpec(name=nname, target=str(target), replicas=replicas, params=params, restart=restart,
                              max_restarts=int(_number(nd.get("max_restarts", 10), f"{where}: max_restarts", integer=True)),
                              ready_timeout_s=_number(nd.get("ready_timeout_s", 120.0), f"{where}: ready_timeout_s"),
                              timeout_s=_number(nd["timeout_s"], f"{where}: timeout_s") if nd.get("timeout_s") else None,
                              window=int(_number(nd.get("window", 1), f"{where}: window", integer=True)),
                              env={str(k): str(v) for k, v in _mapping(nd.get("env"), f"{where}: env").items()},
                              remote=remote))
    bus = _mapping(doc.get("bus"), f"{path}: bus")
    for key in BUS_NUMBERS:
        if key in bus:
            bus[key] = _number(bus[key], f"{path}: bus.{key}", integer=key in ("queue_bytes", "liveness", "max_attempts"))
    logs = st.get("logs") or {}
    if not isinstance(logs, dict):
        raise LaunchError(f"{path}: station.logs must be {{max_mb, keep}}")
    return Station(path=path, name=name, run_dir=run, out=out_dir, store=store_dir, endpoints=endpoints, bus=bus,
                   nodes=nodes, capture_deadline_s=deadline, curve=curve, attach=attach,
                   log_max_bytes=int(_number(logs.get("max_mb", 10), f"{path}: station.logs.max_mb") * (1 << 20)),
                   log_keep=max(1, int(_number(logs.get("keep", 3), f"{path}: station.logs.keep", integer=True))),
                   threads_per_node=_threads_per_node(st.get("threads_per_node", 1), f"{path}: station.threads_per_node"))


def journal_spec(st: Station) -> dict | None:
    """The bus journal of a station: ``bus.journal: {dir, segment_mb, max_sealed, fsync}`` (default
    ``OUT/.bus-journal``, 64 MB segments), or ``bus.journal: false`` for a bus that forgets on a crash."""
    cfg = st.bus.get("journal", {})
    if cfg is False:
        return None
    if not isinstance(cfg, dict):
        raise LaunchError(f"{st.path}: bus.journal must be a mapping {{dir, segment_mb, max_sealed, fsync}} or false")
    folder = Path(str(cfg.get("dir") or st.out / ".bus-journal"))
    if not folder.is_absolute():
        folder = (Path.cwd() / folder).resolve()
    return {"dir": str(folder), "segment_bytes": int(_number(cfg.get("segment_mb", 64), f"{st.path}: bus.journal.segment_mb") * (1 << 20)),
            "max_sealed": int(_number(cfg.get("max_sealed", 4), f"{st.path}: bus.journal.max_sealed", integer=True)),
            "fsync": bool(cfg.get("fsync", True))}


#: the bus stanza's numbers (all positive)
BUS_NUMBERS = ("queue_bytes", "heartbeat_s", "liveness", "join_deadline_s", "max_attempts")
MAX_REPLICAS = 64


def _mapping(value, where: str) -> dict:
    """An optional mapping stanza of a launch file (absent -> {}); LaunchError naming it otherwise."""
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise LaunchError(f"{where} must be a mapping, got {type(value).__name__}")
    return dict(value)


def _number(value, where: str, integer: bool = False) -> float:
    """A positive finite number of a launch file (an integer where ``integer``); LaunchError naming it."""
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) and value > 0
    if ok and integer and value != int(value):
        ok = False
    if not ok:
        raise LaunchError(f"{where} must be a positive {'integer' if integer else 'number'}, got {value!r:.80}")
    return float(value)


def _threads_per_node(value, where: str) -> int:
    """``station.threads_per_node``: 0 (the libraries' own pools) or a positive integer."""
    return 0 if value == 0 and not isinstance(value, bool) else int(_number(value, f"{where} (or 0)", integer=True))


def _substitute(obj, subst, memo=None):
    """``${out}``, ``${store}``, ``${run}`` replaced in every string of ``obj``. A YAML alias makes
    one object appear many times; ``memo`` substitutes it once, so aliases cost no more than the file."""
    memo = {} if memo is None else memo
    if isinstance(obj, str):
        for k, v in subst.items():
            obj = obj.replace(k, v)
        return obj
    if id(obj) in memo:
        return memo[id(obj)]
    if isinstance(obj, list):
        out = memo[id(obj)] = []
        out.extend(_substitute(x, subst, memo) for x in obj)
        return out
    if isinstance(obj, dict):
        out = memo[id(obj)] = {}
        out.update((k, _substitute(v, subst, memo)) for k, v in obj.items())
        return out
    return obj
