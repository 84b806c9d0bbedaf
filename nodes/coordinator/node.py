"""coordinator: CaptureRequest -> Trigger, and every capture to exactly one terminal state (paper §7).

It takes CaptureRequests from the command line / console over a REQ/REP control endpoint, keeps
the SQLite catalogue (``avatarbooth.store``), sends one Trigger to dslr_trigger and depth_grabber
together, follows each capture through its stages (StereoPair + DepthFrame = captured,
FaceLandmarks = processing, AvatarReady = exported, StageError = failed with the stage and the
reason), collects the QA advice, warns when the devices' serials differ from the calibration's,
and fails a capture that is not terminal by its deadline. Restarted after a crash, it takes up
the captures still in the bus (running, or replayed from its journal) from the catalogue (``resume_or_fail_unfinished``). Admission control (``max_in_flight``
captures between Trigger and a terminal state) keeps the station's memory bounded whatever the
backlog.

Launch parameters: ``store`` (capture store root), ``out`` (avatar folder), ``calibration``
(station calibration.json, for the serial check; optional), ``capture_deadline_s`` (120),
``max_in_flight`` (8), ``min_free_mb`` (200: below this much free space in the output or
store folder, or when one is read-only, CaptureRequests are refused naming the folder and queued
captures wait), ``max_skew_ms`` (20: the DSLRs' trigger skew above which the capture's QA
advises a retake).

Control requests (JSON): ``{"cmd": "capture", "subject", "recording"?, "capture_id"?,
"overrides"?, "notes"?}``, ``{"cmd": "status", "capture_id"? | "subject"? | "ids"?}``,
``{"cmd": "trace", "capture_id"}``, ``{"cmd": "reprocess", "capture_id"}``,
``{"cmd": "forget", "subject"}``, ``{"cmd": "ping"}``.
"""
from __future__ import annotations

import collections
import json
import time
from pathlib import Path

from avatarbooth.messages import (CaptureStatus, MessageError, TraceEntry, Trigger, TERMINAL_STATES,
                                  validate_overrides)
from avatarbooth.runtime import Node

#: the stage a capture waits for in each state (named in a deadline failure)
NEXT_STAGE = {"requested": "dslr_trigger/depth_grabber", "captured": "landmark_detector", "processing": "exporter"}


def trigger_skew_check(skew_ms: dict, limit_ms: float) -> dict:
    """The QA advice entry of one capture's trigger skew (paper §3: both DSLRs fire together).

    ``skew_ms`` is ``StereoPair.trigger_skew_ms`` (``c1_c2``: c2's release after c1's, and each
    device after the trigger); only the c1-c2 skew is judged, against ``limit_ms``.
    """
    value = float(skew_ms.get("c1_c2", 0.0))
    ok = abs(value) <= limit_ms
    return {"check": "trigger_skew_ms", "ok": ok, "value": dict(skew_ms), "limit": limit_ms,
            "advice": "" if ok else (f"the cameras fired {abs(value):.0f} ms apart; a subject who moved will not "
                                     "triangulate well — ask them to hold still and capture again; if it recurs, "
                                     "put each camera on its own USB port")}


def new_run_id(capture_id: str, run: int) -> str:
    """A run id unique for ever (a forgotten capture's id may be given again; its runs must not collide)."""
    import uuid

    return f"{capture_id}.{run}.{uuid.uuid4().hex[:8]}"


class Coordinator(Node):
    """Takes capture requests, triggers the devices, keeps the catalogue, ends every capture once."""

    name = "coordinator"
    inputs = ["CaptureRequest", "StereoPair", "DepthFrame", "FaceLandmarks", "FaceShape", "BodyShape", "AvatarReady",
              "StageError"]
    outputs = ["Trigger", "CaptureStatus", "StereoPair", "DepthFrame"]
    join = False   # every input on its own, not joined

    def setup(self):
        from avatarbooth.store import CaptureStore

        station = self.params.get("station") or {}
        self.store = CaptureStore(self.params.get("store") or station.get("store") or "captures")
        self.out = Path(self.params.get("out") or station.get("out") or "out")
        self.deadline_s = float(self.params.get("capture_deadline_s", station.get("capture_deadline_s", 120.0)))
        self.max_in_flight = int(self.params.get("max_in_flight", 8))
        self.max_skew_ms = float(self.params.get("max_skew_ms", 20.0))
        self.min_free_mb = float(self.params.get("min_free_mb", 200.0))
        self.disk = ("", 0.0)                    # (problem, checked at)
        self.unsent: collections.deque = collections.deque()   # terminal statuses the bus was too full to take
        self.calibration_serials = {}
        cal = self.params.get("calibration")
        if cal:
            from avatarbooth.cameras import Calibration

            c = Calibration.load(cal)
            self.calibration_serials = {k: cam.serial for k, cam in c.cameras.items()} | {"depth": c.depth.serial}
        self.live: dict[str, dict] = {}          # capture_id -> state of a capture not yet terminal
        self.waiting: collections.deque[str] = collections.deque()
        self.finished: collections.OrderedDict[str, str] = collections.OrderedDict()
        #: capture_id -> store folder of captures forgotten while still in flight
        self.forgotten: collections.OrderedDict[str, str] = collections.OrderedDict()
        self.rt = None
        self.ctl = None

    # ------------------------------------------------------------------ runtime hooks
    def start(self, runtime):
        import zmq

        self.rt = runtime
        endpoint = runtime.spec["endpoints"].get("coordinator")
        self.ctl = runtime.zmq_context.socket(zmq.ROUTER)
        self.ctl.setsockopt(zmq.LINGER, 0)
        from avatarbooth.runtime.protocol import curve_server

        curve_server(self.ctl, runtime.spec.get("curve"))
        self.ctl.bind(endpoint)
        self.resume_or_fail_unfinished(self.bus_started_at(runtime), self.bus_runs(runtime))

    def bus_started_at(self, runtime) -> float | None:
        """Epoch seconds when the running bus started (None when it does not answer within 2 s)."""
        from avatarbooth.runtime.client import StationClient

        try:
            stats = StationClient(runtime.spec["endpoints"], curve=runtime.spec.get("curve")).request("ctl", {"cmd": "stats"}, 2.0)
            return time.time() - float(stats["uptime_s"]) - 1.0
        except (TimeoutError, KeyError, TypeError, ValueError):
            return None

    def bus_runs(self, runtime) -> dict | None:
        """{run id: capture id} of the runs a durable bus holds (from its journal), or None when the
        bus keeps no journal (or does not answer)."""
        from avatarbooth.runtime.client import StationClient

        try:
            rep = StationClient(runtime.spec["endpoints"], curve=runtime.spec.get("curve")).request("ctl", {"cmd": "runs"}, 2.0)
        except (TimeoutError, ValueError):
            return None
        return dict(rep.get("runs") or {}) if rep.get("durable") else None

    def resume_or_fail_unfinished(self, bus_started: float | None, bus_runs: dict | None = None) -> None:
        """Captures the catalogue has as not terminal when this coordinator starts.

        With a durable bus (``bus_runs``: the runs its journal holds) every such capture whose
        run the bus holds is followed again under a fresh deadline — after a crash of this
        coordinator, of the bus or of the whole station — and one still ``requested`` is
        triggered again under its run id (the bus ignores a duplicate Trigger of a run). Without
        a journal, those last updated while the current bus ran are followed again. The others
        cannot finish any more and fail now, naming why and asking for a reprocess. A run the
        bus holds whose capture the catalogue has as terminal (this coordinator stopped between
        the two) is announced terminal again, so the bus can drop it.
        """
        now = time.time()
        rows = self.store.catalogue.captures(limit=10_000)
        known = {r["run_id"] for r in rows}
        for run_id, cid in (bus_runs or {}).items():    # a run of a capture forgotten since: drop it
            if run_id not in known and self.rt is not None:
                self.unsent.append((CaptureStatus(state="failed", reason="forgotten"), cid, run_id, {}))
        for row in rows:
            cid = row["capture_id"]
            if row["state"] in TERMINAL_STATES:
                if bus_runs and row["run_id"] in bus_runs and self.rt is not None:
                    self.unsent.append((CaptureStatus(state=row["state"], subject=row["subject"], stage=row["stage"],
                                                      reason=row["reason"]), cid, row["run_id"], row["overrides"] or {}))
                continue
            if bus_runs is not None:
                lost = row["state"] != "requested" and row["run_id"] not in bus_runs
                why = "the station stopped and its bus journal holds none of this capture's messages; reprocess it"
            else:
                lost = bus_started is None or row["updated_at"] < bus_started
                why = "the station stopped before this capture finished; reprocess it"
            if lost or not row["run_id"]:
                self.store.catalogue.update(cid, state="failed", stage=NEXT_STAGE.get(row["state"], ""),
                                            reason=why, finished_at=now)
                continue
            requested = row["state"] == "requested"
            self.live[cid] = {"subject": row["subject"], "recording": row["recording"], "store_dir": row["store_dir"],
                              "overrides": row["overrides"] or {}, "notes": row["notes"], "run_id": row["run_id"],
                              "state": row["state"], "qa": list(row["qa"] or []), "warnings": list(row["warnings"] or []),
                              "got": set() if requested else {"StereoPair", "DepthFrame"}, "captured": not requested,
                              "triggered": not requested, "deadline": now + self.deadline_s,
                              "mode": "store" if int(row["runs"]) > 1 else "trigger", "serials": {}}
            if requested:
                self.waiting.append(cid)
            self.log(f"following capture {cid} ({row['state']}) again after a restart")

    def sockets(self):
        return [(self.ctl, self.on_ctl)] if self.ctl is not None else []

    def teardown(self):
        if self.ctl is not None:
            self.ctl.close(0)
        self.store.close()

    def disk_problem(self) -> str:
        """Why the station cannot take a capture now (a full or read-only folder), or ""; checked once a second."""
        from avatarbooth.store import folder_problem

        problem, t = self.disk
        if time.time() - t > 1.0:
            problem = (folder_problem("output", self.out, self.min_free_mb)
                       or folder_problem("capture store", self.store.root, self.min_free_mb))
            if problem != self.disk[0]:
                self.log(problem or "the station's folders have room again; taking captures", level="error" if problem else "info")
            self.disk = (problem, time.time())
        return problem

    def tick(self):
        now = time.time()
        from avatarbooth.runtime.worker import BusBusy

        while self.unsent:
            try:
                self.rt.publish(*self.unsent[0][:2], run_id=self.unsent[0][2], overrides=self.unsent[0][3], wait_busy=False)
            except BusBusy:     # still full: try again next tick
                break
            self.unsent.popleft()
        self.admit()
        for cid, c in list(self.live.items()):
            if c["triggered"] and now > c["deadline"]:
                self.finish(cid, "failed", stage=NEXT_STAGE.get(c["state"], c["state"]),
                            reason=f"not finished within {self.deadline_s:.0f} s (last state: {c['state']}); "
                                   f"check `avatarbooth bus nodes` for a stopped stage, then reprocess")

    def admit(self):
        """Admission control: trigger waiting captures while fewer than ``max_in_flight`` run.
        Called as soon as a capture is requested or one ends (not only on the 0.1 s tick, which
        would add up to 100 ms to every capture's latency)."""
        while (self.waiting and sum(1 for c in self.live.values() if c["triggered"]) < self.max_in_flight
               and not self.disk_problem()):
            if self.trigger(self.waiting.popleft()) is False:
                break

    # ------------------------------------------------------------------ control requests
    def on_ctl(self, sock):
        import zmq

        while True:
            try:
                frames = sock.recv_multipart(zmq.NOBLOCK)
            except zmq.Again:
                return
            ident, body = frames[0], frames[-1]
            try:
                req = json.loads(body)
                if not isinstance(req, dict):
                    raise ValueError("a request is a JSON object")
                rep = self.handle(req)
            except (ValueError, MessageError) as exc:
                rep = {"error": str(exc)}
            except Exception as exc:  # noqa: BLE001 — a bad request must not kill the coordinator
                rep = {"error": f"{type(exc).__name__}: {exc}"}
            sock.send_multipart([ident, b"", json.dumps(rep, default=str).encode()])
            if self.waiting and self.rt is not None:   # a capture requested (or reprocessed): trigger it now
                self.admit()

    def handle(self, req: dict) -> dict:
        cmd = req.get("cmd")
        if cmd == "ping":
            return {"ok": True, "live": len(self.live), "waiting": len(self.waiting), "disk": self.disk_problem()}
        if cmd == "capture":
            return self.request_capture(req)
        if cmd == "status":
            cat = self.store.catalogue
            if req.get("capture_id"):
                row = cat.get(req["capture_id"])
                if row is None:
                    raise ValueError(f"no capture {req['capture_id']!r} in the catalogue")
                return {"captures": [row]}
            if req.get("ids"):
                return {"captures": [r for r in (cat.get(i) for i in req["ids"]) if r is not None]}
            return {"captures": cat.captures(subject=req.get("subject"), limit=int(req.get("limit", 100)))}
        if cmd == "reprocess":
            return self.reprocess(str(req.get("capture_id", "")))
        if cmd == "forget":
            subject = str(req.get("subject", ""))
            for cid in [c for c, v in self.live.items() if v["subject"] == subject]:
                c = self.live.pop(cid)
                self.forgotten[cid] = c["store_dir"]
                # the bus drops the run's queued work and its journal records (the photos) with it
                self.unsent.append((CaptureStatus(state="failed", reason="forgotten"), cid, c["run_id"], c["overrides"]))
                while len(self.forgotten) > 10_000:
                    self.forgotten.popitem(last=False)
            self.waiting = collections.deque(c for c in self.waiting if c in self.live)
            return self.store.forget(subject, self.out)
        raise ValueError(f"unknown command {cmd!r}; use capture, status, trace, reprocess, forget or ping")

    def request_capture(self, req: dict) -> dict:
        """A CaptureRequest (the typed schema; from the control endpoint as JSON, or off the bus)."""
        import msgspec

        from avatarbooth.messages import CaptureRequest

        fields = {k: req[k] for k in ("subject", "capture_id", "recording", "overrides", "notes") if req.get(k) is not None}
        fields.setdefault("subject", "")
        try:
            creq = msgspec.convert(fields, CaptureRequest)
        except msgspec.ValidationError as exc:
            raise ValueError(f"bad CaptureRequest: {exc}") from None
        req = msgspec.structs.asdict(creq)
        subject = str(req.get("subject") or "").strip()
        recording = str(req.get("recording") or "")
        if recording:
            meta_path = Path(recording) / "capture.json"
            if not Path(recording).is_dir():
                raise ValueError(f"recording {recording}: no such folder")
            meta = {}
            if meta_path.is_file():
                try:
                    meta = json.loads(meta_path.read_text())
                except ValueError:
                    meta = {}
            subject = subject or str(meta.get("subject") or "")
            hint = str(req.get("capture_id") or meta.get("capture_id") or Path(recording).name)
        else:
            hint = str(req.get("capture_id") or "")
        if not subject:
            raise ValueError("a capture needs a subject name (avatarbooth capture NAME)")
        problem = self.disk_problem()
        if problem:
            raise ValueError(f"capture refused: {problem}")
        overrides = validate_overrides(req.get("overrides") or {})
        cid = self.store.new_capture_id(hint)
        run_id = new_run_id(cid, 1)
        store_dir = str(self.store.capture_dir(cid))
        self.store.catalogue.add_capture(cid, subject, recording=str(Path(recording).resolve()) if recording else "",
                                         store_dir=store_dir, overrides=overrides, notes=str(req.get("notes", "")),
                                         run_id=run_id)
        self.live[cid] = {"subject": subject, "recording": str(Path(recording).resolve()) if recording else "",
                          "store_dir": store_dir, "overrides": overrides, "notes": str(req.get("notes", "")),
                          "run_id": run_id, "state": "requested", "got": set(), "qa": [], "warnings": [],
                          "triggered": False, "deadline": 0.0, "mode": "trigger", "serials": {}}
        self.waiting.append(cid)
        self.status(cid)
        return {"capture_id": cid, "state": "requested", "subject": subject, "queued": len(self.waiting)}

    def reprocess(self, cid: str) -> dict:
        row = self.store.catalogue.get(cid)
        if row is None:
            raise ValueError(f"no capture {cid!r} in the catalogue; `avatarbooth status` lists them")
        if cid in self.live:
            raise ValueError(f"capture {cid} is still {self.live[cid]['state']}; wait for it to finish")
        runs = int(row["runs"]) + 1
        run_id = new_run_id(cid, runs)
        self.store.catalogue.update(cid, state="requested", stage="", reason="", runs=runs, run_id=run_id, qa=[],
                                    warnings=[], finished_at=None)
        self.finished.pop(cid, None)
        self.live[cid] = {"subject": row["subject"], "recording": row["recording"], "store_dir": row["store_dir"],
                          "overrides": row["overrides"] or {}, "notes": row["notes"], "run_id": run_id,
                          "state": "requested", "got": set(), "qa": [], "warnings": [], "triggered": False,
                          "deadline": 0.0, "mode": "store", "serials": {}}
        self.waiting.append(cid)
        self.status(cid)
        return {"capture_id": cid, "state": "requested", "run": runs}

    # ------------------------------------------------------------------ driving a capture
    def trigger(self, cid: str):
        c = self.live.get(cid)
        if c is None:
            return
        now = time.time()
        c["triggered"], c["deadline"] = True, now + self.deadline_s
        trace = [TraceEntry(stage="coordinator", started_at=now, ms=0.0)]
        if c["mode"] == "store":
            from avatarbooth.nodes.depth_grabber import DepthRecordingError, depth_frame_from_folder
            from avatarbooth.nodes.dslr_trigger import StereoRecordingError, stereo_pair_from_folder

            try:
                pair = stereo_pair_from_folder(c["store_dir"])
                frame = depth_frame_from_folder(c["store_dir"])
            except (StereoRecordingError, DepthRecordingError) as exc:
                self.finish(cid, "failed", stage="coordinator", reason=f"cannot reprocess: {exc}")
                return
            for msg in (pair, frame):
                self.rt.publish(msg, cid, run_id=c["run_id"], overrides=c["overrides"], trace=trace)
            return
        msg = Trigger(subject=c["subject"], recording=c["recording"], requested_at=now, store_dir=c["store_dir"],
                      notes=c["notes"])
        from avatarbooth.runtime.worker import BusBusy

        try:
            self.rt.publish(msg, cid, run_id=c["run_id"], overrides=c["overrides"], trace=trace, wait_busy=False)
        except BusBusy:   # the station is full: keep the capture first in line, stay responsive
            c["triggered"] = False
            self.waiting.appendleft(cid)
            return False
        return True

    def process(self, inputs, ctx):
        if "CaptureRequest" in inputs:   # a console may publish requests on the bus instead of the control endpoint
            import msgspec

            try:
                self.request_capture(msgspec.structs.asdict(inputs["CaptureRequest"]))
            except (ValueError, MessageError) as exc:
                self.log(f"refused a CaptureRequest from {ctx.envelopes['CaptureRequest'].producer or 'the bus'}: {exc}",
                         level="warning")
            return []
        cid = ctx.capture_id
        c = self.live.get(cid)
        run = next(iter(ctx.envelopes.values())).run_id if ctx.envelopes else ctx.run_id
        if c is None or (run and run != c["run_id"]):
            if cid in self.forgotten:
                self.erase_forgotten(cid)
            return []   # a late message of a finished (or forgotten, or older) run
        for schema, msg in inputs.items():
            if schema == "StageError":
                self.finish(cid, "failed", stage=msg.stage, reason=msg.reason)
                return []
            if schema == "StereoPair":
                c["got"].add(schema)
                c["serials"].update(msg.serials)
                if msg.trigger_skew_ms:   # the devices report it; a player has none
                    c["qa"].append(trigger_skew_check(msg.trigger_skew_ms, self.max_skew_ms))
                self.check_serials(c, msg.serials, {k: (v or {}).get("serial", "") for k, v in (msg.calibration.get("cameras") or {}).items()})
            elif schema == "DepthFrame":
                c["got"].add(schema)
                c["serials"]["depth"] = msg.serial
                self.check_serials(c, {"depth": msg.serial}, {"depth": msg.depth_camera.get("serial", "")})
            elif schema in ("FaceLandmarks", "FaceShape", "BodyShape"):
                c["qa"].extend(q for q in msg.qa if isinstance(q, dict))
                if c["state"] in ("requested", "captured"):
                    c["state"] = "processing"
                # progress a restart redoes (the bus keeps the run): committed without an fsync
                self.store.catalogue.update(cid, state=c["state"], qa=c["qa"], warnings=c["warnings"], durable=False)
                self.status(cid)
            elif schema == "AvatarReady":
                # made durable by the terminal update's fsync that follows at once (finish)
                self.store.catalogue.add_avatar(cid, c["subject"], msg.files, msg.ipd_mm, msg.height_m, durable=False)
                self.finish(cid, "exported", trace=ctx.envelopes.get("AvatarReady"), files=msg.files)
                return []
        if not c.get("captured") and {"StereoPair", "DepthFrame"} <= c["got"]:
            c["captured"] = True
            self.write_capture_json(cid, c)
            if c["state"] == "requested":
                c["state"] = "captured"
            self.store.catalogue.update(cid, state=c["state"], warnings=c["warnings"], durable=False)
            self.status(cid)
        return []

    def erase_forgotten(self, cid):
        """A late message of a capture forgotten while in flight: remove what its stages wrote since
        (the players' raw inputs, the exporter's avatar), so a forget leaves nothing of the person."""
        import shutil

        from avatarbooth.store import refresh_index

        store_dir, out_dir = Path(self.forgotten[cid]), self.out / cid
        if store_dir.is_dir():
            shutil.rmtree(store_dir, ignore_errors=True)
        if out_dir.is_dir():
            shutil.rmtree(out_dir, ignore_errors=True)
            try:
                refresh_index(self.out)
            except OSError as exc:
                self.log(f"forgotten capture {cid}: its avatar is removed but {self.out}/index.json could not be "
                         f"rewritten ({exc}); run `avatarbooth forget` again once the folder is writable", level="error")
                return
            self.log(f"removed the avatar of forgotten capture {cid}, exported after the forget")

    def check_serials(self, c, device: dict, calibrated: dict):
        for name, serial in device.items():
            expected = self.calibration_serials.get(name) or calibrated.get(name, "")
            if serial and expected and serial != expected:
                w = (f"{name}: device serial {serial} differs from the calibration's {expected}; "
                     f"a camera was swapped or moved — recalibrate the station")
                if w not in c["warnings"]:
                    c["warnings"].append(w)
                    self.log(w, level="warning")

    def write_capture_json(self, cid, c):
        from avatarbooth.cameras import write_json_atomic
        from avatarbooth.recording import now_iso

        folder = Path(c["store_dir"])
        if not folder.is_dir() or c["mode"] == "store":
            return
        meta = {"capture_id": cid, "subject": c["subject"], "captured_at": now_iso(), "serials": c["serials"],
                "notes": c["notes"]}
        if c["recording"]:
            meta["replayed_from"] = c["recording"]
        write_json_atomic(folder / "capture.json", meta)

    def finish(self, cid, state, stage="", reason="", trace=None, files=None):
        c = self.live.pop(cid, None)
        if c is None:
            return
        if cid in self.waiting:
            self.waiting.remove(cid)
        fields = dict(state=state, stage=stage, reason=reason, qa=c["qa"], warnings=c["warnings"], finished_at=time.time())
        if trace is not None:
            fields["trace"] = ([[e.stage, e.replica, e.started_at, e.ms, e.input_at, e.ready_at, e.sent_at] for e in trace.trace]
                               + [["done", 0, trace.created_at, 0.0]])
        self.store.catalogue.update(cid, **fields)
        self.finished[cid] = state
        while len(self.finished) > 10_000:
            self.finished.popitem(last=False)
        c["state"] = state
        self.status(cid, c, stage=stage, reason=reason, files=files or {})
        self.log(f"capture {cid} {state}" + (f" at {stage}: {reason}" if reason else ""), level="info" if state == "exported" else "warning")
        if self.waiting and self.rt is not None:   # a slot is free: the next capture in line goes now
            self.admit()

    def status(self, cid, c=None, stage="", reason="", files=None):
        c = c or self.live.get(cid)
        if c is None or self.rt is None:
            return
        msg = CaptureStatus(state=c["state"], subject=c["subject"], stage=stage, reason=reason, qa=c["qa"],
                            warnings=c["warnings"], files=files or {})
        # never block: a full bus (or a full journal folder) must not stop the control endpoint, nor
        # the fsync before the bus's ACK delay the next capture; the runtime sends it again after a
        # BUSY or a lost ACK, and a terminal one lost with this process is announced again at its
        # restart (resume_or_fail_unfinished)
        self.rt.publish(msg, cid, run_id=c["run_id"], overrides=c["overrides"], wait_ack=False)
