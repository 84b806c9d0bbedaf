"""One capture folder through the station's graph in this process (paper Fig. 2).

:class:`Pipeline` loads the replay launch file (``launch/replay.yaml``) with the launcher's
loader and runs its nodes on the in-process transport
(:class:`avatarbooth.runtime.inprocess.InProcessGraph`): the same node classes, parameters and
joins as ``avatarbooth launch launch/replay.yaml``, without the coordinator. What the
coordinator does for a capture that the nodes rely on is done here: the capture is named in the
store (``STORE/<capture_id>/capture.json``, where the exporter reads the subject's name) and one
``Trigger`` naming the recording goes to the device nodes (players), which read the folder.

Each run becomes a :class:`PipelineResult` for ``process``, ``evaluate`` and ``bench``: the
stage results read from the messages, each stage's time from the envelopes' trace (the node's
``process`` call) and the nodes' own ``timings_ms``.
"""
from __future__ import annotations

import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

#: the stages of the reports, in dataflow order (gender is computed inside the body fitter, §5.3.2)
STAGES = ("landmarks", "face_fit", "texture", "gender", "body_fit", "export")

#: the report's stage for the node that publishes each schema
STAGE_OF_SCHEMA = {"FaceLandmarks": "landmarks", "FaceShape": "face_fit", "FaceTexture": "texture",
                   "BodyShape": "body_fit", "AvatarReady": "export"}

#: where each stage's time is read: (the stage whose message carries it, key of its timings_ms) —
#: the node's own timing of the stage's computation; the node's whole ``process`` call (message
#: building and encoding included, e.g. the texture's PNG) is in ``PipelineResult.node_ms``
STAGE_TIMING = {"landmarks": ("landmarks", "total_ms"), "face_fit": ("face_fit", "total_ms"),
                "texture": ("texture", "texture"), "gender": ("body_fit", "gender"),
                "body_fit": ("body_fit", "body_fit"), "export": ("export", "export")}

#: the launch file whose graph the one-process commands run
LAUNCH = "replay"


def jsonable(x):
    """Numpy scalars and arrays inside dicts and lists -> plain JSON values."""
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    return x


@dataclass
class PipelineResult:
    """One capture through the graph.

    Attributes:
        capture_id, subject: from capture.json.
        status: "exported" | "failed".
        stage: the stage that failed ("" when exported); reason: why, for a person.
        results: per-stage JSON-able results ({"status": "ok" | "failed" | "skipped", ...}).
        timings_ms: per-stage time (ms) as the node measured the stage (:data:`STAGE_TIMING`),
            "capture_io" (the players reading the folder) and "processing" (the players are done
            -> the last node is done: the nodes and the transport between them).
        node_ms: each node's ``process`` call (ms), from the envelope trace.
        files: the avatar files written by the exporter.
        messages: {stage: the message that stage published} (FaceLandmarks, FaceShape, ...), for evaluate.
        trace: every node call [(node, started_at s, ms)].
        logs: the nodes' log records of this capture.
    """

    capture_id: str
    subject: str
    status: str = "exported"
    stage: str = ""
    reason: str = ""
    results: dict = field(default_factory=dict)
    timings_ms: dict = field(default_factory=dict)
    files: dict = field(default_factory=dict)
    node_ms: dict = field(default_factory=dict)
    messages: dict = field(default_factory=dict)
    trace: list = field(default_factory=list)
    logs: list = field(default_factory=list)

    def to_json(self) -> dict:
        return {"capture_id": self.capture_id, "subject": self.subject, "status": self.status, "stage": self.stage,
                "reason": self.reason, "files": self.files,
                "timings_ms": {k: round(v, 2) for k, v in self.timings_ms.items()},
                "node_ms": {k: round(v, 2) for k, v in self.node_ms.items()}, "stages": self.results,
                "trace": [{"node": n, "started_at": round(t, 4), "ms": round(ms, 2)} for n, t, ms in self.trace]}


class Pipeline:
    """The replay station's nodes set up once in this process; :meth:`run` takes capture folders.

    ``out``: the avatar folder (the exporter writes OUT/<capture_id>/ and OUT/index.json);
    ``store``: the capture store (default: a temporary folder removed by :meth:`close`);
    ``launch``: the launch file (a path, or the name of a shipped one).
    """

    def __init__(self, out: str | Path, *, store: str | Path | None = None, launch: str | Path = LAUNCH):
        from avatarbooth.launch.launchfile import load_launch
        from avatarbooth.runtime.inprocess import InProcessGraph

        self._tmp = tempfile.TemporaryDirectory(prefix="avatarbooth-store-") if store is None else None
        self.store = Path(store if store is not None else self._tmp.name)
        self.station = load_launch(launch, out=str(out), store=str(self.store))
        self.out = self.station.out
        try:
            self.graph = InProcessGraph(self.station)
        except BaseException:
            self._cleanup()
            raise
        #: node name -> report stage (a failed capture names the stage as the reports do)
        self.stage_of_node = {name: STAGE_OF_SCHEMA[s] for name, node in self.graph.nodes.items()
                              for s in node.outputs if s in STAGE_OF_SCHEMA}
        #: the device nodes: those a Trigger starts
        self.device_nodes = {n.name for n in self.graph.consumers("Trigger")}

    def close(self) -> None:
        try:
            self.graph.close()
        finally:
            self._cleanup()

    def _cleanup(self):
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def run(self, folder: str | Path, *, overrides: dict | None = None, capture_id: str | None = None) -> PipelineResult:
        """Every node on one capture folder; ``capture_id`` defaults to capture.json's.

        Raises RecordingError when the folder has no readable capture.json, MessageError for
        bad overrides; a capture the stages cannot process is a "failed" result, not an error.
        """
        from avatarbooth.cameras import write_json_atomic
        from avatarbooth.messages import Trigger, validate_overrides
        from avatarbooth.recording import read_capture_meta

        folder = Path(folder).resolve()
        meta = read_capture_meta(folder)
        cid = str(capture_id or meta["capture_id"])
        subject = str(meta.get("subject", ""))
        overrides = validate_overrides(overrides or {})
        named = self.store / cid
        named.mkdir(parents=True, exist_ok=True)
        write_json_atomic(named / "capture.json", {"capture_id": cid, "subject": subject,
                                                   "replayed_from": str(folder)})
        trigger = Trigger(subject=subject, recording=str(folder), requested_at=time.time())
        run = self.graph.run([trigger], cid, run_id=f"{cid}.process", overrides=overrides)
        return self._result(run, cid, subject)

    # ------------------------------------------------------------------ reading the run
    def _result(self, run, cid: str, subject: str) -> PipelineResult:
        res = PipelineResult(cid, subject, logs=run.logs)
        res.trace = [(e.stage, e.started_at, e.ms) for e in run.trace() if e.stage in self.graph.nodes]
        for s in run.sent:
            if s.schema in STAGE_OF_SCHEMA:
                res.messages[STAGE_OF_SCHEMA[s.schema]] = s.message()
        errors = run.errors()
        for name, _, ms in res.trace:
            res.node_ms[name] = res.node_ms.get(name, 0.0) + ms
        for stage, (source, key) in STAGE_TIMING.items():
            msg = res.messages.get(source)
            if msg is not None and isinstance((msg.timings_ms or {}).get(key), (int, float)):
                res.timings_ms[stage] = float(msg.timings_ms[key])
        for name, ms in res.node_ms.items():   # a stage whose node reports no time of its own
            stage = self.stage_of_node.get(name)
            if stage and stage in res.messages and stage not in res.timings_ms:
                res.timings_ms[stage] = ms
        devices = [(t, ms) for n, t, ms in res.trace if n in self.device_nodes]
        rest = [(t, ms) for n, t, ms in res.trace if n not in self.device_nodes]
        if devices:
            res.timings_ms["capture_io"] = sum(ms for _, ms in devices)
        if rest:   # the snapshot is in (the players are done) -> the last node is done
            start = max(t + ms / 1e3 for t, ms in devices) if devices else min(t for t, _ in rest)
            res.timings_ms["processing"] = (max(t + ms / 1e3 for t, ms in rest) - start) * 1e3
        else:
            res.timings_ms["processing"] = 0.0
        self._stage_results(res)
        if errors:
            err = errors[0]
            res.status, res.stage, res.reason = "failed", self.stage_of_node.get(err.stage, err.stage), err.reason
        elif "export" not in res.messages:
            waiting = "; ".join(f"{n} never got {', '.join(m)}" for n, m in run.unjoined.items())
            res.status, res.stage, res.reason = "failed", "export", f"no avatar was exported ({waiting or 'no AvatarReady'})"
        if res.status == "failed":
            if res.stage in STAGES:
                res.results[res.stage] = {"status": "failed", "reason": res.reason}
            for s in STAGES:
                res.results.setdefault(s, {"status": "skipped", "reason": f"the capture failed at {res.stage}"})
        return res

    @staticmethod
    def _stage_results(res: PipelineResult) -> None:
        m = res.messages
        lm = m.get("landmarks")
        if lm is not None:
            extra = lm.timings_ms or {}
            res.results["landmarks"] = {
                "status": "ok", "best_camera": lm.best_camera, "landmarks_3d": np.round(lm.landmarks_3d, 5).tolist(),
                "reprojection_px_mean": float(np.mean(lm.reprojection_px)), "qa": jsonable(lm.qa),
                "crop_offset": list(map(int, lm.crop_offset)), "crop_shape": list(lm.crop.shape),
                "crop_scale": [round(float(v), 5) for v in lm.crop_scale],
                "head_pose_deg": jsonable(getattr(lm, "head_pose_deg", None) or extra.get("head_pose_deg", {})),
                "backend": getattr(lm, "backend", None) or extra.get("backend"),
                "timings_ms": jsonable({k: v for k, v in extra.items() if isinstance(v, (int, float))})}
        face = m.get("face_fit")
        if face is not None:
            res.results["face_fit"] = {"status": "ok", "weights": {k: round(float(v), 5) for k, v in face.weights.items()},
                                       "ipd_mm": float(face.ipd_mm), "ipd_method": face.ipd_method,
                                       "rms_mm": float(face.rms_mm), "iterations": int(face.iterations),
                                       "qa": jsonable(face.qa)}
        tex = m.get("texture")
        if tex is not None:
            res.results["texture"] = {"status": "ok", "camera": tex.camera, "skin_tone": jsonable(tex.skin_tone),
                                      "timings_ms": jsonable(tex.timings_ms)}
        body = m.get("body_fit")
        if body is not None:
            g = body.gender or {}
            res.results["gender"] = {"status": "ok", "label": g.get("label"), "p_female": g.get("p_female"),
                                     "c_g": g.get("c_g"), "female_weight": g.get("female_weight"),
                                     "source": g.get("source")}
            res.results["body_fit"] = {"status": "ok", "height_m": float(body.height_m),
                                       "height_method": body.height_method, "heights_m": jsonable(body.heights_m),
                                       "weights": jsonable(body.weights), "widths_m": jsonable(body.widths_m),
                                       "qa": jsonable(body.qa)}
        ready = m.get("export")
        if ready is not None:
            res.files = {k: str(v) for k, v in ready.files.items()}
            res.results["export"] = {"status": "ok", "files": res.files}
