"""Message schemas and the wire codec: round trips, zero-copy frames, strict decoding."""
from __future__ import annotations

import numpy as np
import pytest

from avatarbooth import messages as M
from avatarbooth.messages import MessageError, decode, encode, make_envelope


def landmarks_msg(**kw):
    args = dict(points_2d=np.random.rand(2, 68, 2), landmarks_3d=np.random.rand(68, 3), reprojection_px=np.zeros(68),
                best_camera="c1", backend="dlib", crop=np.zeros((40, 30, 3), np.uint8), crop_offset=[10, 20],
                crop_points=np.zeros((68, 2)), calibration={"version": 1}, qa=[{"check": "blur", "ok": True, "value": np.float32(3.5), "limit": 2, "advice": ""}])
    args.update(kw)
    return M.FaceLandmarks(**args)


def test_every_contract_schema_exists_with_a_version():
    for name in ["CaptureRequest", "Trigger", "StereoPair", "DepthFrame", "FaceLandmarks", "FaceShape", "FaceTexture",
                 "BodyShape", "AvatarReady", "CaptureStatus", "StageError", "Heartbeat", "Log"]:
        cls = M.schema_class(name)
        assert cls.schema == name and cls.version >= 1
        assert M.describe_schema(cls)["fields"]


def test_roundtrip_arrays_keep_dtype_shape_values_and_are_writable():
    msg = landmarks_msg()
    assert msg.points_2d.dtype == np.float32   # coerced on construction
    out = M.roundtrip(msg)
    assert out.points_2d.dtype == np.float32 and out.points_2d.shape == (2, 68, 2)
    np.testing.assert_array_equal(out.landmarks_3d, msg.landmarks_3d)
    out.crop[0, 0, 0] = 7          # writable
    assert out.qa[0]["value"] == pytest.approx(3.5)
    assert out.crop_offset == [10, 20]


def test_blobs_and_arrays_travel_as_extra_frames_without_copy():
    jpeg = b"\xff\xd8" + bytes(1_000_000)
    msg = M.StereoPair(c1_jpeg=jpeg, c2_jpeg=b"x", calibration={}, serials={"c1": "A"})
    env = make_envelope(msg, "cap-1", producer="dslr_trigger", overrides={"gender": "female"})
    frames = encode(msg, env)
    assert len(frames) == 4 and frames[2] is jpeg      # the very same object: no copy
    assert len(frames[1]) < 500                         # body holds references, not the payload
    env2, msg2 = decode(frames)
    assert env2.capture_id == "cap-1" and env2.producer == "dslr_trigger" and env2.overrides == {"gender": "female"}
    assert msg2.c1_jpeg == jpeg and msg2.serials == {"c1": "A"}
    depth = np.arange(424 * 512, dtype=np.uint16).reshape(424, 512)
    frames = encode(M.DepthFrame(depth=depth, background=depth, depth_camera={}), make_envelope(M.Trigger(subject="a"), "c"))
    assert np.shares_memory(np.frombuffer(frames[2], np.uint16), depth)


def test_construction_rejects_wrong_shapes_naming_the_field():
    with pytest.raises(MessageError, match="FaceShape.rotation"):
        M.FaceShape(weights={}, rotation=np.zeros(3), translation=np.zeros(3), ipd_mm=63.0)
    with pytest.raises(MessageError, match="c1_jpeg"):
        M.StereoPair(c1_jpeg="not bytes", c2_jpeg=b"", calibration={})
    with pytest.raises(MessageError, match="differ in shape"):
        M.DepthFrame(depth=np.zeros((4, 5), np.uint16), background=np.zeros((4, 6), np.uint16), depth_camera={})


def frames_of(msg, cid="c"):
    return [bytes(f) for f in encode(msg, make_envelope(msg, cid))]


@pytest.mark.parametrize("mutate, match", [
    (lambda f: [b"garbage bytes"], "truncated message"),
    (lambda f: [b"\x00\x01garbage", f[1]], "bad envelope"),
    (lambda f: f[:-1], "truncated"),
    (lambda f: f[:2] + [f[2][:-8]] + f[3:], "truncated"),
    (lambda f: [f[0], b"\xc1\xc1", *f[2:]], "not msgpack"),
])
def test_strict_decoding_of_garbage_and_truncation(mutate, match):
    with pytest.raises(MessageError, match=match):
        decode(mutate(frames_of(landmarks_msg())))


def test_version_and_schema_mismatch_are_named():
    import msgspec
    msg = M.FaceShape(weights={"a": 1.0}, rotation=np.eye(3), translation=np.zeros(3), ipd_mm=63.0)
    frames = frames_of(msg)
    env = msgspec.msgpack.decode(frames[0])
    env["version"] = 99
    with pytest.raises(MessageError, match="version mismatch.*v99.*v1"):
        decode([msgspec.msgpack.encode(env), *frames[1:]])
    env["version"], env["schema"] = 1, "NoSuchThing"
    with pytest.raises(MessageError, match="unknown schema 'NoSuchThing'"):
        decode([msgspec.msgpack.encode(env), *frames[1:]])


def test_wrong_field_types_and_dtypes_are_named():
    import msgspec
    frames = frames_of(M.FaceShape(weights={"a": 1.0}, rotation=np.eye(3), translation=np.zeros(3), ipd_mm=63.0))
    body = msgspec.msgpack.decode(frames[1])
    body["ipd_mm"] = "wide"
    with pytest.raises(MessageError, match="ipd_mm"):
        decode([frames[0], msgspec.msgpack.encode(body), *frames[2:]])
    body = msgspec.msgpack.decode(frames[1])
    body["rotation"]["dtype"] = "<f4"
    with pytest.raises(MessageError, match="rotation.*float64"):
        decode([frames[0], msgspec.msgpack.encode(body), *frames[2:]])
    body = msgspec.msgpack.decode(frames[1])
    del body["weights"]
    with pytest.raises(MessageError, match="weights"):
        decode([frames[0], msgspec.msgpack.encode(body), *frames[2:]])


def test_bus_side_validation_without_materializing():
    frames = frames_of(landmarks_msg())
    env, msg = decode(frames, materialize=False)
    assert env.schema == "FaceLandmarks" and msg is None
    with pytest.raises(MessageError):
        decode(frames[:-1], materialize=False)


def test_overrides_validation():
    assert M.validate_overrides({"gender": "female", "generic_face": True}) == {"gender": "female", "generic_face": True}
    with pytest.raises(MessageError, match="gender"):
        M.validate_overrides({"gender": "x"})
    with pytest.raises(MessageError, match="unknown override"):
        M.validate_overrides({"hat": 1})


def test_to_builtins_summarises_large_payloads():
    d = M.StereoPair(c1_jpeg=b"abc", c2_jpeg=b"", calibration={}).to_builtins()
    assert d["c1_jpeg"] == {"bytes": 3}


def test_registered_migrations_upgrade_old_versions(monkeypatch):
    import msgspec

    from avatarbooth.messages import codec

    msg = M.FaceShape(weights={"a": 1.0}, rotation=np.eye(3), translation=np.zeros(3), ipd_mm=63.0)
    frames = frames_of(msg)
    env = msgspec.msgpack.decode(frames[0])
    env["version"] = 0
    body = msgspec.msgpack.decode(frames[1])
    body["ipd_cm"] = body.pop("ipd_mm") / 10      # what a v0 might have held
    old = [msgspec.msgpack.encode(env), msgspec.msgpack.encode(body), *frames[2:]]
    with pytest.raises(MessageError, match="version mismatch"):
        decode(old)
    monkeypatch.setitem(codec.MIGRATIONS, ("FaceShape", 0), lambda b: {**{k: v for k, v in b.items() if k != "ipd_cm"}, "ipd_mm": b["ipd_cm"] * 10})
    assert decode(old)[1].ipd_mm == pytest.approx(63.0)


def test_a_v1_face_landmarks_recording_replays_as_v2():
    """FaceLandmarks v1 (backend and view angles in timings_ms, pupils in faces) from a committed
    recording is upgraded on decode to v2's typed fields."""
    from pathlib import Path

    from avatarbooth.runtime.mcaprec import read_recording

    path = Path(__file__).parent / "fixtures" / "face_landmarks_v1.mcap"
    (_, env_dict, frames), = list(read_recording(path))
    assert env_dict["version"] == 1
    env, msg = decode(frames)
    assert env.version == 1 and msg.version == 2
    assert msg.backend == "dlib"
    assert msg.pupils is not None and len(msg.pupils.points_3d) == 2
    ipd = 1000 * np.linalg.norm(np.subtract(*msg.pupils.points_3d))
    assert msg.pupils.ipd_mm == pytest.approx(ipd, abs=1e-2) and 50 < ipd < 75
    assert set(msg.pupils.points_2d) == {"c1", "c2"}
    assert set(msg.view_angles_deg) == {"c1", "c2"} and set(msg.head_pose_deg) == {"yaw", "pitch", "roll"}
    assert "pupils" not in msg.faces and "backend" not in msg.timings_ms
    assert msg.timings_ms == {"decode": 1.0}
    # and it is a valid v2 message: it round-trips through today's codec
    again = M.roundtrip(msg)
    assert again.backend == "dlib" and again.pupils.points_3d == msg.pupils.points_3d


def test_a_v1_body_that_is_malformed_is_named_not_crashed():
    body = {"timings_ms": "not a map", "faces": ["x"]}
    from avatarbooth.messages.migrations import face_landmarks_v1_to_v2

    out = face_landmarks_v1_to_v2(dict(body))
    assert out["backend"] == "" and out["faces"] == ["x"]


def test_blob_views_read_the_received_frames_without_a_copy():
    """``decode(..., blob_views=True)`` hands a blob out as a read-only view of its frame (the
    landmark detector reads JPEGs so); by default it is ``bytes`` of its own."""
    import zmq

    from avatarbooth.messages import StereoPair, decode, encode, make_envelope

    jpeg = bytes(range(256)) * 64
    msg = StereoPair(c1_jpeg=jpeg, c2_jpeg=b"\xff\xd8\xff\xd9", calibration={}, serials={}, captured_at="")
    frames = [zmq.Frame(bytes(f)) for f in encode(msg, make_envelope(msg, "cap-1"))]
    _, copied = decode(frames)
    assert isinstance(copied.c1_jpeg, bytes) and copied.c1_jpeg == jpeg
    _, viewed = decode(frames, blob_views=True)
    assert isinstance(viewed.c1_jpeg, memoryview) and viewed.c1_jpeg.readonly
    assert viewed.c1_jpeg == jpeg and bytes(viewed.c2_jpeg) == b"\xff\xd8\xff\xd9"
    frame = next(f for f in frames if len(f.buffer) == len(jpeg))
    assert np.shares_memory(np.frombuffer(viewed.c1_jpeg, np.uint8), np.frombuffer(frame.buffer, np.uint8))


def test_array_views_read_large_arrays_in_their_frames_and_copy_small_ones():
    """``decode(..., array_views=True)`` hands a large array out as a read-only view of its frame
    (the texture builder, body and face fitters read the 21 MB face crop so); a small one, and
    every array by default, is a writable copy of its own."""
    import zmq

    from avatarbooth.messages import DepthFrame, decode, encode, make_envelope

    depth = np.arange(256 * 256, dtype=np.uint16).reshape(256, 256)        # 128 KB: a view
    msg = DepthFrame(depth=depth, background=depth.copy(), depth_camera={"fx": 1.0})
    frames = [zmq.Frame(bytes(f)) for f in encode(msg, make_envelope(msg, "cap-1"))]
    _, copied = decode(frames)
    assert copied.depth.flags.writeable and np.array_equal(copied.depth, depth)
    _, viewed = decode(frames, array_views=True)
    assert not viewed.depth.flags.writeable and np.array_equal(viewed.depth, depth)
    frame = next(f for f in frames if len(f.buffer) == depth.nbytes)
    assert np.shares_memory(viewed.depth, np.frombuffer(frame.buffer, np.uint8))
    with pytest.raises(ValueError, match="read-only"):
        viewed.depth[0, 0] = 1
    small = DepthFrame(depth=depth[:8, :8].copy(), background=depth[:8, :8].copy(), depth_camera={})
    _, tiny = decode([zmq.Frame(bytes(f)) for f in encode(small, make_envelope(small, "cap-2"))], array_views=True)
    assert tiny.depth.flags.writeable      # under ARRAY_VIEW_MIN_BYTES: copied
