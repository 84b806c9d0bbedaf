"""Bus subcommands (``avatarbooth bus …``): nodes topics echo trace record replay messages keys,
and the transport and journal benchmarks (``avatarbooth bench transport|journal``). Every reporting
command takes ``--json`` (one JSON object on stdout); errors are one line on stderr and exit code 1.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

from avatarbooth.cli import command_error

from .commands import _catalogue_rows, _client, _out, _station_args


def register(subparsers) -> None:
    """The bus commands: a running station from inside (nodes, topics, echo, trace, record, replay,
    messages), its CURVE keys and the transport and journal benchmarks."""
    p = subparsers.add_parser("nodes", help="every process of the running station: name, pid, state, health")
    _station_args(p)
    p.set_defaults(func=cmd_nodes)
    p = subparsers.add_parser("topics", help="message schemas flowing, with counts, bytes, rates, consumers and queues")
    _station_args(p)
    p.set_defaults(func=cmd_topics)
    p = subparsers.add_parser("echo", help="print messages of a topic as they pass (telemetry tap)")
    p.add_argument("topic", nargs="?", default="", help="schema name (all when omitted)")
    p.add_argument("--count", type=int, default=0, help="stop after N messages")
    p.add_argument("--timeout", type=float, default=0.0, help="stop after S seconds")
    _station_args(p)
    p.set_defaults(func=cmd_echo)
    p = subparsers.add_parser("trace", help="one capture's per-stage latency")
    p.add_argument("capture_id")
    p.add_argument("--store", metavar="DIR")
    _station_args(p)
    p.set_defaults(func=cmd_trace)
    p = subparsers.add_parser("record", help="record every message of the running station to MCAP (frames included)")
    p.add_argument("-o", "--output", default="messages.mcap")
    p.add_argument("--duration", type=float, default=0.0, help="seconds (0 = until Ctrl-C)")
    p.add_argument("--count", type=int, default=0)
    p.add_argument("--topics", nargs="*", default=[])
    _station_args(p)
    p.set_defaults(func=cmd_record)
    p = subparsers.add_parser("replay", help="feed a messages.mcap recording to a station, optionally replacing nodes")
    p.add_argument("recording", help="an MCAP file written by `avatarbooth bus record` (or the recorder node)")
    p.add_argument("--launch", metavar="FILE", help="start this launch file without the replaced nodes, replay, wait, stop")
    p.add_argument("--replace", nargs="*", default=[], metavar="NODE",
                   help="nodes whose recorded outputs are replayed instead of running them (default: replay CaptureRequest-level inputs)")
    p.add_argument("--rate", type=float, default=0.0, help="speed factor for the recorded timing (0 = as fast as possible)")
    p.add_argument("--out", metavar="DIR")
    p.add_argument("--store", metavar="DIR")
    p.add_argument("--timeout", type=float, default=120.0)
    _station_args(p)
    p.set_defaults(func=cmd_replay)
    p = subparsers.add_parser("messages", help="the message schemas and their versions")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_messages)
    p = subparsers.add_parser("keys", help="create CURVE keys for a station spanning hosts (station.curve.keys)")
    p.add_argument("folder")
    p.add_argument("--client-of", metavar="SERVER_KEY", help="make a processing host's folder: its own client key "
                   "pair and a copy of the bus host's public server.key (docs/MULTIHOST.md)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_keys)
    p = subparsers.add_parser("bench-transport", help="per-hop latency of large payloads and messages/s of one hop")
    p.add_argument("--size-mb", type=float, default=8.0)
    p.add_argument("--count", type=int, default=30, help="large messages timed")
    p.add_argument("--small", type=int, default=3000, help="small messages for the rate figure")
    p.add_argument("--journal", metavar="DIR", help="give the bus a journal in DIR (each PUT waits for its fsync)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_bench)
    p = subparsers.add_parser("bench-journal", help="the bus journal: fsync cost per PUT and replay time of captures in flight")
    p.add_argument("--dir", metavar="DIR", help="where to journal (put it on the station's output disk; default: the temp dir)")
    p.add_argument("--captures", type=int, default=50, help="captures in flight at the crash (default 50)")
    p.add_argument("--photo-mb", type=float, default=2.0, help="size of each DSLR JPEG (default 2 MB)")
    p.add_argument("--small", type=int, default=300, help="small PUTs timed")
    p.add_argument("--large", type=int, default=20, help="photo-sized PUTs timed")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_bench_journal)


def cmd_nodes(args) -> int:
    try:
        client = _client(args)
    except RuntimeError as exc:
        return command_error(f"nodes: {exc}")
    procs = client.processes()
    try:
        workers = client.request("ctl", {"cmd": "workers"}, timeout_s=3).get("workers", [])
    except TimeoutError:
        workers = []
    local_pids = {p.get("pid") for p in procs}
    local = [w for w in workers if w["pid"] in local_pids]
    by_pid = {w["pid"]: w for w in local}
    remote = [{"name": w["node"], "replica": w["replica"], "pid": w["pid"], "state": f"remote {w['address']}",
               "restarts": 0, **{k: w[k] for k in ("in_flight", "last_seen_s", "processed", "failed") if k in w}}
              for w in workers if w not in local]   # replicas another host's launcher runs (station.attach)
    nodes = []
    for p in procs:
        w = by_pid.get(p.get("pid"), {})
        health = {k: w[k] for k in ("in_flight", "last_seen_s", "processed", "failed", "busy_s") if k in w}
        state = p["state"]
        if state == "ready" and w.get("state") == "busy":
            state = "busy"
        if p["name"] != "bus" and state in ("ready", "busy") and not w:
            state = "unregistered"
        nodes.append({"name": p["name"], "replica": p["replica"], "pid": p["pid"], "state": state,
                      "restarts": p.get("restarts", 0), "impl": p.get("node", ""), **health})
    nodes += remote
    text = "\n".join(f"{n['name']:<20} [{n['replica']}] pid {n['pid']!s:<8} {n['state']:<12} restarts {n['restarts']}"
                     + (f"  processed {n['processed']} failed {n['failed']}" if "processed" in n else "") for n in nodes)
    _out(args, {"nodes": nodes, "station": client.state.get("station"), "run_dir": str(client.run_dir)}, text)
    return 0


def cmd_topics(args) -> int:
    try:
        stats = _client(args).request("ctl", {"cmd": "stats"}, timeout_s=3)
    except (RuntimeError, TimeoutError) as exc:
        return command_error(f"topics: {exc}")
    lines = [f"{t:<16} {s['count']:>7} msgs {s['bytes'] / 1e6:>9.1f} MB {s['rate_hz']:>7.2f} Hz  -> {', '.join(s['consumers']) or '(telemetry only)'}"
             for t, s in sorted(stats["topics"].items())]
    lines.append(f"bus holds {stats['bytes'] / 1e6:.1f} MB of {stats['queue_bytes'] / 1e6:.0f} MB (peak {stats['peak_bytes'] / 1e6:.1f}); "
                 f"{stats['busy_replies']} backpressure replies, {stats['nacks']} refused messages")
    for g, s in sorted(stats["groups"].items()):
        lines.append(f"  {g:<18} queued {s['queued']:>4} in flight {s['in_flight']:>3} joins {s['pending_joins']:>3} "
                     f"replicas {s['replicas']} done {s['done']} redelivered {s['redelivered']}")
    _out(args, stats, "\n".join(lines))
    return 0


def cmd_echo(args) -> int:
    from avatarbooth.messages import MessageError, decode

    try:
        client = _client(args)
    except RuntimeError as exc:
        return command_error(f"echo: {exc}")
    sock = client.subscribe([args.topic] if args.topic else [])
    t_end = time.time() + args.timeout if args.timeout else None
    n = 0
    try:
        while (not args.count or n < args.count) and (t_end is None or time.time() < t_end):
            if not sock.poll(100):
                continue
            frames = sock.recv_multipart()
            if args.topic and frames[0].decode() != args.topic:
                continue
            try:
                env, msg = decode(frames[1:])
            except MessageError as exc:
                print(json.dumps({"error": str(exc)}), flush=True)
                continue
            rec = {"topic": env.schema, "capture_id": env.capture_id, "producer": env.producer,
                   "created_at": env.created_at, "message": msg.to_builtins()}
            print(json.dumps(rec, default=str) if args.json else
                  f"{env.schema} {env.capture_id} from {env.producer}: {json.dumps(rec['message'], default=str)[:400]}", flush=True)
            n += 1
    except KeyboardInterrupt:
        pass
    finally:
        sock.close(0)
    return 0


def trace_report(row: dict) -> dict:
    """Per-stage latency of one capture from its catalogue row (trace of the AvatarReady envelope)."""
    entries = row.get("trace") or []
    if not entries:
        return {"capture_id": row["capture_id"], "state": row["state"], "stages": [], "total_ms": None}
    t0 = entries[0][2]
    stages = []
    prev_end = t0
    for stage, replica, started, ms, *_bus_times in entries:
        if stage == "done":
            continue
        stages.append({"stage": stage, "replica": replica, "start_ms": round((started - t0) * 1e3, 2), "ms": round(ms, 2),
                       "wait_ms": round(max(0.0, started - prev_end) * 1e3, 2)})
        prev_end = max(prev_end, started + ms / 1e3)
    done = [e for e in entries if e[0] == "done"]
    total = (done[-1][2] - t0) * 1e3 if done else None
    return {"capture_id": row["capture_id"], "state": row["state"], "stages": stages,
            "total_ms": round(total, 2) if total is not None else None}


def cmd_trace(args) -> int:
    try:
        rows = _catalogue_rows(args)
    except (RuntimeError, LookupError, TimeoutError) as exc:
        return command_error(f"trace: {exc}" + (" — or pass --store DIR to read a stopped station's catalogue"
                                          if isinstance(exc, RuntimeError) and not args.store else ""))
    if not rows:
        return command_error(f"trace: no capture {args.capture_id!r} in the catalogue")
    rep = trace_report(rows[0])
    lines = [f"{s['stage']:<20}[{s['replica']}] start {s['start_ms']:>9.1f} ms  took {s['ms']:>8.1f} ms  waited {s['wait_ms']:>7.1f} ms"
             for s in rep["stages"]]
    lines.append(f"total {rep['total_ms']} ms ({rep['state']})")
    _out(args, rep, "\n".join(lines))
    return 0


def _stored_counts(client) -> dict | None:
    """{schema: messages the bus has stored so far} (None when the bus does not answer)."""
    try:
        return {t: s["count"] for t, s in client.request("ctl", {"cmd": "stats"}, timeout_s=3)["topics"].items()}
    except (TimeoutError, KeyError):
        return None


def cmd_record(args) -> int:
    """Tap the telemetry PUB into MCAP. The tap is lossy by design (a PUB drops what a slow
    subscriber cannot take), so the report compares what was written with what the bus stored in
    the meantime: ``unrecorded`` > 0 means messages were missed (a few at the edges of the window
    may be counted); the ``recorder`` node in a launch file records losslessly."""
    import collections

    from .mcaprec import McapRecorder

    try:
        client = _client(args)
    except RuntimeError as exc:
        return command_error(f"record: {exc}")
    sock = client.subscribe(args.topics, hwm=100_000)
    rec = McapRecorder(args.output)
    t_end = time.time() + args.duration if args.duration else None
    skip = {"Log", "Heartbeat"}
    written = collections.Counter()
    before = _stored_counts(client)
    try:
        while (not args.count or rec.count < args.count) and (t_end is None or time.time() < t_end):
            if sock.poll(100):
                frames = sock.recv_multipart(copy=False)
                topic = frames[0].bytes.decode(errors="replace")
                if topic in skip and not args.topics:
                    continue
                rec.write(frames[1:])
                written[topic] += 1
    except KeyboardInterrupt:
        pass
    finally:
        after = _stored_counts(client)
        sock.close(0)
        path = rec.close()
    report = {"path": str(path), "messages": rec.count, "bytes": rec.bytes}
    text = f"wrote {rec.count} messages ({rec.bytes / 1e6:.1f} MB) to {path}"
    if before is not None and after is not None:
        wanted = [t for t in after if not args.topics or any(t.startswith(x) for x in args.topics)]
        missed = sum(max(0, after[t] - before.get(t, 0) - written[t]) for t in wanted)
        report["unrecorded"] = missed
        if missed:
            text += (f"; {missed} message(s) the bus stored meanwhile were not received (the tap is lossy; "
                     f"add the recorder node to the launch file for a lossless recording)")
    _out(args, report, text)
    return 0


def as_new_run(frames, runs: dict, token: str) -> list:
    """A recorded message as part of a new run of its capture: its envelope gets the run id
    ``<recorded run>.replay-<token>`` (one per recorded run, so a join still meets its parts) and a
    fresh msg_id. Without this the bus of the station that recorded it would drop the replay as a
    duplicate of work it already did (idempotency per run and stage)."""
    import uuid

    import msgspec

    from avatarbooth.messages import decode_envelope

    env = decode_envelope(frames[0])
    old = env.run_id or env.capture_id
    if old:   # (a message of no capture, e.g. a CaptureRequest, keeps its empty run)
        env.run_id = runs.setdefault(old, f"{old}.replay-{token}")
    env.msg_id = uuid.uuid4().hex
    return [msgspec.msgpack.encode(env), *frames[1:]]


def inject(endpoints: dict, frames_iter, rate: float = 0.0, curve: dict | None = None) -> int:
    """PUT recorded messages into a station's bus (as a producer without a work item), each as part
    of a new run of its capture (``as_new_run``); returns the count."""
    import itertools
    import uuid

    import zmq

    from avatarbooth.messages import MessageError

    from . import protocol as P

    ctx = zmq.Context.instance()
    sock = ctx.socket(zmq.DEALER)
    sock.setsockopt(zmq.LINGER, 0)
    P.curve_client(sock, curve)
    sock.connect(endpoints["work"])
    n, seq = 0, itertools.count(1)
    t_first = t_wall = None
    runs, token = {}, uuid.uuid4().hex[:8]
    try:
        for log_t, env, frames in frames_iter:
            frames = as_new_run(frames, runs, token)
            if rate and t_first is not None:
                wait = (log_t - t_first) / rate - (time.time() - t_wall)
                if wait > 0:
                    time.sleep(wait)
            t_first, t_wall = (log_t, time.time()) if t_first is None else (t_first, t_wall)
            s = f"x:{next(seq)}".encode()
            delay = 0.02
            while True:
                sock.send_multipart([P.PUT, s, b"", *frames])
                if not sock.poll(10_000):
                    raise TimeoutError("the bus did not answer within 10 s")
                rep = sock.recv_multipart()
                if rep[0] == P.ACK:
                    break
                if rep[0] == P.NACK:
                    raise MessageError(rep[-1].decode(errors="replace"))
                time.sleep(delay)
                delay = min(2 * delay, 0.5)
            n += 1
    finally:
        sock.close(0)
    return n


def cmd_replay(args) -> int:
    from avatarbooth.recording import RecordingError

    from .mcaprec import read_recording

    path = Path(args.recording)
    if not path.is_file():
        return command_error(f"replay: {path}: no such recording")
    try:
        records = list(read_recording(path))
    except RecordingError as exc:
        return command_error(f"replay: {exc}")
    replaced = set(args.replace or [])
    if replaced:
        chosen = [r for r in records if r[1].get("producer") in replaced]
    else:   # without --replace: re-inject what the devices produced, so the whole processing graph runs again
        chosen = [r for r in records if r[1].get("schema") in ("StereoPair", "DepthFrame")]
    if not chosen:
        return command_error(f"replay: {path}: no recorded messages from {', '.join(sorted(replaced)) or 'the device nodes'}")
    captures = sorted({r[1].get("capture_id", "") for r in chosen})

    if not args.launch:
        try:
            client = _client(args)
        except RuntimeError as exc:
            return command_error(f"replay: {exc}")
        n = inject(client.endpoints, iter(chosen), args.rate, client.curve)
        _out(args, {"injected": n, "captures": captures},
             f"replayed {n} messages of {len(captures)} capture(s) as new runs: the stages process them again and "
             f"the exporter writes their avatars; the catalogue does not track replays (`avatarbooth reprocess ID` does)")
        return 0

    from avatarbooth.launch.launchfile import LaunchError, load_launch
    from avatarbooth.launch.launcher import run_station

    try:
        station = load_launch(args.launch, out=args.out, store=args.store, run_dir=args.run, drop=list(replaced))
    except LaunchError as exc:
        return command_error(f"replay: {exc}")
    result = {}

    def drive(launcher):
        if "n" not in result:
            result["n"] = inject(station.endpoints, iter(chosen), args.rate, station.curve)
            result["t0"] = time.time()
            return None
        if time.time() - result["t0"] > 1.0:
            from .client import StationClient

            stats = StationClient(station.endpoints, curve=station.curve).request("ctl", {"cmd": "stats"})
            busy = sum(g["queued"] + g["in_flight"] + g["pending_joins"] for g in stats["groups"].values())
            result["stats"] = stats
            if busy == 0 or time.time() - result["t0"] > args.timeout:
                return 0 if busy == 0 else 1
        time.sleep(0.2)
        return None

    code = run_station(station, until=drive, quiet=True)
    topics = {t: s["count"] for t, s in (result.get("stats") or {}).get("topics", {}).items()}
    _out(args, {"injected": result.get("n", 0), "captures": captures, "topics": topics},
         f"replayed {result.get('n', 0)} messages of {len(captures)} capture(s); station produced {topics}")
    return code


def cmd_messages(args) -> int:
    from avatarbooth.messages import SCHEMAS, describe_schema

    schemas = [describe_schema(c) for c in SCHEMAS]
    text = "\n".join(f"{s['schema']} v{s['version']}: " + ", ".join(f"{k}: {v}" for k, v in s["fields"].items()) for s in schemas)
    _out(args, {"schemas": schemas, "encoding": "msgpack envelope + body, arrays/blobs as extra frames"}, text)
    return 0


def cmd_keys(args) -> int:
    from .protocol import make_client_keys, make_keys

    folder = Path(args.folder)
    if args.client_of:
        if (folder / "client.key_secret").exists():
            return command_error(f"keys: {folder} already holds a client key; remove it or choose another folder")
        try:
            rep = make_client_keys(folder, args.client_of)
        except (OSError, ValueError) as exc:
            return command_error(f"keys: {exc}")
        _out(args, rep, f"client keys in {folder}: copy {rep['client']} into the bus host's allowed/ folder "
                        f"(under a name of its own, e.g. {folder.name}.key), then launch this host with station.attach")
        return 0
    if (folder / "server.key_secret").exists():
        return command_error(f"keys: {folder} already holds keys; remove it or choose another folder")
    rep = make_keys(folder)
    _out(args, rep, f"keys in {folder}: copy it to every host of the station (nodes need client.key_secret, "
                    f"the bus host server.key_secret); add more clients' public keys to {rep['allowed']}")
    return 0


def cmd_bench(args) -> int:
    from .bench import bench_transport

    rep = bench_transport(size_mb=args.size_mb, count=args.count, small=args.small, journal=args.journal)
    lines = [f"{rep['size_mb']:.1f} MB payload, {rep['hops']} hops (producer -> bus -> node -> bus -> sink), ipc://:",
             f"  per hop p50 {rep['hop_ms_p50']:.2f} ms, p95 {rep['hop_ms_p95']:.2f} ms "
             f"(end to end p50 {rep['e2e_ms_p50']:.2f} ms)",
             f"  raw zmq ipc one way: {rep['raw_zmq_ms_p50']:.2f} ms",
             f"  small messages through one acked hop: {rep['small_msgs_per_s']:.0f} msgs/s"]
    _out(args, rep, "\n".join(lines))
    return 0


def cmd_bench_journal(args) -> int:
    from .bench_journal import bench_journal, print_report

    if args.dir and not Path(args.dir).is_dir():
        return command_error(f"bench journal: --dir {args.dir}: no such folder")
    rep = bench_journal(args.dir, captures=args.captures, photo_mb=args.photo_mb, small=args.small, large=args.large)
    if args.json:
        print(json.dumps(rep))
    else:
        print_report(rep)
    return 0

