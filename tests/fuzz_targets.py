"""Fuzz targets: every decoder of bytes from outside, with the one error it may answer.

A target is ``fn(data: bytes)``: it hands ``data`` to the real decoder (a bus, a codec, a
simulated camera's USB transfer, a file in a capture folder) and lets the decoder's typed error
through; any other exception is a bug in the decoder. The same targets run under hypothesis
(``tests/test_fuzz.py``, in the default suite) and atheris (``tools/fuzz.py``, ``-m fuzz``).

Several frames or files travel in one input separated by :data:`SEP`; ``seeds()`` gives valid
inputs of each target for the fuzzers to start from.
"""
from __future__ import annotations

import atexit
import functools
import json
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import msgspec
import numpy as np

SEP = b"\x00|F|"     # between frames of one message (or files of one input)
CMD_SEP = b"\x00|C|"  # between bus commands of one input


@dataclass
class Target:
    name: str
    fn: Callable[[bytes], None]
    errors: tuple[type[BaseException], ...]
    seeds: Callable[[], list[bytes]]


def split(data: bytes, sep: bytes = SEP) -> list[bytes]:
    return data.split(sep)


def join(frames, sep: bytes = SEP) -> bytes:
    return sep.join(bytes(f) for f in frames)


@functools.lru_cache(maxsize=1)
def workdir() -> Path:
    """One scratch folder per process (files of the file-reading targets, the bus's sockets)."""
    d = Path(tempfile.mkdtemp(prefix="abfz-"))
    atexit.register(shutil.rmtree, d, True)   # removed when the process ends
    return d


# ---------------------------------------------------------------------------- messages

def example_messages() -> list:
    """One valid message of every schema, as the stages make them."""
    from avatarbooth import messages as M

    from avatarbooth.cameras import Calibration, Camera, intrinsics

    cam = lambda s, size: Camera(size, intrinsics(1000.0, size), serial=s)  # noqa: E731
    cal = Calibration({"c1": cam("C1", (64, 96)), "c2": cam("C2", (64, 96))}, cam("D", (512, 424))).to_dict()
    rng = np.random.default_rng(0)
    qa = [{"check": "blur", "ok": True, "value": 3.5, "limit": 2.0, "advice": ""}]
    return [
        M.CaptureRequest(subject="Ada", overrides={"gender": "female"}),
        M.Trigger(subject="Ada", recording="/r", requested_at=1.0, store_dir="/s"),
        M.StereoPair(c1_jpeg=b"\xff\xd8\xff\xd9", c2_jpeg=b"\xff\xd8\xff\xd9", calibration=cal, serials={"c1": "C1"}),
        M.DepthFrame(depth=np.full((4, 5), 2000, np.uint16), background=np.zeros((4, 5), np.uint16),
                     depth_camera=cal["depth"], serial="D"),
        M.FaceLandmarks(points_2d=rng.random((2, 68, 2)), landmarks_3d=rng.random((68, 3)), reprojection_px=np.zeros(68),
                        best_camera="c1", backend="dlib", qa=qa, crop=np.zeros((6, 4, 3), np.uint8), crop_offset=[10, 20],
                        pupils=M.Pupils(points_2d={"c1": [[1.0, 2.0], [3.0, 4.0]]}, points_3d=[[-0.03, 1.6, 0.1], [0.03, 1.6, 0.1]],
                                        reprojection_px=[0.1, 0.2], ipd_mm=60.0),
                        crop_points=np.zeros((68, 2)), calibration=cal),
        M.FaceShape(weights={"head_size": 0.5}, rotation=np.eye(3), translation=np.zeros(3), ipd_mm=63.0),
        M.FaceTexture(png=b"\x89PNG\r\n\x1a\n", camera="c1", skin_tone=[0.5, 0.4, 0.3]),
        M.BodyShape(height_m=1.7, weights={"female": 1.0}, gender={"label": "female"}, qa=qa),
        M.AvatarReady(files={"glb": "a/avatar.glb"}, ipd_mm=63.0, height_m=1.7, subject="Ada"),
        M.CaptureStatus(state="exported", subject="Ada", qa=qa, files={"glb": "a/avatar.glb"}),
        M.StageError(stage="face_fitter", reason="no face", kind="failure"),
        M.Heartbeat(node="exporter", processed=3),
        M.Log(node="exporter", level="warning", message="hello", fields={"n": 1}),
    ]


def message_frames(msg, capture_id: str = "cap-1") -> list[bytes]:
    from avatarbooth.messages import encode, make_envelope

    return [bytes(f) for f in encode(msg, make_envelope(msg, capture_id, producer="fuzz", run_id="run-1"))]


def fuzz_message(data: bytes) -> None:
    """Any frames -> codec.decode, both as a node (materialized) and as the bus (not)."""
    from avatarbooth.messages import decode

    frames = split(data)
    decode(frames, materialize=False)
    decode(frames)


def schema_frames(schema: str, data: bytes) -> list[bytes]:
    """A correct envelope of ``schema`` before fuzzed body and extra frames (so the body decoder is reached)."""
    from avatarbooth.messages import REGISTRY, Envelope

    parts = split(data)
    cls = REGISTRY[schema]
    env = Envelope(capture_id="cap-1", schema=schema, version=cls.version, producer="fuzz", frames=len(parts) - 1)
    return [msgspec.msgpack.encode(env), *parts]


def fuzz_schema(schema: str, data: bytes) -> None:
    from avatarbooth.messages import decode

    frames = schema_frames(schema, data)
    decode(frames, materialize=False)
    decode(frames)


def schema_seeds(schema: str) -> list[bytes]:
    msg = next(m for m in example_messages() if m.schema == schema)
    return [join(message_frames(msg)[1:])]


# ---------------------------------------------------------------------------- the bus

@functools.lru_cache(maxsize=1)
def bus():
    """A real Bus bound to ipc:// sockets in the scratch folder (nothing connects: replies go nowhere)."""
    from avatarbooth.runtime.bus import Bus
    from avatarbooth.runtime.protocol import ipc_endpoints

    (workdir() / "bus").mkdir(exist_ok=True)
    b = Bus(ipc_endpoints(workdir() / "bus"), heartbeat_s=0.2, queue_bytes=1 << 20)
    b.logged = 0

    def log(level, message, **fields):   # the bus's log lines would drown the fuzzer's output
        b.logged += 1

    b.log = log
    return b


def reset_bus(b) -> None:
    """Forget what one input registered and stored, so inputs do not accumulate (RSS stays flat)."""
    from avatarbooth.runtime.durable import LRUSet

    b.workers.clear()
    b.groups.clear()
    b.bytes = b.peak_bytes = 0
    b.seen_outputs, b.seen_items, b.done_items, b.failed_runs = LRUSet(), LRUSet(), LRUSet(), LRUSet(20_000)
    b.topic_count.clear()
    b.topic_bytes.clear()
    b.topic_times.clear()


BUS_COMMANDS = (b"HELLO", b"PUT", b"DONE", b"BYE", b"TEL", b"HB", b"CTL", b"")


def fuzz_bus(data: bytes) -> None:
    """A sequence of commands to the bus's three ROUTER sockets' handlers, then a dispatch round.

    Each command: one byte choosing HELLO/PUT/DONE/BYE/TEL (work socket), HB (heartbeat socket),
    CTL (control socket) or raw frames, then frames; the first frame is the sender's identity."""
    import zmq

    b = bus()
    try:
        for cmd in data.split(CMD_SEP)[:32]:
            if not cmd:
                continue
            kind, frames = BUS_COMMANDS[cmd[0] % len(BUS_COMMANDS)], split(cmd[1:])
            key, rest = frames[0], frames[1:]
            if kind == b"HB":            # heartbeat socket: [identity, HB, worker key, stats]
                b.on_hb([key, kind, *rest])
            elif kind == b"CTL":
                b.on_ctl([key, *rest])
            else:
                b.on_work([zmq.Frame(f) for f in ([key, kind, *rest] if kind else frames)])
        b.check_liveness()
        b.dispatch()
    finally:
        reset_bus(b)


def bus_seeds() -> list[bytes]:
    from avatarbooth.messages import StageError

    hello = json.dumps({"node": "face_fitter", "group": "face_fitter", "replica": 0, "pid": 1, "inputs": ["FaceLandmarks"],
                        "join": True, "window": 1, "join_deadline_s": None}).encode()
    lm = next(m for m in example_messages() if m.schema == "FaceLandmarks")
    put = join([b"w1", b"1:1", b"", *message_frames(lm)])
    err = join([b"w1", b"x:2", b"", *message_frames(StageError(stage="s", reason="r"))])
    cmd = lambda k, body: bytes([BUS_COMMANDS.index(k)]) + body  # noqa: E731
    return [
        CMD_SEP.join([cmd(b"HELLO", join([b"w1", hello])), cmd(b"PUT", put), cmd(b"DONE", join([b"w1", b"abc"]))]),
        CMD_SEP.join([cmd(b"HELLO", join([b"w2", hello])), cmd(b"HB", join([b"h", b"w2", b'{"state": "busy", "processed": 1}'])),
                      cmd(b"CTL", join([b"c", b"", b'{"cmd": "workers"}'])), cmd(b"PUT", err), cmd(b"BYE", b"w2")]),
        cmd(b"TEL", join([b"w3", b"", *message_frames(lm)])),
        cmd(b"CTL", join([b"c", b'{"cmd": "stats"}'])),
    ]


def fuzz_work_header(data: bytes) -> None:
    from avatarbooth.runtime.protocol import parse_work_header

    parse_work_header(data, len(data) % 7)


# ---------------------------------------------------------------------------- PTP and EOS

def fuzz_ptp_container(data: bytes) -> None:
    from avatarbooth.devices import ptp_codec as pc

    pc.decode_container(data)
    if len(data) >= pc.HEADER_SIZE:
        pc.decode_header(data)


#: (module, decoder) of each PTP dataset: standard PTP in ptp_codec, Canon's own in ptp_eos
PTP_DATASETS = (("ptp_codec", "decode_device_info"), ("ptp_codec", "decode_object_info"),
                ("ptp_eos", "decode_eos_prop_value"), ("ptp_eos", "decode_image_format"), ("ptp_eos", "decode_eos_events"))


def fuzz_ptp_dataset(data: bytes) -> None:
    """One byte choosing the dataset, then its bytes; event records' typed views are all read."""
    from avatarbooth.devices import ptp_codec as pc
    from avatarbooth.devices import ptp_eos as pe

    if not data:
        return
    module, decoder = PTP_DATASETS[data[0] % len(PTP_DATASETS)]
    out = getattr(pc if module == "ptp_codec" else pe, decoder)(data[1:])
    for r in out if isinstance(out, list) else ():
        if isinstance(r, pe.EventRecord):
            (r.prop, r.value, r.values, r.object_handle, r.object_size, r.object_format, r.object_name)


def ptp_dataset_seeds() -> list[bytes]:
    from avatarbooth.devices import ptp_codec as pc
    from avatarbooth.devices import ptp_eos as pe
    from avatarbooth.devices.sim_camera import eos60d_device_info

    info = pc.encode_device_info(eos60d_device_info("0311C0FFEE01"))
    oi = pc.encode_object_info(pc.ObjectInfo(0x10001, pc.OFC_EXIF_JPEG, 0, 1234, 0, 0, 0, 0, 3456, 5184, 24, 0, 0, 0, 0,
                                             "IMG_0001.JPG", "20260101T120000", "", ""))
    events = pe.encode_eos_events([pe.prop_changed(pc.DPC.ISOSpeed, 0x48), pe.avail_list(pc.DPC.ISOSpeed, [0x48, 0x50]),
                                   pe.object_added(0x90000001, 0x10001, 5000, "IMG_0001.JPG")])
    return [b"\x00" + info, b"\x01" + oi, b"\x02" + pe.encode_eos_prop_value(pc.DPC.ImageFormat, pe.IMAGE_FORMAT_LARGE_FINE_JPEG),
            b"\x03" + pe.IMAGE_FORMAT_LARGE_FINE_JPEG, b"\x04" + events]


def ptp_container_seeds() -> list[bytes]:
    from avatarbooth.devices import ptp_codec as pc

    return [pc.command(pc.OC.OpenSession, 1, 1), pc.response(pc.RC.OK, 2), pc.data(pc.OC.EOS_GetEvent, 3, b"\x08\0\0\0\0\0\0\0")]


@functools.lru_cache(maxsize=1)
def eos_camera():
    """An EOSCamera with an open session on a simulated EOS 60D whose next GetEvent answers ``sim.event_data``."""
    from avatarbooth.devices import ptp_codec as pc
    from avatarbooth.devices.eos import EOSCamera, find_eos_devices
    from avatarbooth.devices.sim_camera import SimulatedBus, SimulatedEOS

    class FuzzedEventsEOS(SimulatedEOS):
        event_data: bytes | None = None      # the GetEvent data phase's payload
        raw_transfers: list | None = None    # or: the raw USB transfers answering GetEvent (containers and all)

        def _command(self, c, payload):
            if c.code == pc.OC.EOS_GetEvent and self.session_open and self.raw_transfers is not None:
                self._in.extend(self.raw_transfers)
                self.raw_transfers = None
                return None
            if c.code == pc.OC.EOS_GetEvent and self.session_open and self.event_data is not None:
                data, self.event_data = self.event_data, None
                self._send_data(c.code, c.transaction_id, data)
                return self._respond(pc.RC.OK, c.transaction_id)
            return super()._command(c, payload)

    sim = FuzzedEventsEOS("0311C0FFEE01")
    # a 5 ms USB timeout: the simulated bus waits it out like a real one, and a fuzzer meets many timeouts
    cam = EOSCamera(find_eos_devices(SimulatedBus([sim]))[0], role="c1", timeout_ms=5)
    cam.open_session()
    return cam, sim


def fuzz_eos_events(data: bytes) -> None:
    """GetEvent data straight from the (simulated) camera's USB pipe into EOSCamera.poll_events and check()."""
    from avatarbooth.devices.eos import CameraSettings

    cam, sim = eos_camera()
    sim.event_data = data
    try:
        cam.poll_events()
        cam.check(CameraSettings())
    finally:
        sim.log.clear()   # the simulator's record of the commands it received (for tests) would grow
        cam.props.clear()
        cam.avail.clear()
        cam.pending_objects.clear()


def fuzz_ptp_transport(data: bytes) -> None:
    """Raw USB transfers (split at SEP) as the camera's answer to GetEvent: the transport reassembles
    containers (length fields, zero-length packets, data then response) before any dataset decoder."""
    cam, sim = eos_camera()
    sim.raw_transfers = split(data)[:16]
    try:
        cam.poll_events()
    finally:
        sim.log.clear()
        sim._in.clear()
        cam.transport._surplus = b""
        cam.props.clear()
        cam.avail.clear()
        cam.pending_objects.clear()


def ptp_transport_seeds() -> list[bytes]:
    from avatarbooth.devices import ptp_codec as pc
    from avatarbooth.devices import ptp_eos as pe

    events = pe.encode_eos_events([pe.prop_changed(pc.DPC.ISOSpeed, 0x48)])
    tid = 100
    return [join([pc.data(pc.OC.EOS_GetEvent, tid, events), pc.response(pc.RC.OK, tid)]),
            join([pc.data(pc.OC.EOS_GetEvent, tid, events) + pc.response(pc.RC.OK, tid)]),
            join([pc.data(pc.OC.EOS_GetEvent, tid, b"\0" * (500 - 12) + events[:8]), b"", pc.response(pc.RC.OK, tid)])]


def eos_event_seeds() -> list[bytes]:
    return [s[1:] for s in ptp_dataset_seeds() if s[0] == 4]


# ---------------------------------------------------------------------------- files

def fuzz_mcap(data: bytes) -> None:
    """An MCAP recording's bytes -> read_recording -> each recorded message through the codec (replay)."""
    from avatarbooth.messages import MessageError, decode
    from avatarbooth.runtime.mcaprec import read_recording

    path = workdir() / "fuzz.mcap"
    path.write_bytes(data)
    for _t, _env, frames in read_recording(path):
        try:
            decode(frames)
        except MessageError:
            pass


def mcap_seeds() -> list[bytes]:
    from avatarbooth.runtime.mcaprec import McapRecorder

    path = workdir() / "seed.mcap"
    rec = McapRecorder(path)
    for i, m in enumerate(example_messages()[:6]):
        rec.write(message_frames(m), log_time=1000.0 + i)
    rec.close()
    return [path.read_bytes()]


def fuzz_depth_png(data: bytes) -> None:
    from avatarbooth.recording import decode_depth_png

    decode_depth_png(data, "depth.png")


def depth_png_seeds() -> list[bytes]:
    from avatarbooth.recording import encode_depth_png

    return [encode_depth_png(np.arange(24, dtype=np.uint16).reshape(4, 6) * 100)]


def fuzz_photo(data: bytes) -> None:
    """The landmark detector's photo decoder (JPEG, PNG), EXIF orientation applied."""
    from avatarbooth.nodes.landmark_detector.backends import decode_image

    decode_image(data, "c1.jpg")


def photo_seeds() -> list[bytes]:
    import cv2

    img = np.zeros((16, 12, 3), np.uint8)
    img[4:8, 2:6] = (10, 200, 30)
    return [cv2.imencode(".jpg", img)[1].tobytes(), cv2.imencode(".png", img)[1].tobytes()]


def fuzz_photo_region(data: bytes) -> None:
    """The landmark detector's decodes for the purpose (avatarbooth.jpeg's C extension): header,
    the 1/8 grey decode, a box in the middle at full resolution, the whole photo."""
    from avatarbooth.nodes.landmark_detector import decode

    w, h = decode.jpeg_size(data, "c1.jpg")
    decode.decode_reduced_gray(data, 8, "c1.jpg")
    decode.decode_box(data, (w // 4, h // 4, max(w // 4 + 1, 3 * w // 4), max(h // 4 + 1, 3 * h // 4)), "c1.jpg")
    decode.decode_full(data, "c1.jpg")


def photo_region_seeds() -> list[bytes]:
    import cv2

    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (40, 56, 3), dtype=np.uint8)
    return [cv2.imencode(".jpg", img)[1].tobytes(),
            cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_PROGRESSIVE, 1, cv2.IMWRITE_JPEG_RST_INTERVAL, 2])[1].tobytes()]


CAPTURE_FILES = ("capture.json", "calibration.json", "depth.png", "background.png", "c1.jpg", "truth.json")


@functools.lru_cache(maxsize=1)
def capture_folder() -> Path:
    """A valid capture folder (the recording format) the capture target damages one file of."""
    from tests.runtime_helpers import make_recording

    folder = make_recording(workdir() / "capture", capture_id="cap-1")
    (folder / "truth.json").write_text(json.dumps({"height_m": 1.7}))
    return folder


def fuzz_capture_folder(data: bytes) -> None:
    """One byte choosing a file of a capture folder, then its new content; the folder is read by
    the recording reader and both players (the dslr_trigger and depth_grabber ``player`` impls)."""
    from avatarbooth.nodes.depth_grabber import depth_frame_from_folder
    from avatarbooth.nodes.dslr_trigger import stereo_pair_from_folder
    from avatarbooth.recording import read_capture

    if not data:
        return
    folder, errors = capture_folder(), _capture_errors()
    name = CAPTURE_FILES[data[0] % len(CAPTURE_FILES)]
    path = folder / name
    original = path.read_bytes()
    path.write_bytes(data[1:])
    try:
        for read in (read_capture, stereo_pair_from_folder, depth_frame_from_folder):
            try:
                read(folder)
            except errors[read.__name__]:
                pass
    finally:
        path.write_bytes(original)


def _capture_errors():
    from avatarbooth.nodes.depth_grabber import DepthRecordingError
    from avatarbooth.nodes.dslr_trigger import StereoRecordingError
    from avatarbooth.recording import RecordingError

    return {"read_capture": RecordingError, "stereo_pair_from_folder": StereoRecordingError,
            "depth_frame_from_folder": DepthRecordingError}


def capture_seeds() -> list[bytes]:
    folder = capture_folder()
    return [bytes([i]) + (folder / n).read_bytes() for i, n in enumerate(CAPTURE_FILES)]


def fuzz_launch_file(data: bytes) -> None:
    from avatarbooth.launch.launchfile import load_launch

    path = workdir() / "fuzz.yaml"
    path.write_bytes(data)
    load_launch(path, run_dir=str(workdir() / "run"))


def launch_seeds() -> list[bytes]:
    here = Path(__file__).resolve().parents[1] / "launch"
    return [p.read_bytes() for p in sorted(here.glob("*.yaml"))]


def fuzz_calibration_file(data: bytes) -> None:
    from avatarbooth.cameras import Calibration

    path = workdir() / "calibration.json"
    path.write_bytes(data)
    Calibration.load(path)


def calibration_seeds() -> list[bytes]:
    return [(capture_folder() / "calibration.json").read_bytes()]


# ---------------------------------------------------------------------------- the registry

def _targets() -> dict[str, Target]:
    from avatarbooth.cameras import CalibrationError
    from avatarbooth.devices.ptp_codec import PTPError, PTPFormatError
    from avatarbooth.launch.launchfile import LaunchError
    from avatarbooth.messages import SCHEMAS, MessageError
    from avatarbooth.nodes.landmark_detector.backends import LandmarkError
    from avatarbooth.recording import RecordingError
    from avatarbooth.runtime.protocol import ProtocolError

    t = [
        Target("bus_frames", fuzz_bus, (), bus_seeds),
        Target("work_header", fuzz_work_header, (ProtocolError,), lambda: [b'{"parts": [2, 3]}']),
        Target("envelope_and_message", fuzz_message, (MessageError,),
               lambda: [join(message_frames(m)) for m in example_messages()]),
    ]
    for cls in SCHEMAS:
        t.append(Target(f"schema_{cls.schema}", functools.partial(fuzz_schema, cls.schema), (MessageError,),
                        functools.partial(schema_seeds, cls.schema)))
    t += [
        Target("ptp_container", fuzz_ptp_container, (PTPFormatError,), ptp_container_seeds),
        Target("ptp_datasets", fuzz_ptp_dataset, (PTPFormatError,), ptp_dataset_seeds),
        Target("eos_events", fuzz_eos_events, (PTPError,), eos_event_seeds),
        Target("ptp_transport", fuzz_ptp_transport, (PTPError,), ptp_transport_seeds),
        Target("mcap_recording", fuzz_mcap, (RecordingError,), mcap_seeds),
        Target("depth_png", fuzz_depth_png, (RecordingError,), depth_png_seeds),
        Target("photo", fuzz_photo, (LandmarkError,), photo_seeds),
        Target("photo_region", fuzz_photo_region, (LandmarkError,), photo_region_seeds),
        Target("capture_folder", fuzz_capture_folder, (), capture_seeds),
        Target("launch_file", fuzz_launch_file, (LaunchError,), launch_seeds),
        Target("calibration_file", fuzz_calibration_file, (CalibrationError,), calibration_seeds),
    ]
    return {x.name: x for x in t}


@functools.lru_cache(maxsize=1)
def targets() -> dict[str, Target]:
    return _targets()


def run_one(target: Target, data: bytes) -> None:
    """The target on one input: its typed error (with a message) is an answer, anything else a bug."""
    try:
        target.fn(data)
    except target.errors as exc:
        if not str(exc).strip():
            raise AssertionError(f"{target.name}: {type(exc).__name__} without a message") from exc


def cleanup() -> None:
    """Close the bus, remove the scratch folder; the next target use starts afresh."""
    if bus.cache_info().currsize:
        bus().close()
    shutil.rmtree(workdir(), ignore_errors=True)
    for cached in (bus, capture_folder, workdir):
        cached.cache_clear()

