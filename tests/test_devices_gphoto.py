"""The gphoto2 camera backend against libgphoto2's own virtual camera.

What is real here: python-gphoto2's PyPI wheel bundles libgphoto2 2.5 with its ``vusb`` port
driver, a virtual USB camera that speaks PTP (it presents itself as model "VC", serial "0.1",
battery 50 %) and serves the JPEG of the folder in ``VCAMERADIR``. So these tests run the whole
backend - the libgphoto2 call layer (autodetect, port and abilities lookup, init, config widgets,
trigger_capture, wait_for_event, file_get) inside libgphoto2's ptp2 camera driver, the pair release
through a barrier, the skew, the store writes - with no camera attached. What is not: real USB
transfers and a real body's timing (the virtual camera answers in microseconds), and a distinct
second body (the virtual camera is one emulated body per process, with one picture tree and one
event queue, so c1 and c2 share one session of it on the same port and each release adds its own
picture). The virtual camera declares its store full at its 26th picture in one process (its
release then fails with libgphoto2 error -1), so each test takes only a few.
"""
from __future__ import annotations

import json
import os
import subprocess

import pytest
import yaml

from tests.runtime_helpers import PY, StationProc, env, fake_graph, make_recording, short_run_dir

pytestmark = pytest.mark.timeout(120)


def _jpeg_with_exif(path, focal_mm=55.0):
    """A real JPEG with EXIF FocalLength (the paper's 55 mm lens)."""
    from PIL import Image

    im = Image.new("RGB", (96, 64), (180, 120, 90))
    exif = Image.Exif()
    exif[0x8769] = {0x920A: focal_mm}
    path.parent.mkdir(parents=True, exist_ok=True)
    im.save(path, exif=exif, quality=90)
    return path.read_bytes()


@pytest.fixture
def virtual_camera(tmp_path, monkeypatch):
    """libgphoto2 sees only its virtual camera (serving one JPEG) for this test; env restored after."""
    import gphoto2  # noqa: F401 - a missing python-gphoto2 must fail this test, not skip it

    from avatarbooth.devices.gphoto import use_virtual_camera

    monkeypatch.setenv("VCAMERADIR", os.environ.get("VCAMERADIR", ""))
    monkeypatch.setenv("IOLIBS", os.environ.get("IOLIBS", ""))
    folder = tmp_path / "vcam"
    jpeg = _jpeg_with_exif(folder / "shot.jpg")
    use_virtual_camera(folder)
    return folder, jpeg


def test_pair_release_downloads_both_jpegs_and_measures_the_skew(virtual_camera):
    from avatarbooth.devices.eos import trigger_skew_ms
    from avatarbooth.devices.gphoto import list_gphoto_cameras
    from avatarbooth.devices.pair import PairRig, camera_specs, open_bodies

    folder, jpeg = virtual_camera
    found = list_gphoto_cameras()
    assert [(c["model"], c["serial"], c["port"], c["battery"], c["firmware"]) for c in found] == [
        ("VC", "0.1", "usb:001,001", "50%", "2.5.11")]
    specs = camera_specs({"cameras": {"c1": {"port": "usb:001,001"}, "c2": {"serial": "0.1", "port": "usb:001,001"}}})
    bodies, warnings = open_bodies(specs)
    # bounds for a loaded CI machine (libgphoto2's virtual camera answers in ~0.1 s when idle; one
    # CI run with the test suite beside other work ran past 5 s)
    rig = PairRig(bodies, object_timeout_s=8.0)
    try:
        for _ in range(4):   # a later capture must not pick up an earlier one's files
            shots = rig.capture(20.0)
            assert shots["c1"].jpeg == jpeg and shots["c2"].jpeg == jpeg
            # released once: with a session per role the two took each other's events and every third
            # capture waited out the 8 s object timeout before releasing again
            assert shots["c1"].timings_ms["attempts"] == shots["c2"].timings_ms["attempts"] == 1
            skew = trigger_skew_ms(shots)
            assert abs(skew["c1_c2"]) < 1000.0   # measured from the two release times, sign = c2 after c1
            for s in shots.values():
                assert {"release", "wait_object", "download", "total", "attempts"} <= set(s.timings_ms)
        meta = rig.metadata()
    finally:
        rig.close()
    assert warnings == []
    assert meta["c1"] == {"backend": "gphoto2", "model": "VC", "serial": "0.1", "port": "usb:001,001",
                          "focal_length_mm": 55.0, "lens": ""}   # focal length from the JPEG's EXIF


def test_two_roles_on_one_real_port_are_refused_with_what_to_do(monkeypatch):
    from avatarbooth.devices.eos import CaptureError
    from avatarbooth.devices.pair import open_gphoto_body

    monkeypatch.delenv("VCAMERADIR", raising=False)   # real hardware: no virtual camera selected
    with pytest.raises(CaptureError, match=r"camera c2: port usb:001,005 is already the other camera's.*"
                                           r"avatarbooth devices"):
        open_gphoto_body(None, "c2", "", "usb:001,005", {"usb:001,005"})


def test_a_camera_not_found_is_named_with_what_libgphoto2_found(virtual_camera):
    from avatarbooth.devices.eos import CaptureError
    from avatarbooth.devices.pair import camera_specs, open_bodies

    with pytest.raises(CaptureError) as err:
        open_bodies(camera_specs({"cameras": {"c1": {"serial": "0.1"}, "c2": {"serial": "2741000123"}}}))
    text = str(err.value)
    assert "camera c2 (serial 2741000123) not found by libgphoto2 (found: Nikon DSC D750 at usb:001,001)" in text
    assert "camera c1" not in text
    with pytest.raises(ValueError, match="cameras.c1.backend is 'usb'"):
        camera_specs({"cameras": {"c1": {"backend": "usb"}}})


def test_devices_lists_the_virtual_camera_with_its_launch_stanza(virtual_camera):
    folder, _ = virtual_camera
    p = subprocess.run([PY, "-m", "avatarbooth.cli", "devices", "--virtual-camera", str(folder), "--json"],
                       env=env(), capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    rep = json.loads(p.stdout)
    cams = [c for c in rep["cameras"] if c["backend"] == "gphoto2"]
    assert len(cams) == 1 and cams[0]["serial"] == "0.1" and cams[0]["port"] == "usb:001,001"
    stanza = yaml.safe_load(rep["camera_stanza"])[0]
    assert stanza["impl"] == "gphoto2"
    assert stanza["params"]["cameras"]["c1"] == {"backend": "gphoto2", "serial": "0.1", "port": "usb:001,001"}


def test_capture_through_the_gphoto2_node_in_the_station(tmp_path, virtual_camera):
    """Real processes and bus: the gphoto2 dslr_trigger on the virtual camera, the stand-in depth sensor."""
    folder, jpeg = virtual_camera
    rec = make_recording(tmp_path / "rec")
    graph = fake_graph(tmp_path)
    doc = yaml.safe_load(graph.read_text())
    for nd in doc["nodes"]:
        if nd["name"] == "dslr_trigger":
            nd.update(impl="gphoto2", restart="never",
                      params={"cameras": {"c1": {"backend": "gphoto2", "port": "usb:001,001"},
                                          "c2": {"backend": "gphoto2", "port": "usb:001,001"}},
                              "calibration": str(rec / "calibration.json"), "virtual_camera_dir": str(folder),
                              "deadline_s": 20})   # generous: a loaded CI machine, not the booth's 10 s
        if nd["name"] == "depth_grabber":
            nd.update(impl="kinect", restart="never", params={"calibration": str(rec / "calibration.json"),
                                                            "background": str(rec / "background.png"), "simulate": str(rec)})
    graph.write_text(yaml.safe_dump(doc))
    st = StationProc(graph, short_run_dir(tmp_path))
    try:
        rep = st.client.request("coordinator", {"cmd": "capture", "subject": "Live Subject"}, timeout_s=20)
        assert "error" not in rep, rep
        row = st.client.wait_terminal([rep["capture_id"]], 60)[0]
        assert row["state"] == "exported", json.dumps(row)  # the failure reason in full
        store = next((tmp_path / "store").glob(f"*{rep['capture_id']}*"))
        assert (store / "c1.jpg").read_bytes() == jpeg and (store / "c2.jpg").read_bytes() == jpeg
        timing = json.loads((store / "dslr_timing.json").read_text())
        assert timing["serials"] == {"c1": "0.1", "c2": "0.1"}
        assert timing["cameras"]["c2"]["focal_length_mm"] == 55.0 and timing["cameras"]["c2"]["backend"] == "gphoto2"
        assert {"c1_c2", "c1", "c2", "depth", "depth_c1"} <= set(timing["trigger_skew_ms"])
        skew = [q for q in row["qa"] if q["check"] == "trigger_skew_ms"]
        assert len(skew) == 1 and skew[0]["value"] == timing["trigger_skew_ms"]
        print("measured trigger skew (ms):", timing["trigger_skew_ms"])
    finally:
        st.stop()


def test_a_pair_with_a_backend_per_camera_releases_both_again_when_one_took_no_picture(virtual_camera):
    """c1 on libgphoto2's virtual camera, c2 a simulated EOS body on the PTP client whose first release
    reports no new picture: the pair is released again (both bodies) and the capture succeeds."""
    from avatarbooth.devices.pair import PairRig, camera_specs, open_bodies
    from avatarbooth.devices.sim_camera import Faults, SimulatedBus, SimulatedEOS

    folder, jpeg = virtual_camera
    eos_jpeg = _jpeg_with_exif(folder.parent / "eos.jpg", focal_mm=50.0)
    body = SimulatedEOS("EOS-C2", eos_jpeg, faults=Faults(missing_object=1))
    specs = camera_specs({"cameras": {"c1": {"backend": "gphoto2", "port": "usb:001,001"},
                                      "c2": {"backend": "ptp", "serial": "EOS-C2"}}})
    bodies, warnings = open_bodies(specs, usb_backend=SimulatedBus([body]), timeout_ms=500)
    rig = PairRig(bodies, object_timeout_s=0.5)
    try:
        shots = rig.capture(8.0)
        meta = rig.metadata()
    finally:
        rig.close()
    assert shots["c1"].jpeg == jpeg and shots["c2"].jpeg == eos_jpeg
    assert shots["c1"].timings_ms["attempts"] == shots["c2"].timings_ms["attempts"] == 2
    assert [op for op, _ in body.log].count("EOS_RemoteReleaseOn") == 2      # the EOS body was released twice
    assert meta["c1"]["backend"] == "gphoto2" and meta["c2"]["backend"] == "ptp"
    assert meta["c2"]["model"] == "Canon EOS 60D" and meta["c2"]["serial"] == "EOS-C2" and meta["c2"]["focal_length_mm"] == 50.0


def test_the_error_codes_and_focal_length_parsing_match_libgphoto2():
    import gphoto2 as gp

    from avatarbooth.devices import gphoto as g

    assert (g.GP_ERROR_CAMERA_BUSY, g.GP_ERROR_NO_SPACE) == (gp.GP_ERROR_CAMERA_BUSY, gp.GP_ERROR_NO_SPACE)
    assert g.GP_ERROR_IO_CODES == {gp.GP_ERROR_IO, gp.GP_ERROR_TIMEOUT, gp.GP_ERROR_IO_READ, gp.GP_ERROR_IO_WRITE,
                                   gp.GP_ERROR_IO_USB_CLEAR_HALT, gp.GP_ERROR_IO_USB_FIND, gp.GP_ERROR_IO_USB_CLAIM}
    assert [g.parse_focal_length_mm(t) for t in ("55", "55 mm", "5500", "", None)] == [55.0, 55.0, 55.0, None, None]
