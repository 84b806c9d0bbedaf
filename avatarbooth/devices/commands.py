"""`avatarbooth devices` and `avatarbooth calibrate stereo|background|depth` (paper §3, §3.2).

    avatarbooth devices [--check launch/station.yaml] [--virtual-camera JPEG_DIR] [--recorded-depth F.npz ...] --json
        {"cameras": [{model, serial, battery_percent, bus, address, ...}], "depth": [{kind, name, serial}]}
    avatarbooth calibrate stereo --c1 DIR --c2 DIR --pattern 9x6 --square MM --out calibration.json --json
        [--station-board C1.jpg C2.jpg --board-top-height M] [--no-distortion]
        [--depth-intrinsics auto|kinect2|realsense|kinect|FILE.json] [--serial-c1 S --serial-c2 S]
    avatarbooth calibrate background --calibration calibration.json --device realsense|kinect|orbbec|azure-kinect
        [--recorded FRAME.npz] [--frames 30] [--from-png D1.png ...] [--plate-out background.png] [--distance 1.9] --json
    avatarbooth calibrate depth --calibration calibration.json --device realsense|kinect|kinect2 --json

Station-frame procedure (``calibrate stereo --station-board``): after the chessboard views, stand
the same board vertically on the subject's floor mark, its face through the mark, facing the
cameras, centred left-right, level; measure the height of its top row of inner corners above the
floor (``--board-top-height``, metres); take one photo with each camera at the same time.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path
from avatarbooth.cli import command_error


def _emit(args, obj: dict, text: str) -> None:
    if getattr(args, "json", False):
        print(json.dumps(obj, default=_jsonable))
    else:
        print(text)


def _jsonable(o):
    import numpy as np

    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    return str(o)


# --- devices -----------------------------------------------------------------------------------
def list_cameras(backend=None) -> list[dict]:
    """Canon EOS bodies on USB with model, serial and battery (a PTP session is opened briefly)."""
    from avatarbooth.devices.eos import CaptureError, EOSCamera, find_eos_devices
    from avatarbooth.devices.ptp_usb import PTPError

    out = []
    for dev in find_eos_devices(backend):
        entry = {"vendor_id": f"0x{dev.idVendor:04x}", "product_id": f"0x{dev.idProduct:04x}",
                 "bus": dev.bus, "address": dev.address}
        try:
            cam = EOSCamera(dev, timeout_ms=2000)
            info = cam.open_session()
            from avatarbooth.devices.eos import CameraSettings

            entry.update({"manufacturer": info.manufacturer, "model": info.model, "serial": info.serial_number,
                          "device_version": info.device_version, "battery_percent": cam.battery_percent(),
                          "release": cam.plan["release"], "download": cam.plan["download"],
                          # paper §3.2 settings as the body reports them (read only; CaptureDestination is set at launch)
                          "warnings": [w.split(": ", 1)[-1] for w in cam.check(CameraSettings(capture_to_pc=False))]})
            cam.close()
        except (PTPError, CaptureError, Exception) as exc:  # noqa: BLE001 - report, never crash a listing
            entry["error"] = (f"{exc}; is another program (gphoto2, gvfs, EOS Utility, a running station) "
                              "holding the camera?")
        out.append(entry)
    return out


def cmd_devices(args) -> int:
    from avatarbooth.devices.depth import list_depth_devices

    backend = None
    if args.sim:
        from avatarbooth.nodes.dslr_trigger.ptp import make_backend

        backend = make_backend({"usb_backend": "sim", "sim_recording": args.sim})
    try:
        cameras = [dict(c, backend="ptp") for c in list_cameras(backend)]
    except Exception as exc:  # noqa: BLE001 - e.g. libusb missing: still answer with what we know
        print(f"warning: could not scan USB for cameras: {exc}", file=sys.stderr)
        cameras = []
    from avatarbooth.devices.gphoto import GPhotoMissing, list_gphoto_cameras, use_virtual_camera
    from avatarbooth.devices.listing import camera_stanza, depth_stanza, devices_text, list_recorded_depth

    try:
        if args.virtual_camera:
            use_virtual_camera(args.virtual_camera)
        cameras += list_gphoto_cameras()
    except GPhotoMissing as exc:
        print(f"warning: {exc}", file=sys.stderr)
    depth = list_depth_devices() + list_recorded_depth(args.recorded_depth)
    if args.check:
        from avatarbooth.devices.preflight import missing_devices_in_file

        problems = missing_devices_in_file(args.check, backend)
        _emit(args, {"cameras": cameras, "depth": depth, "missing": problems},
              "\n".join(problems) if problems else f"all devices of {args.check} are present")
        return 1 if problems else 0
    usable = [c for c in cameras if "error" not in c]
    report = {"cameras": cameras, "depth": [dict(d, stanza=depth_stanza(d)) if "error" not in d else d for d in depth],
              "camera_stanza": camera_stanza(usable) if usable else ""}
    _emit(args, report, devices_text(cameras, depth))
    return 0


# --- calibrate stereo ----------------------------------------------------------------------------
#: depth sensors whose frames are resampled into the station's 512x424 depth camera
RESAMPLED = ("realsense", "orbbec", "azure-kinect")

def _depth_camera(choice: str, out: Path):
    """Depth CAM: intrinsics from the sensor's factory values; pose kept from an existing file."""
    from avatarbooth.cameras import Calibration
    from avatarbooth.devices.calibrate import KINECT2_FACTORY, depth_camera_from_factory

    old = Calibration.load(out).depth if out.is_file() else None
    pose = (old.R, old.t) if old is not None else None
    note = ""
    if choice in RESAMPLED + ("kinect", "auto"):
        from avatarbooth.devices.depth import list_depth_devices, open_depth_source

        devs = [d for d in list_depth_devices() if "error" not in d]
        if choice == "auto":
            choice = {"kinect2": "kinect"}.get(devs[0]["kind"], devs[0]["kind"]) if devs else "kinect2"
            if not devs:
                note = "no depth sensor attached: Kinect v2 nominal factory intrinsics written; run `calibrate depth` with the sensor"
        if choice in RESAMPLED + ("kinect",):
            src = open_depth_source(choice)
            try:
                params = src.factory_intrinsics()
                serial = src.serial
            finally:
                src.close()
            if choice in RESAMPLED:  # the frames are resampled to the station's 512x424 Kinect-like camera
                note = f"{choice} {serial}: frames are resampled into the 512x424 depth camera; its own intrinsics were {params}"
                params = KINECT2_FACTORY
            return depth_camera_from_factory(params, pose, serial), note
    if choice == "kinect2":
        return depth_camera_from_factory(KINECT2_FACTORY, pose, old.serial if old else ""), note
    path = Path(choice)
    if not path.is_file():
        raise ValueError(f"--depth-intrinsics {choice}: use auto, kinect2, realsense, kinect, orbbec, azure-kinect or a JSON file "
                         "{image_size, fx, fy, cx, cy, dist}")
    return depth_camera_from_factory(json.loads(path.read_text()), pose, old.serial if old else ""), f"intrinsics from {path}"


def cmd_calibrate_stereo(args) -> int:
    from avatarbooth.devices.calibrate import (CalibrationInputError, calibrate_stereo, pair_images, parse_pattern,
                                               place_in_station, write_calibration)

    try:
        pattern = parse_pattern(args.pattern)
        if args.square <= 0:
            raise CalibrationInputError("--square must be the chessboard square size in millimetres (> 0)")
        square_m = args.square / 1000.0
        pairs = pair_images(args.c1, args.c2)
        res = calibrate_stereo(pairs, pattern, square_m, distortion=not args.no_distortion)
        board = args.station_board or (None, None)
        res = place_in_station(res, Path(board[0]) if board[0] else None, Path(board[1]) if board[1] else None,
                               pattern, square_m, args.board_top_height)
        out = Path(args.out)
        depth, depth_note = _depth_camera(args.depth_intrinsics, out)
        res.cam1.serial, res.cam2.serial = args.serial_c1 or "", args.serial_c2 or ""
        write_calibration(out, res.cam1, res.cam2, depth)
    except (CalibrationInputError, ValueError, OSError, RuntimeError) as exc:
        return command_error(str(exc))
    report = {
        "rms_px": round(res.rms_px, 4), "rms_c1_px": round(res.rms_c1_px, 4), "rms_c2_px": round(res.rms_c2_px, 4),
        "baseline_m": round(res.baseline, 6), "baseline_squares": round(res.baseline / square_m, 4),
        "T_c1_to_c2_squares": [round(v / square_m, 4) for v in res.T],
        "c1": {"K": res.cam1.K, "dist": res.cam1.dist, "center_m": res.cam1.center},
        "c2": {"K": res.cam2.K, "dist": res.cam2.dist, "center_m": res.cam2.center},
        "pairs": len(pairs), "used_pairs": len(res.per_image), "per_image": res.per_image, "rejected": res.rejected,
        "station_frame": res.station_frame, "station_check": res.station_check, "depth": depth_note or "kept",
        "out": str(out),
    }
    text = (f"stereo RMS {res.rms_px:.3f} px (c1 {res.rms_c1_px:.3f}, c2 {res.rms_c2_px:.3f}) over {len(res.per_image)} pairs; "
            f"baseline {res.baseline:.4f} m = {res.baseline / square_m:.3f} squares\n"
            + "".join(f"rejected {r['image']}: {r['reason']}\n" for r in res.rejected)
            + f"station frame: {res.station_frame}\nwrote {out}")
    _emit(args, report, text)
    return 0


# --- calibrate background / depth -----------------------------------------------------------------
def _read_pngs(paths) -> list:
    from avatarbooth.recording import decode_depth_png

    return [decode_depth_png(Path(p).read_bytes(), str(p)) for p in paths]


def cmd_calibrate_background(args) -> int:
    from avatarbooth.cameras import Calibration, CalibrationError
    from avatarbooth.devices.calibrate import CalibrationInputError, calibrate_background, write_calibration
    from avatarbooth.devices.depth import DepthDeviceError, DepthDriverMissing, open_depth_source
    from avatarbooth.recording import RecordingError, encode_depth_png

    try:
        calib = Calibration.load(args.calibration)
        if args.from_png:
            frames = _read_pngs(args.from_png)
        else:
            if not args.device:
                raise CalibrationInputError("give --device realsense|kinect|orbbec|azure-kinect (or --from-png depth frames)")
            src = open_depth_source(args.device, serial=args.serial or "", K_dst=calib.depth.K, recorded=args.recorded or "")
            try:
                frames = [src.grab()[0] for _ in range(args.frames)]
            finally:
                src.close()
        plate, cam, report = calibrate_background(frames, calib.depth, distance_m=args.distance, x_m=args.offset_x)
        write_calibration(args.calibration, depth=cam)
        plate_out = Path(args.plate_out or Path(args.calibration).with_name("background.png"))
        plate_out.write_bytes(encode_depth_png(plate))
    except (CalibrationError, CalibrationInputError, DepthDeviceError, DepthDriverMissing, RecordingError, OSError) as exc:
        return command_error(str(exc))
    report.update({"plate": str(plate_out), "calibration": str(args.calibration), "center_m": cam.center})
    _emit(args, report, f"depth sensor {report['height_m']:.3f} m above the floor, tilt {report['tilt_deg']:+.2f} deg; "
                        f"floor residual {report['floor_residual_mm']:.1f} mm; plate {plate_out}; updated {args.calibration}")
    return 0


def cmd_calibrate_depth(args) -> int:
    from avatarbooth.cameras import CalibrationError
    from avatarbooth.devices.calibrate import CalibrationInputError, write_calibration
    from avatarbooth.devices.depth import DepthDeviceError, DepthDriverMissing

    try:
        cam, note = _depth_camera(args.device, Path(args.calibration))
        write_calibration(args.calibration, depth=cam)
    except (CalibrationError, CalibrationInputError, DepthDeviceError, DepthDriverMissing, ValueError, OSError) as exc:
        return command_error(str(exc))
    _emit(args, {"depth": cam.to_dict(), "note": note, "calibration": str(args.calibration)},
          f"depth intrinsics fx={cam.K[0, 0]:.2f} fy={cam.K[1, 1]:.2f} cx={cam.K[0, 2]:.2f} cy={cam.K[1, 2]:.2f} -> {args.calibration}")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("devices", help="list the capture devices attached (EOS cameras, depth sensors)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--sim", metavar="CAPTURE_DIR", help="list simulated EOS bodies serving this capture's JPEGs")
    p.add_argument("--check", metavar="LAUNCH_FILE", help="check the launch file's device nodes; name every missing device")
    p.add_argument("--virtual-camera", metavar="JPEG_DIR",
                   help="list libgphoto2's virtual camera serving this folder's JPEG (instead of the USB cameras)")
    p.add_argument("--recorded-depth", nargs="+", metavar="FRAME_NPZ",
                   help="list recorded Orbbec / Azure Kinect SDK frames (tools/make_depth_fixtures.py) as sensors")
    p.set_defaults(func=cmd_devices)

    cal = subparsers.add_parser("calibrate", help="calibrate the station: stereo DSLRs, background plate, depth intrinsics")
    sub = cal.add_subparsers(dest="what", metavar="WHAT")
    cal.set_defaults(func=lambda a: (cal.print_help(), 2)[1])

    s = sub.add_parser("stereo", help="chessboard calibration of c1/c2 (Zhang) -> calibration.json")
    s.add_argument("--c1", required=True, help="folder of c1 (top) chessboard images")
    s.add_argument("--c2", required=True, help="folder of c2 (bottom) images; same numbers in the names pair them")
    s.add_argument("--pattern", default="9x6", help="inner corners COLSxROWS (default 9x6)")
    s.add_argument("--square", type=float, required=True, help="square size in millimetres")
    s.add_argument("--out", default="calibration.json", help="calibration.json to write (depth pose kept if present)")
    s.add_argument("--station-board", nargs=2, metavar=("C1_IMAGE", "C2_IMAGE"),
                   help="one c1/c2 image pair of the board stood on the floor mark (defines the station frame)")
    s.add_argument("--board-top-height", type=float, default=1.5, help="height of the station board's top corner row, metres")
    s.add_argument("--no-distortion", action="store_true", help="fit no lens distortion (the paper's 55 mm model)")
    s.add_argument("--depth-intrinsics", default="auto", help="auto | kinect2 | realsense | kinect | FILE.json")
    s.add_argument("--serial-c1", default="", help="serial of the c1 body (written into calibration.json)")
    s.add_argument("--serial-c2", default="", help="serial of the c2 body")
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=cmd_calibrate_stereo)

    b = sub.add_parser("background", help="capture D_bg (median of frames) and the depth sensor's pose from the floor")
    b.add_argument("--calibration", default="calibration.json")
    b.add_argument("--device", choices=["realsense", "kinect", "orbbec", "azure-kinect"])
    b.add_argument("--recorded", metavar="FRAME_NPZ", help="orbbec / azure-kinect: a recorded SDK frame instead of the sensor")
    b.add_argument("--serial", default="")
    b.add_argument("--frames", type=int, default=30)
    b.add_argument("--from-png", nargs="+", metavar="DEPTH_PNG", help="use recorded 16-bit depth PNGs instead of a sensor")
    b.add_argument("--plate-out", help="where to write D_bg (default: background.png beside calibration.json)")
    b.add_argument("--distance", type=float, default=1.9, help="sensor distance from the mark along +z, metres")
    b.add_argument("--offset-x", type=float, default=0.0, help="sensor left-right offset, metres")
    b.add_argument("--json", action="store_true")
    b.set_defaults(func=cmd_calibrate_background)

    d = sub.add_parser("depth", help="write the depth sensor's factory intrinsics into calibration.json")
    d.add_argument("--calibration", default="calibration.json")
    d.add_argument("--device", default="auto", help="auto | realsense | kinect | orbbec | azure-kinect | kinect2 (nominal) | FILE.json")
    d.add_argument("--json", action="store_true")
    d.set_defaults(func=cmd_calibrate_depth)
