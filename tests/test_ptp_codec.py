"""PTP container codec checked byte for byte against the real EOS 60D USB traces (../shared/data/ptp)."""
from __future__ import annotations

import struct

import pytest

from avatarbooth.devices import ptp_codec as pc
from avatarbooth.devices import ptp_eos as pe
from avatarbooth.devices.ptp_trace import read_packets, read_transactions

TRACES = ["canon-eos60d-debug.log", "canon-eos-60d.debug.log"]


@pytest.fixture(scope="module", params=TRACES)
def trace(request, shared_data):
    path = shared_data / "ptp" / request.param
    if not path.is_file():
        pytest.skip(f"{path} not present")
    return read_transactions(path), read_packets(path)


def test_known_packets_from_the_notes():
    # the 16-byte SetRemoteMode(1) command and the OK response quoted in notes/ptp-canon-eos.md
    assert pc.command(pc.OC.EOS_SetRemoteMode, 2, 1) == bytes.fromhex("10000000010014910200000001000000")
    assert pc.response(pc.RC.OK, 0) == bytes.fromhex("0c0000000300012000000000")
    c = pc.decode_container(bytes.fromhex("10000000010014910200000001000000"))
    assert (c.type, c.code, c.transaction_id, c.params) == (pc.COMMAND, 0x9114, 2, (1,))


def test_every_container_reencodes_byte_for_byte(trace):
    transactions, packets = trace
    n = 0
    for p in packets:
        c = pc.decode_container(p.data)
        assert pc.encode_container(c) == p.data, f"line {p.line}"
        n += 1
    assert n > 150
    # each transaction: response and data phase carry the command's transaction id
    for t in transactions:
        cmd = pc.decode_container(t.command)
        if t.response:
            assert pc.decode_container(t.response).transaction_id == cmd.transaction_id
        if t.data:
            d = pc.decode_container(t.data)
            assert (d.code, d.transaction_id) == (cmd.code, cmd.transaction_id)


def test_session_packets(trace):
    transactions, _ = trace
    codes = [pc.decode_container(t.command).code for t in transactions]
    # libgphoto2's session start: OpenSession, GetDeviceInfo, then SetRemoteMode / SetEventMode (1)
    assert codes[:2] == [pc.OC.OpenSession, pc.OC.GetDeviceInfo]
    first = {c: i for i, c in reversed(list(enumerate(codes)))}
    assert first[pc.OC.EOS_SetRemoteMode] < first[pc.OC.EOS_SetEventMode] < first[pc.OC.EOS_GetEvent]
    for t in transactions:
        cmd = pc.decode_container(t.command)
        if cmd.code == pc.OC.OpenSession:
            assert t.command == pc.command(pc.OC.OpenSession, cmd.transaction_id, 1)
        if cmd.code in (pc.OC.EOS_SetRemoteMode, pc.OC.EOS_SetEventMode):
            assert t.command == pc.command(cmd.code, cmd.transaction_id, *cmd.params)
            assert cmd.params[0] in (0, 1)
        if t.response:
            r = pc.decode_container(t.response)
            assert t.response == pc.response(r.code, r.transaction_id, *r.params)


def test_device_info_roundtrip(trace):
    transactions, _ = trace
    infos = [t for t in transactions if pc.decode_container(t.command).code == pc.OC.GetDeviceInfo]
    assert infos
    for t in infos:
        payload = pc.decode_container(t.data).payload
        info = pc.decode_device_info(payload)
        assert info.model == "Canon EOS 60D" and info.manufacturer == "Canon Inc."
        assert info.supports(pc.OC.EOS_GetEvent) and info.supports(pc.OC.EOS_RemoteRelease)
        assert info.supports(pc.OC.EOS_RemoteReleaseOn) and info.supports(pc.OC.GetPartialObject)
        assert pc.encode_device_info(info) == payload
        assert pc.data(pc.OC.GetDeviceInfo, pc.decode_container(t.data).transaction_id, pc.encode_device_info(info)) == t.data


def test_property_packets(trace):
    """SetDevicePropValueEx (0x9110) data phases: CaptureDestination := 4 (PC) as the station does."""
    transactions, _ = trace
    seen = []
    for t in transactions:
        cmd = pc.decode_container(t.command)
        if cmd.code != pc.OC.EOS_SetDevicePropValueEx:
            continue
        d = pc.decode_container(t.data)
        prop, value = pe.decode_eos_prop_value(d.payload)
        assert pe.encode_eos_prop_value(prop, value) == d.payload
        assert pc.data(cmd.code, cmd.transaction_id, pe.encode_eos_prop_value(prop, value)) == t.data
        seen.append((prop, value, pc.decode_container(t.response).code))
    assert (pc.DPC.CaptureDestination, pc.CAPTUREDEST_PC, pc.RC.OK) in seen


def test_busy_response_in_trace(shared_data):
    path = shared_data / "ptp" / "canon-eos-60d.debug.log"
    if not path.is_file():
        pytest.skip("trace absent")
    busy = [t for t in read_transactions(path) if t.response and pc.decode_container(t.response).code == pc.RC.DeviceBusy]
    assert busy, "the second 60D log holds DeviceBusy (0x2019) answers to SetDevicePropValueEx"
    for t in busy:
        r = pc.decode_container(t.response)
        assert t.response == pc.response(pc.RC.DeviceBusy, r.transaction_id)


def test_event_packets(trace):
    """GetEvent (0x9116) data: records decode and re-encode byte for byte; typed views match."""
    transactions, _ = trace
    n_records, props = 0, {}
    for t in transactions:
        if pc.decode_container(t.command).code != pc.OC.EOS_GetEvent:
            continue
        payload = pc.decode_container(t.data).payload
        records = pe.decode_eos_events(payload)
        assert pe.encode_eos_events(records) == payload
        # typed records rebuilt from their fields give the same bytes
        for r in records:
            if r.type == pc.EC.PropValueChanged:
                assert pe.prop_changed(r.prop, r.value).body == r.body
                props[r.prop] = r.value
            if r.type == pc.EC.AvailListChanged and len(r.body) == 12 + 4 * len(r.values):
                dtype = struct.unpack_from("<I", r.body, 4)[0]
                assert pe.avail_list(r.prop, r.values, dtype).body == r.body
        n_records += len(records)
    assert n_records > 50
    # values the station checks (paper §3.2), as the 60D reported them
    assert props[pc.DPC.ImageFormat] == pe.IMAGE_FORMAT_LARGE_FINE_JPEG
    assert pe.decode_image_format(props[pc.DPC.ImageFormat]) == [{"kind": "jpeg", "size": 0, "compression": 3}]
    assert props[pc.DPC.AutoExposureMode] in (2, 3)  # Av in one session, M in the other


def test_object_info_roundtrip(shared_data):
    path = shared_data / "ptp" / "canon-eos60d-debug.log"
    if not path.is_file():
        pytest.skip("trace absent")
    n = 0
    for t in read_transactions(path):
        if pc.decode_container(t.command).code == pc.OC.GetObjectInfo and t.data:
            payload = pc.decode_container(t.data).payload
            assert pc.encode_object_info(pc.decode_object_info(payload)) == payload
            n += 1
    assert n == 47


def test_object_added_record_layout():
    r = pe.object_added(0x90000123, 0x00010001, 6_543_210, "IMG_0001.JPG", parent=0x90000000)
    back = pe.decode_eos_events(pe.encode_eos_events([r]))[0]
    assert back.object_handle == 0x90000123 and back.object_size == 6_543_210
    assert back.object_format == pc.OFC_EXIF_JPEG and back.object_name == "IMG_0001.JPG"
    raw = pe.encode_eos_events([r])
    assert struct.unpack_from("<I", raw, 0x1C)[0] == 6_543_210  # libgphoto2 PTP_ece_OA_Size
    assert raw[0x28:0x28 + 12] == b"IMG_0001.JPG"               # PTP_ece_OA_Name


def test_bad_input_is_named():
    with pytest.raises(pc.PTPFormatError, match="length field"):
        pc.decode_container(bytes.fromhex("10000000010014910200000001"))
    with pytest.raises(pc.PTPFormatError, match="terminator"):
        pe.decode_eos_events(pe.encode_eos_events([pe.prop_changed(0xD101, 5)])[:-8])


SUMMARIES = ["canon-eos-m50.txt", "canon-eos-r.txt", "canon-eos-r6.txt", "canon-eos5drs.txt", "canon-eos6d.txt",
             "canon-eos7d.txt", "canon-eos5dmark3.txt"]


@pytest.mark.parametrize("name", SUMMARIES)
def test_every_summarised_eos_body_can_be_driven(shared_data, name):
    """The operations each real body lists cover the driver's capture sequence (release, events, download)."""
    from avatarbooth.devices.eos import capture_plan
    from avatarbooth.devices.ptp_trace import read_summary

    path = shared_data / "ptp" / name
    if not path.is_file():
        pytest.skip(f"{path} absent")
    s = read_summary(path)
    assert s["model"].startswith("Canon EOS") and len(s["operations"]) > 50
    plan = capture_plan(s["operations"])
    assert plan["missing"] == [], (s["model"], plan)
    assert plan["release"] == "RemoteReleaseOn/Off" and plan["download"] == "GetPartialObject"
    # (DeviceInfo's EventsSupported lists interrupt events, not the record types of the GetEvent stream)
    assert pc.EC.RequestGetEvent in s["events"] or pc.EC.ObjectAddedEx in s["events"]


def test_capture_plan_names_what_a_body_lacks():
    from avatarbooth.devices.eos import capture_plan

    plan = capture_plan([pc.OC.OpenSession, pc.OC.GetDeviceInfo, pc.OC.EOS_RemoteRelease])
    assert plan["release"] == "RemoteRelease" and "EOS_GetEvent" in plan["missing"]
    assert "GetPartialObject or EOS_GetPartialObject" in plan["missing"]


def test_simulator_answers_the_traced_session_like_the_60d(shared_data):
    """Replay the host side of the 60D trace's session start into the simulated body over pyusb: its
    response containers (and DeviceInfo data) are byte for byte the real camera's."""
    import usb.core

    from avatarbooth.devices.sim_camera import SimulatedBus, SimulatedEOS

    path = shared_data / "ptp" / "canon-eos60d-debug.log"
    if not path.is_file():
        pytest.skip("trace absent")
    transactions = read_transactions(path)
    serial = pc.decode_device_info(pc.decode_container(transactions[1].data).payload).serial_number
    sim = SimulatedEOS(serial)
    sim.props[pc.DPC.CaptureDestination] = 2
    dev = usb.core.find(backend=SimulatedBus([sim]), idVendor=pc.CANON_VENDOR_ID)
    dev.set_configuration()
    compared = set()
    for t in transactions:
        cmd = pc.decode_container(t.command)
        if cmd.code not in (pc.OC.OpenSession, pc.OC.GetDeviceInfo, pc.OC.EOS_SetRemoteMode, pc.OC.EOS_SetEventMode,
                            pc.OC.EOS_SetDevicePropValueEx, pc.OC.EOS_PCHDDCapacity, pc.OC.EOS_RequestDevicePropValue,
                            pc.OC.CloseSession):
            continue
        dev.write(0x02, t.command, 1000)
        if t.data_direction == "out":
            dev.write(0x02, t.data, 1000)
        if t.data_direction == "in":
            assert bytes(dev.read(0x81, 65536, 1000)) == t.data, f"line {t.line}"
        assert bytes(dev.read(0x81, 512, 1000)) == t.response, f"{pc.OC_NAMES.get(cmd.code)} at line {t.line}"
        compared.add(cmd.code)
    assert len(compared) == 8
    assert sim.props[pc.DPC.CaptureDestination] == 2  # the trace ends by setting the card back
