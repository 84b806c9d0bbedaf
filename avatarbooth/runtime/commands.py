"""Station subcommands: launch capture status reprocess forget (the bus's own commands are in
:mod:`.bus_commands`). Every reporting command takes ``--json`` (one JSON object on
stdout); errors are one line on stderr and exit code 1.
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from avatarbooth.cli import capture_overrides, command_error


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
    """The station's commands: launch, capture, status, reprocess, forget."""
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
    p.add_argument("--hair", metavar="NAME|none", help="the bare head's hair style instead of the one the photo "
                   "suggests, or none (implies --no-helmet; an unknown name lists the styles)")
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
        return command_error(f"launch: {exc}")
    if not args.recordings:
        return run_station(station, quiet=args.quiet)

    folders = list_captures(args.recordings) * max(1, args.repeat)
    if not folders:
        return command_error(f"launch: {args.recordings}: no capture folders (folders holding capture.json); check the path")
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
        return command_error(f"capture: {exc}")
    try:
        overrides = capture_overrides(args)
    except ValueError as exc:
        return command_error(f"capture: {exc}")
    req = {"cmd": "capture", "subject": args.subject, "overrides": overrides, "notes": args.notes,
           "capture_id": args.capture_id}
    if args.recording:
        req["recording"] = str(Path(args.recording).resolve())
    try:
        rep = client.request("coordinator", req)
    except TimeoutError as exc:
        return command_error(f"capture: {exc}")
    if "error" in rep:
        return command_error(f"capture: {rep['error']}")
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
        return command_error(f"status: {exc}" + (" — or pass --store DIR to read a stopped station's catalogue"
                                          if isinstance(exc, RuntimeError) and not args.store else ""))
    if args.capture_id and not rows:
        return command_error(f"status: no capture {args.capture_id!r} in the catalogue")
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
# ---------------------------------------------------------------------------------------- record/replay
# ---------------------------------------------------------------------------------------- misc
def cmd_reprocess(args) -> int:
    try:
        client = _client(args)
        rep = client.request("coordinator", {"cmd": "reprocess", "capture_id": args.capture_id})
    except (RuntimeError, TimeoutError) as exc:
        return command_error(f"reprocess: {exc}")
    if "error" in rep:
        return command_error(f"reprocess: {rep['error']}")
    if args.wait:
        rows = client.wait_terminal([args.capture_id], args.wait, progress=f"reprocess {args.capture_id}")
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
            return command_error(f"forget: {exc} (or pass --store DIR [--out DIR] to edit a stopped station's store)")
        if "error" in rep:
            return command_error(f"forget: {rep['error']}")
    if not rep["captures"]:
        _out(args, rep, f"no captures of {args.subject!r} in the catalogue")
        return 0
    _out(args, rep, f"forgot {args.subject}: {len(rep['captures'])} capture(s), {len(rep['removed'])} file(s)/folder(s) removed")
    return 0


def main(argv=None) -> int:
    """``python -m avatarbooth.runtime.commands ...``: the station commands alone (no other part imported)."""
    import argparse

    parser = argparse.ArgumentParser(prog="avatarbooth", description="station runtime commands")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    register(sub)
    from .bus_commands import register as register_bus

    register_bus(sub)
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

