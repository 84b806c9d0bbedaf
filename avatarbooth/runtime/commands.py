"""Station subcommands: launch capture status nodes topics echo trace record replay messages
reprocess forget bench-transport bench-journal. Every reporting command takes ``--json`` (one JSON object on
stdout); errors are one line on stderr and exit code 1.
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path


def _err(msg: str, code: int = 1) -> int:
    sys.stderr.write(msg.rstrip() + "\n")
    return code


def _out(args, obj, text: str | None = None) -> None:
    if getattr(args, "json", False):
        print(json.dumps(obj, default=str))
    else:
        print(text if text is not None else json.dumps(obj, indent=2, default=str))


def _client(args):
    from .client import StationClient

    return StationClient.find(getattr(args, "run", None), getattr(args, "station", None))


def _station_args(p):
    p.add_argument("--run", metavar="DIR", help="run directory of the station (default: the running one)")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def register(subparsers) -> None:
    p = subparsers.add_parser("launch", help="start a station from a launch file (Ctrl-C stops it)")
    p.add_argument("file", help="launch file (or the name of a shipped one: station, replay)")
    p.add_argument("--recordings", metavar="DIR", help="submit one capture per recording folder under DIR, exit when all are terminal")
    p.add_argument("--out", metavar="DIR", help="avatar output folder (overrides station.out)")
    p.add_argument("--store", metavar="DIR", help="capture store + catalogue (overrides station.store)")
    p.add_argument("--run", metavar="DIR", help="run directory for sockets, logs and station.json")
    p.add_argument("--replace", action="append", default=[], metavar="NODE=IMPL",
                   help="swap a node's implementation (an impl word or module:Class)")
    p.add_argument("--timeout", type=float, default=None, help="with --recordings: give up after this many seconds")
    p.add_argument("--gender", choices=["female", "male"], help="with --recordings: override for every capture")
    p.add_argument("--repeat", type=int, default=1, metavar="N",
                   help="with --recordings: submit every folder N times (new capture ids; a backlog for throughput runs)")
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_launch)

    p = subparsers.add_parser("capture", help="ask the coordinator for a capture (or the replay of a recording)")
    p.add_argument("subject", nargs="?", default="", help="subject name (taken from the recording when omitted)")
    p.add_argument("--recording", metavar="DIR", help="replay this capture folder instead of the devices")
    p.add_argument("--capture-id", default="")
    p.add_argument("--gender", choices=["female", "male"])
    p.add_argument("--body-preset", metavar="NAME")
    p.add_argument("--generic-face", action="store_true", help="use the generic face (subject's face cannot be captured)")
    p.add_argument("--no-helmet", action="store_true", help="export the avatar without the helmet")
    p.add_argument("--notes", default="")
    p.add_argument("--wait", type=float, default=0.0, metavar="S", help="wait up to S seconds for a terminal state")
    _station_args(p)
    p.set_defaults(func=cmd_capture)

    p = subparsers.add_parser("status", help="captures and their state (from the running station or the store)")
    p.add_argument("capture_id", nargs="?")
    p.add_argument("--subject")
    p.add_argument("--store", metavar="DIR", help="read this store's catalogue instead of asking a station")
    p.add_argument("--limit", type=int, default=50)
    _station_args(p)
    p.set_defaults(func=cmd_status)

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

    p = subparsers.add_parser("reprocess", help="process a stored capture again (a new run of the same capture id)")
    p.add_argument("capture_id")
    p.add_argument("--wait", type=float, default=0.0, metavar="S")
    _station_args(p)
    p.set_defaults(func=cmd_reprocess)

    p = subparsers.add_parser("forget", help="remove a visitor's captures, avatars and catalogue rows")
    p.add_argument("subject")
    p.add_argument("--store", metavar="DIR", help="when no station runs: the store to edit")
    p.add_argument("--out", metavar="DIR", help="when no station runs: the avatar folder")
    _station_args(p)
    p.set_defaults(func=cmd_forget)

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


# ---------------------------------------------------------------------------------------- launch
def _replace_map(items) -> dict:
    out = {}
    for it in items:
        name, sep, impl = it.partition("=")
        if not sep or not name or not impl:
            raise ValueError(f"--replace {it!r}: use NODE=IMPL (an impl word like player, or module:Class)")
        out[name] = impl
    return out


def cmd_launch(args) -> int:
    from avatarbooth.launch.launchfile import LaunchError, load_launch
    from avatarbooth.launch.launcher import run_station
    from avatarbooth.recording import list_captures

    try:
        station = load_launch(args.file, out=args.out, store=args.store, run_dir=args.run, replace=_replace_map(args.replace))
    except (LaunchError, ValueError) as exc:
        return _err(f"launch: {exc}")
    if not args.recordings:
        return run_station(station, quiet=args.quiet)

    folders = list_captures(args.recordings) * max(1, args.repeat)
    if not folders:
        return _err(f"launch: {args.recordings}: no capture folders (folders holding capture.json); check the path")
    timeout = args.timeout or max(60.0, station.capture_deadline_s + 2.0 * len(folders))
    result: dict = {}

    def drive(launcher):
        from .client import StationClient

        if "ids" not in result:
            client = StationClient(station.endpoints, curve=station.curve)
            ids = []
            for f in folders:
                req = {"cmd": "capture", "recording": str(f)}
                if args.gender:
                    req["overrides"] = {"gender": args.gender}
                rep = client.request("coordinator", req, timeout_s=30)
                if "error" in rep:
                    result["error"] = f"{f}: {rep['error']}"
                    return 1
                ids.append(rep["capture_id"])
            result.update(ids=ids, client=client, t0=time.time())
            return None
        rows = result["client"].request("coordinator", {"cmd": "status", "ids": result["ids"]}, timeout_s=30).get("captures", [])
        done = [r for r in rows if r["state"] in ("exported", "failed")]
        result["rows"] = rows
        if len(done) == len(result["ids"]):
            return 0
        if time.time() - result["t0"] > timeout:
            result["error"] = f"{len(result['ids']) - len(done)} capture(s) not terminal after {timeout:.0f} s"
            return 1
        time.sleep(0.2)
        return None

    code = run_station(station, until=drive, quiet=args.quiet or args.json)
    rows = result.get("rows", [])
    wall = time.time() - result["t0"] if "t0" in result else None
    summary = {"captures": len(folders), "wall_s": round(wall, 2) if wall else None,
               "captures_per_min": round(60.0 * len(rows) / wall, 1) if wall else None, "exported": sum(r["state"] == "exported" for r in rows),
               "failed": sum(r["state"] == "failed" for r in rows),
               "results": [{"capture_id": r["capture_id"], "subject": r["subject"], "state": r["state"], "stage": r["stage"],
                            "reason": r["reason"], "files": (r.get("avatar") or {}).get("files", {}),
                            "warnings": r["warnings"]} for r in rows],
               "out": str(station.out), "store": str(station.store)}
    if "error" in result:
        summary["error"] = result["error"]
    text = "\n".join(f"{r['capture_id']:<32} {r['state']:<9} {r['stage'] + ': ' + r['reason'] if r['reason'] else ''}"
                     for r in summary["results"])
    text += f"\n{summary['exported']} exported, {summary['failed']} failed of {summary['captures']}; avatars in {station.out}"
    if "error" in result:
        text += f"\nerror: {result['error']}"
    _out(args, summary, text)
    return code


# ---------------------------------------------------------------------------------------- capture/status
def cmd_capture(args) -> int:
    try:
        client = _client(args)
    except RuntimeError as exc:
        return _err(f"capture: {exc}")
    overrides = {}
    if args.gender:
        overrides["gender"] = args.gender
    if args.body_preset:
        overrides["body_preset"] = args.body_preset
    if args.generic_face:
        overrides["generic_face"] = True
    if args.no_helmet:
        overrides["helmet"] = False
    req = {"cmd": "capture", "subject": args.subject, "overrides": overrides, "notes": args.notes,
           "capture_id": args.capture_id}
    if args.recording:
        req["recording"] = str(Path(args.recording).resolve())
    try:
        rep = client.request("coordinator", req)
    except TimeoutError as exc:
        return _err(f"capture: {exc}")
    if "error" in rep:
        return _err(f"capture: {rep['error']}")
    if args.wait:
        rows = client.wait_terminal([rep["capture_id"]], args.wait)
        if rows:
            rep = rows[0]
    _out(args, rep, f"{rep['capture_id']}: {rep['state']}" + (f" at {rep.get('stage')}: {rep.get('reason')}" if rep.get("reason") else ""))
    return 0 if rep.get("state") != "failed" else 1


def _catalogue_rows(args):
    if getattr(args, "store", None):
        from avatarbooth.store import CaptureStore

        store = CaptureStore(args.store)
        try:
            if getattr(args, "capture_id", None):
                row = store.catalogue.get(args.capture_id)
                return [row] if row else []
            return store.catalogue.captures(subject=getattr(args, "subject", None), limit=getattr(args, "limit", 50))
        finally:
            store.close()
    client = _client(args)
    req = {"cmd": "status", "limit": getattr(args, "limit", 50)}
    if getattr(args, "capture_id", None):
        req["capture_id"] = args.capture_id
    if getattr(args, "subject", None):
        req["subject"] = args.subject
    rep = client.request("coordinator", req)
    if "error" in rep:
        raise LookupError(rep["error"])
    return rep["captures"]


def cmd_status(args) -> int:
    try:
        rows = _catalogue_rows(args)
    except (RuntimeError, LookupError, TimeoutError) as exc:
        return _err(f"status: {exc}" + (" — or pass --store DIR to read a stopped station's catalogue"
                                          if isinstance(exc, RuntimeError) and not args.store else ""))
    if args.capture_id and not rows:
        return _err(f"status: no capture {args.capture_id!r} in the catalogue")
    lines = []
    for r in rows:
        qa_bad = [q.get("advice") or q.get("check") for q in r.get("qa", []) if isinstance(q, dict) and not q.get("ok", True)]
        lines.append(f"{r['capture_id']:<32} {r['subject']:<16} {r['state']:<10} "
                     + (f"{r['stage']}: {r['reason']}" if r["reason"] else "")
                     + (f"  advice: {'; '.join(map(str, qa_bad))}" if qa_bad else "")
                     + (f"  warnings: {'; '.join(r['warnings'])}" if r.get("warnings") else ""))
    _out(args, {"captures": rows}, "\n".join(lines) or "no captures")
    return 0


# ---------------------------------------------------------------------------------------- introspection
def cmd_nodes(args) -> int:
    try:
        client = _client(args)
    except RuntimeError as exc:
        return _err(f"nodes: {exc}")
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
        return _err(f"topics: {exc}")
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
        return _err(f"echo: {exc}")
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
    for stage, replica, started, ms in entries:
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
        return _err(f"trace: {exc}" + (" — or pass --store DIR to read a stopped station's catalogue"
                                          if isinstance(exc, RuntimeError) and not args.store else ""))
    if not rows:
        return _err(f"trace: no capture {args.capture_id!r} in the catalogue")
    rep = trace_report(rows[0])
    lines = [f"{s['stage']:<20}[{s['replica']}] start {s['start_ms']:>9.1f} ms  took {s['ms']:>8.1f} ms  waited {s['wait_ms']:>7.1f} ms"
             for s in rep["stages"]]
    lines.append(f"total {rep['total_ms']} ms ({rep['state']})")
    _out(args, rep, "\n".join(lines))
    return 0


# ---------------------------------------------------------------------------------------- record/replay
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
        return _err(f"record: {exc}")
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
        return _err(f"replay: {path}: no such recording")
    try:
        records = list(read_recording(path))
    except RecordingError as exc:
        return _err(f"replay: {exc}")
    replaced = set(args.replace or [])
    if replaced:
        chosen = [r for r in records if r[1].get("producer") in replaced]
    else:   # without --replace: re-inject what the devices produced, so the whole processing graph runs again
        chosen = [r for r in records if r[1].get("schema") in ("StereoPair", "DepthFrame")]
    if not chosen:
        return _err(f"replay: {path}: no recorded messages from {', '.join(sorted(replaced)) or 'the device nodes'}")
    captures = sorted({r[1].get("capture_id", "") for r in chosen})

    if not args.launch:
        try:
            client = _client(args)
        except RuntimeError as exc:
            return _err(f"replay: {exc}")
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
        return _err(f"replay: {exc}")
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


# ---------------------------------------------------------------------------------------- misc
def cmd_messages(args) -> int:
    from avatarbooth.messages import SCHEMAS, describe_schema

    schemas = [describe_schema(c) for c in SCHEMAS]
    text = "\n".join(f"{s['schema']} v{s['version']}: " + ", ".join(f"{k}: {v}" for k, v in s["fields"].items()) for s in schemas)
    _out(args, {"schemas": schemas, "encoding": "msgpack envelope + body, arrays/blobs as extra frames"}, text)
    return 0


def cmd_reprocess(args) -> int:
    try:
        client = _client(args)
        rep = client.request("coordinator", {"cmd": "reprocess", "capture_id": args.capture_id})
    except (RuntimeError, TimeoutError) as exc:
        return _err(f"reprocess: {exc}")
    if "error" in rep:
        return _err(f"reprocess: {rep['error']}")
    if args.wait:
        rows = client.wait_terminal([args.capture_id], args.wait)
        rep = rows[0] if rows else rep
    _out(args, rep, f"{args.capture_id}: {rep['state']}")
    return 0


def cmd_forget(args) -> int:
    if args.store:
        from avatarbooth.store import CaptureStore

        store = CaptureStore(args.store)
        try:
            rep = store.forget(args.subject, args.out)
        finally:
            store.close()
    else:
        try:
            rep = _client(args).request("coordinator", {"cmd": "forget", "subject": args.subject})
        except (RuntimeError, TimeoutError) as exc:
            return _err(f"forget: {exc} (or pass --store DIR [--out DIR] to edit a stopped station's store)")
        if "error" in rep:
            return _err(f"forget: {rep['error']}")
    if not rep["captures"]:
        _out(args, rep, f"no captures of {args.subject!r} in the catalogue")
        return 0
    _out(args, rep, f"forgot {args.subject}: {len(rep['captures'])} capture(s), {len(rep['removed'])} file(s)/folder(s) removed")
    return 0


def cmd_keys(args) -> int:
    from .protocol import make_client_keys, make_keys

    folder = Path(args.folder)
    if args.client_of:
        if (folder / "client.key_secret").exists():
            return _err(f"keys: {folder} already holds a client key; remove it or choose another folder")
        try:
            rep = make_client_keys(folder, args.client_of)
        except (OSError, ValueError) as exc:
            return _err(f"keys: {exc}")
        _out(args, rep, f"client keys in {folder}: copy {rep['client']} into the bus host's allowed/ folder "
                        f"(under a name of its own, e.g. {folder.name}.key), then launch this host with station.attach")
        return 0
    if (folder / "server.key_secret").exists():
        return _err(f"keys: {folder} already holds keys; remove it or choose another folder")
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
        return _err(f"bench journal: --dir {args.dir}: no such folder")
    rep = bench_journal(args.dir, captures=args.captures, photo_mb=args.photo_mb, small=args.small, large=args.large)
    if args.json:
        print(json.dumps(rep))
    else:
        print_report(rep)
    return 0


def main(argv=None) -> int:
    """``python -m avatarbooth.runtime.commands ...``: the station commands alone (no other part imported)."""
    import argparse

    parser = argparse.ArgumentParser(prog="avatarbooth", description="station runtime commands")
    register(parser.add_subparsers(dest="command", metavar="COMMAND"))
    args = parser.parse_args(argv)
    if getattr(args, "func", None) is None:
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())

