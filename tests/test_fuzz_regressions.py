"""Inputs that once crashed a decoder (raised something other than its typed error, hung, or made
it allocate gigabytes), each kept as a regression test with the error it must give now."""
from __future__ import annotations

import json
import struct
import time
import zlib

import msgspec
import numpy as np
import pytest

from tests import fuzz_targets as F


@pytest.fixture(scope="module", autouse=True)
def _cleanup():
    yield
    F.cleanup()


def depth_frames(**ref):
    from avatarbooth.messages import DepthFrame

    frames = F.message_frames(DepthFrame(depth=np.zeros((2, 2), np.uint16), background=np.zeros((2, 2), np.uint16), depth_camera={}))
    body = msgspec.msgpack.decode(frames[1])
    body["depth"].update(ref)
    return [frames[0], msgspec.msgpack.encode(body), *frames[2:]]


@pytest.mark.parametrize("shape, nbytes", [([-1, -1], 2), ([0, -5], 0), ([2.5, 2], 8), ([2**64 - 1, 1], 8), ([True, 2], 4),
                                           (None, 8), ([[2], 2], 8)])
def test_array_frame_shapes_that_are_not_non_negative_integers_are_a_message_error(shape, nbytes):
    from avatarbooth.messages import MessageError, decode

    frames = depth_frames(shape=shape)
    frames[2] = b"\0" * nbytes
    for materialize in (True, False):
        with pytest.raises(MessageError, match="DepthFrame.depth"):
            decode(frames, materialize=materialize)


@pytest.mark.parametrize("dtype", [None, 7, "u2, u2", "(2,)u2", "V" + "9" * 30, ["u2"]])
def test_array_frame_dtypes_that_are_not_a_short_dtype_string_are_a_message_error(dtype):
    from avatarbooth.messages import MessageError, decode

    with pytest.raises(MessageError, match="DepthFrame.depth"):
        decode(depth_frames(dtype=dtype))


def test_ptp_strings_that_are_not_utf16_and_bad_event_data_are_ptp_errors():
    from avatarbooth.devices import ptp_codec as pc
    from avatarbooth.devices.eos import CameraSettings
    from avatarbooth.devices.ptp_usb import PTPError

    with pytest.raises(pc.PTPFormatError, match="ObjectInfo: the PTP string at byte 53 is not UTF-16"):
        pc.decode_object_info(b"\0" * 52 + b"\x02\x00\xd8A\x00")   # a lone high surrogate
    assert issubclass(pc.PTPFormatError, PTPError)   # so EOSCamera's `except PTPError` handles a bad dataset
    cam, sim = F.eos_camera()
    sim.event_data = b"\x10\0\0\0\x89\xc1\0\0"        # a record claiming 16 bytes, 8 sent, no terminator
    with pytest.raises(PTPError, match="EOS event record at byte 0"):
        cam.poll_events()
    cam.check(CameraSettings())                        # the camera object is still usable


def bus_input(*commands):
    return F.CMD_SEP.join(bytes([F.BUS_COMMANDS.index(k)]) + F.join(frames) for k, *frames in commands)


@pytest.mark.parametrize("hello", [{"node": "x", "window": "a"}, {"node": "x", "inputs": 5}, {"node": "x", "replica": [1]},
                                   {"node": ["x"]}, {"node": "x", "window": 10**30}, [1], "\"x\""])
def test_hello_with_a_wrong_field_is_nacked_not_a_bus_error(hello):
    from avatarbooth.runtime.protocol import ProtocolError, parse_hello

    b = F.bus()
    logged = b.logged
    F.fuzz_bus(bus_input((b"HELLO", b"w1", json.dumps(hello).encode())))
    assert b.logged == logged   # nothing reached the bus's "bus error" log
    with pytest.raises(ProtocolError, match="HELLO"):
        parse_hello(json.dumps(hello).encode())


def test_heartbeat_stats_that_are_not_an_object_do_not_break_the_workers_request():
    hello = json.dumps({"node": "n"}).encode()
    F.fuzz_bus(bus_input((b"HELLO", b"w1", hello), (b"HB", b"h", b"w1", b"[1, 2]"), (b"HB", b"h", b"w1", b'{"a": [1]}'),
                         (b"CTL", b"c", b"", b'{"cmd": "workers"}')))   # was: TypeError from **[1, 2] in workers_info
    for stats in (b'{"processed": Infinity}', b'{"failed": 1e400}', b'{"processed": 99999999999999999999999}', b'{"busy_s": NaN}'):
        F.fuzz_bus(bus_input((b"HELLO", b"w1", hello), (b"HB", b"h", b"w1", stats)))   # was: OverflowError in publish_heartbeat
    from avatarbooth.runtime.protocol import parse_stats

    assert parse_stats(b'{"processed": Infinity, "failed": 2, "state": "busy", "x": [1]}') == {"failed": 2, "state": "busy"}


@pytest.mark.parametrize("header", [b'{"parts": [-1, 5]}', b'{"parts": [2, "3"]}', b'{"parts": 4}', b"[]", b"\xff"])
def test_work_headers_that_do_not_count_the_frames_are_protocol_errors(header):
    from avatarbooth.runtime.protocol import ProtocolError, parse_work_header

    with pytest.raises(ProtocolError, match="WORK header"):
        parse_work_header(header, 4)


def calibration_with(**cam):
    doc = json.loads(F.calibration_seeds()[0])
    doc["cameras"]["c1"].update(cam)
    return json.dumps(doc).encode()


@pytest.mark.parametrize("data, field", [
    (calibration_with(t=[10**400, 0, 0]), "cameras.c1.t"),        # an int beyond float range
    (calibration_with(image_size=[10**12, 5]), "cameras.c1.image_size"),
    (b"\xff\xfe{}", "not valid JSON"),                              # not UTF-8
    (b"[" * 100_000, "not valid JSON"),                            # nesting deeper than the parser's stack
])
def test_calibration_files_with_impossible_values_are_calibration_errors(data, field):
    from avatarbooth.cameras import CalibrationError

    with pytest.raises(CalibrationError, match=field.replace(".", r"\.")):
        F.fuzz_calibration_file(data)


BILLION_LAUGHS = b"""nodes:
  - name: coordinator
    impl: default
    params: {a: &a [x, x, x, x, x, x, x, x, x], b: &b [*a, *a, *a, *a, *a, *a, *a, *a, *a], c: &c [*b, *b, *b, *b, *b, *b, *b, *b, *b],
             d: &d [*c, *c, *c, *c, *c, *c, *c, *c, *c], e: &e [*d, *d, *d, *d, *d, *d, *d, *d, *d], f: &f [*e, *e, *e, *e, *e, *e, *e, *e, *e],
             g: &g [*f, *f, *f, *f, *f, *f, *f, *f, *f], h: &h [*g, *g, *g, *g, *g, *g, *g, *g, *g], i: [*h, *h, *h, *h, *h, *h, *h, *h, *h]}
"""


@pytest.mark.parametrize("text, field", [
    (b"station: [1]\nnodes: []\n", "station must be a mapping"),
    (b"nodes: []\nendpoints: [tcp]\n", "endpoints must be a mapping"),
    (b"nodes: []\nbus: {heartbeat_s: fast}\n", "bus.heartbeat_s must be a positive number"),
    (b"station: {capture_deadline_s: soon}\nnodes: []\n", "station.capture_deadline_s"),
    (b"station: {out: \"a\\0b\"}\nnodes: []\n", "station.run_dir/out/store"),
    (b"nodes: [{name: dslr_trigger, impl: [player]}]\n", "impl must be a word"),
    (b"nodes: [{name: coordinator, max_restarts: many}]\n", "max_restarts must be a positive integer"),
    (b"nodes: [{name: coordinator, env: [A=1]}]\n", "env must be a mapping"),
    (b"nodes: [{name: coordinator, window: 1.5}]\n", "window must be a positive integer"),
    (b"nodes: []\nstation: {name: \xff\xfe}\n", "not valid YAML"),                     # not UTF-8
    (b"nodes: " + b"[" * 5000 + b"]" * 5000 + b"\n", "not valid YAML"),           # deeper than the parser's stack
])
def test_launch_files_with_a_wrong_field_are_launch_errors(text, field):
    from avatarbooth.launch.launchfile import LaunchError

    with pytest.raises(LaunchError, match=field):
        F.fuzz_launch_file(text)


def test_yaml_aliases_in_params_are_substituted_once_not_nine_to_the_ninth_times():
    from avatarbooth.launch.launchfile import load_launch

    path = F.workdir() / "laughs.yaml"
    path.write_bytes(BILLION_LAUGHS)
    t0 = time.perf_counter()
    station = load_launch(path, run_dir=str(F.workdir() / "run"))
    assert time.perf_counter() - t0 < 5.0       # 9^9 strings would take hours and gigabytes
    assert station.nodes[0].params["i"][0] is station.nodes[0].params["i"][1]


@pytest.mark.parametrize("name, content, reader", [
    ("capture.json", b"\xff\xfe\x00", "read_capture"), ("truth.json", b"{", "read_capture"),
    ("truth.json", b"[1]", "read_capture"), ("capture.json", b"[1]", "stereo_pair_from_folder"),
    ("capture.json", b"\xc3", "stereo_pair_from_folder"),
])
def test_capture_folder_json_that_is_not_an_object_is_a_recording_error(name, content, reader):
    folder, errors = F.capture_folder(), F._capture_errors()
    from avatarbooth.nodes.dslr_trigger import stereo_pair_from_folder
    from avatarbooth.recording import read_capture

    fn = {"read_capture": read_capture, "stereo_pair_from_folder": stereo_pair_from_folder}[reader]
    original = (folder / name).read_bytes()
    (folder / name).write_bytes(content)
    try:
        with pytest.raises(errors[reader], match=name):
            fn(folder)
    finally:
        (folder / name).write_bytes(original)


def png_declaring(width, height, bit_depth=16, colour=0):
    ihdr = struct.pack(">IIBBBBB", width, height, bit_depth, colour, 0, 0, 0)
    chunk = lambda kind, body: struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))  # noqa: E731
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 64)) + chunk(b"IEND", b"")


def jpeg_declaring(width, height):
    import cv2

    data = bytearray(cv2.imencode(".jpg", np.zeros((8, 8, 3), np.uint8))[1].tobytes())
    sof = data.index(b"\xff\xc0")
    struct.pack_into(">HH", data, sof + 5, height, width)
    return bytes(data)


def test_images_declaring_gigapixels_are_refused_before_decoding():
    """A 100-byte file declaring 30000 x 30000 pixels made OpenCV allocate (and fill) gigabytes."""
    from avatarbooth.imagesize import declared_size
    from avatarbooth.nodes.landmark_detector.backends import LandmarkError, decode_image
    from avatarbooth.recording import RecordingError, decode_depth_png

    png, jpeg = png_declaring(30000, 30000), jpeg_declaring(30000, 30000)
    assert declared_size(png) == (30000, 30000) and declared_size(jpeg) == (30000, 30000)
    with pytest.raises(RecordingError, match="declares 30000 × 30000 pixels"):
        decode_depth_png(png, "depth.png")
    with pytest.raises(LandmarkError, match="declares 30000 × 30000 pixels"):
        decode_image(jpeg, "c1.jpg")
    assert declared_size(jpeg_declaring(12, 8)) == (12, 8)


def test_mcap_files_that_are_not_recordings_are_recording_errors():
    from avatarbooth.recording import RecordingError

    seed = F.mcap_seeds()[0]
    for data in (b"", b"\x89MCAP0\r\n" + b"\0" * 40, seed[: len(seed) // 2], seed[:200] + b"\xff" * 64 + seed[264:]):
        with pytest.raises(RecordingError, match="fuzz.mcap"):
            F.fuzz_mcap(data)


def test_a_png_whose_last_chunk_runs_past_the_data_is_refused_before_opencv_loops_on_it():
    """Found by atheris: OpenCV 5's PNG reader allocated without bound (2 GB in 8 s) on this
    6 x 4 16-bit PNG whose IDAT was renamed and whose IEND declares 2 GB past the end of the data
    (the fuzzer's file also had a bad CRC; this one has it fixed, so the length check is what refuses it)."""
    import base64

    from avatarbooth.nodes.landmark_detector.backends import LandmarkError, decode_image
    from avatarbooth.recording import RecordingError, decode_depth_png

    data = base64.b64decode("iVBORw0KGgoAAAANSUhEUgAAAAYAAAAEEAAAAADY/83cAAAAKElMQVQIHQXBAQ2AQAADSuQG+yQioAKRSLtKJtn1ZpLZ+SaZ7H6S"
                            "SX7fSwj47yU8C3oAAABJRU5ErkJggg==")
    with pytest.raises(RecordingError, match="beyond the end of the data"):
        decode_depth_png(data, "depth.png")
    with pytest.raises(LandmarkError, match="beyond the end of the data"):
        decode_image(data, "c1.jpg")
    good = png_declaring(6, 4)
    assert decode_depth_png(good).shape == (4, 6)
    for cut in (len(good) - 1, 30, 12):
        with pytest.raises(RecordingError, match="not a readable PNG"):
            decode_depth_png(good[:cut])


def test_a_control_request_nested_deeper_than_the_json_parser_allows_gets_an_error_reply():
    F.fuzz_bus(bus_input((b"CTL", b"c", b"", b"[" * 100_000)))   # was: RecursionError out of Bus.on_ctl (the bus died)


def test_a_ptp_container_declaring_gigabytes_is_refused_without_allocating_them():
    """Found by the transport target: a data container whose length field said 4 GB made pyusb
    allocate a 4 GB read buffer (7.7 GB peak RSS, 31 s) before the transfer timed out."""
    import resource

    from avatarbooth.devices import ptp_codec as pc
    from avatarbooth.devices.ptp_usb import MAX_CONTAINER_BYTES

    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    header = struct.pack("<IHHI", 0xF000_0000, pc.DATA, pc.OC.EOS_GetEvent, 1)
    with pytest.raises(pc.PTPFormatError, match="container length field 4026531840 is beyond any EOS dataset"):
        F.fuzz_ptp_transport(header + b"x" * 100)
    header = struct.pack("<IHHI", MAX_CONTAINER_BYTES - 1, pc.DATA, pc.OC.EOS_GetEvent, 1)
    with pytest.raises(pc.PTPError, match="of 268435455 bytes received"):   # within the limit: read in bounded chunks, then a timeout
        F.fuzz_ptp_transport(header + b"x" * 100)
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before < 200 * 1024   # kB: well under the 4 GB
