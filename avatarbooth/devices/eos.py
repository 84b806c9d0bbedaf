"""Canon EOS remote capture over PTP and the synchronised stereo pair c1/c2 (paper §3, §3.2).

Session start (as libgphoto2's ``camera_prepare_canon_eos_capture`` does, and the EOS 60D traces
show): OpenSession, GetDeviceInfo, SetRemoteMode(1), SetEventMode(1), drain GetEvent (which
reports every property value), then CaptureDestination := 4 (host RAM) with PCHDDCapacity, and
the checks of paper §3.2: large fine JPEG, manual focus, fixed white balance, manual exposure
(fixed shutter, aperture, ISO); battery level read. Differences are warnings, not errors.

Capture (one thread per camera, released together through a barrier): RemoteReleaseOn(3, 1) /
RemoteReleaseOff(3) where the body has them, else RemoteRelease (0x910F); poll GetEvent for
ObjectAddedEx / RequestObjectTransfer; GetPartialObject in chunks; TransferComplete. Every step is
timed. Recovery within the capture deadline: DeviceBusy -> retry the operation after a short
pause; a missing object event -> release the pair again; a cut transfer -> re-request the chunk;
a camera gone from the bus -> find it again by serial and reopen the session. When the deadline
passes the capture fails with :class:`CaptureError` naming the camera and what to check.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

from avatarbooth.devices import ptp_codec as pc
from avatarbooth.devices import ptp_eos as pe
from avatarbooth.devices.ptp_usb import PTPError, PTPResponseError, PTPTimeout, PTPUSBTransport

#: AutoExposureMode (0xD105) values (libgphoto2 table): 3 = Manual
AE_MANUAL = 3
#: FocusMode (0xD108): 3 = MF on EOS bodies (libgphoto2 canon_eos_focusmode)
FOCUS_MANUAL = 3
#: WhiteBalance (0xD109): 0 = Auto; anything else is a fixed preset or a colour temperature
WB_AUTO = 0
#: Aperture (0xD101) / ShutterSpeed (0xD102) / ISO (0xD103): 0x00 = auto, 0xFF/0x0C = bulb/auto
_AUTO_VALUES = {pc.DPC.ShutterSpeed: {0x00, 0x0C}, pc.DPC.Aperture: {0x00, 0xFF}, pc.DPC.ISOSpeed: {0x00}}

BUSY_CODES = {pc.RC.DeviceBusy, pc.RC.CANON_ObjectNotReady}


def capture_plan(operations) -> dict:
    """How this driver captures on a body with these PTP operations, and what it lacks.

    Returns {"release": "RemoteReleaseOn/Off" | "RemoteRelease" | None, "download":
    "GetPartialObject" | "EOS_GetPartialObject" | None, "missing": [names]}.
    """
    ops = set(operations)
    need = [pc.OC.OpenSession, pc.OC.GetDeviceInfo, pc.OC.EOS_SetRemoteMode, pc.OC.EOS_SetEventMode,
            pc.OC.EOS_GetEvent, pc.OC.EOS_SetDevicePropValueEx, pc.OC.EOS_TransferComplete]
    missing = [pc.OC_NAMES[o] for o in need if o not in ops]
    release = ("RemoteReleaseOn/Off" if {pc.OC.EOS_RemoteReleaseOn, pc.OC.EOS_RemoteReleaseOff} <= ops
               else "RemoteRelease" if pc.OC.EOS_RemoteRelease in ops else None)
    download = ("GetPartialObject" if pc.OC.GetPartialObject in ops
                else "EOS_GetPartialObject" if pc.OC.EOS_GetPartialObject in ops else None)
    if release is None:
        missing.append("EOS_RemoteRelease or EOS_RemoteReleaseOn/Off")
    if download is None:
        missing.append("GetPartialObject or EOS_GetPartialObject")
    return {"release": release, "download": download, "missing": missing}


class CaptureError(RuntimeError):
    """A capture failed; the message names the camera and what the operator should check."""


@dataclass
class CameraSettings:
    """What the station wants of each DSLR (paper §3.2); values are EOS property values."""

    capture_to_pc: bool = True
    image_format: bytes = pe.IMAGE_FORMAT_LARGE_FINE_JPEG
    focus_manual: bool = True
    fixed_wb: bool = True
    manual_exposure: bool = True
    aperture: int | None = None       # EOS code, e.g. 0x40 = f/8; None = keep the body's
    shutter: int | None = None        # EOS code, e.g. 0x6D = 1/125 s
    iso: int | None = None            # EOS code, e.g. 0x48 = ISO 100
    white_balance: int | None = None  # EOS code; None = keep (but it must not be auto)
    min_battery_percent: int = 30


@dataclass
class CameraInfo:
    """What ``avatarbooth devices`` reports of one body."""

    model: str
    serial: str
    manufacturer: str = "Canon Inc."
    device_version: str = ""
    bus: int | None = None
    address: int | None = None
    usb_product_id: int | None = None
    battery_percent: int | None = None
    role: str = ""

    def to_dict(self) -> dict:
        return {k: v for k, v in self.__dict__.items()}


def find_eos_devices(backend=None) -> list:
    """pyusb devices of Canon (0x04A9) whose device or interface class is still image (6)."""
    import usb.core
    import usb.util

    def is_ptp(dev) -> bool:
        if dev.bDeviceClass == pc.USB_CLASS_STILL_IMAGE:
            return True
        try:
            for cfg in dev:
                if usb.util.find_descriptor(cfg, bInterfaceClass=pc.USB_CLASS_STILL_IMAGE) is not None:
                    return True
        except Exception:  # noqa: BLE001
            return False
        return False

    try:
        return list(usb.core.find(find_all=True, idVendor=pc.CANON_VENDOR_ID, custom_match=is_ptp, backend=backend))
    except usb.core.NoBackendError:
        return []


class EOSCamera:
    """One EOS body in a PTP session. ``role`` is "c1" or "c2" (for messages)."""

    def __init__(self, device, role: str = "", timeout_ms: int = 3000):
        self.role = role
        self.device = device
        self.transport = PTPUSBTransport(device, timeout_ms=timeout_ms)
        self.info: pc.DeviceInfo | None = None
        self.props: dict[int, int | bytes] = {}
        self.avail: dict[int, list[int]] = {}
        self.pending_objects: list[pe.EventRecord] = []
        self.warnings: list[str] = []
        self.timings_ms: dict[str, float] = {}
        self.chunk_size = 1 << 20

    @property
    def serial(self) -> str:
        return self.info.serial_number if self.info else ""

    @property
    def label(self) -> str:
        model = self.info.model if self.info else "camera"
        return f"camera {self.role or '?'} ({model}, serial {self.serial or '?'})"

    # -- PTP helpers --------------------------------------------------------------------------
    def _tx(self, op, params=(), data_out=None, data_in=False, busy_deadline: float | None = None):
        """A transaction that retries DeviceBusy until ``busy_deadline`` (monotonic seconds)."""
        delay = 0.01
        while True:
            try:
                return self.transport.transaction(op, tuple(params), data_out, data_in)
            except PTPResponseError as exc:
                if exc.code in BUSY_CODES and busy_deadline is not None and time.monotonic() + delay < busy_deadline:
                    self.timings_ms["busy_retries"] = self.timings_ms.get("busy_retries", 0) + 1
                    time.sleep(delay)
                    delay = min(delay * 2, 0.2)
                    continue
                raise

    def poll_events(self) -> list[pe.EventRecord]:
        """One GetEvent: update cached properties, queue new objects; returns the records."""
        res = self._tx(pc.OC.EOS_GetEvent, data_in=True, busy_deadline=time.monotonic() + 1.0)
        records = pe.decode_eos_events(res.data) if res.data else []
        for r in records:
            if r.type == pc.EC.PropValueChanged and r.prop is not None:
                self.props[r.prop] = r.value
            elif r.type == pc.EC.AvailListChanged and r.prop is not None:
                self.avail[r.prop] = r.values or []
            elif r.type in (pc.EC.ObjectAddedEx, pc.EC.RequestObjectTransfer):
                self.pending_objects.append(r)
        return records

    def drain_events(self, max_polls: int = 20) -> None:
        for _ in range(max_polls):
            if not self.poll_events():
                return

    def set_prop(self, prop: int, value: int | bytes, deadline: float) -> None:
        self._tx(pc.OC.EOS_SetDevicePropValueEx, data_out=pe.encode_eos_prop_value(prop, value), busy_deadline=deadline)

    # -- session ------------------------------------------------------------------------------
    def open_session(self, session_id: int = 1) -> pc.DeviceInfo:
        t0 = time.perf_counter()
        try:
            self.transport.transaction(pc.OC.OpenSession, (session_id,))
        except PTPResponseError as exc:
            if exc.code != pc.RC.SessionAlreadyOpened:
                raise
        self.info = pc.decode_device_info(self.transport.transaction(pc.OC.GetDeviceInfo, data_in=True).data)
        plan = capture_plan(self.info.operations)
        if plan["missing"]:
            raise CaptureError(f"{self.label} cannot be driven for remote capture (it lacks {', '.join(plan['missing'])}); "
                               "use a Canon EOS body with PC remote shooting")
        self.plan = plan
        deadline = time.monotonic() + 5
        self._tx(pc.OC.EOS_SetRemoteMode, (1,), busy_deadline=deadline)
        self._tx(pc.OC.EOS_SetEventMode, (1,), busy_deadline=deadline)
        self.drain_events()
        self.timings_ms["open_session"] = (time.perf_counter() - t0) * 1e3
        return self.info

    def configure(self, settings: CameraSettings, deadline_s: float = 10.0) -> list[str]:
        """Set and check the fixed settings of paper §3.2; return (and keep) the warnings."""
        deadline = time.monotonic() + deadline_s
        warn: list[str] = []

        def try_set(prop, value, what):
            try:
                self.set_prop(prop, value, deadline)
            except PTPError as exc:
                warn.append(f"{self.label}: could not set {what}: {exc}")

        if settings.capture_to_pc and self.props.get(pc.DPC.CaptureDestination) != pc.CAPTUREDEST_PC:
            try_set(pc.DPC.CaptureDestination, pc.CAPTUREDEST_PC, "capture to the computer")
            try:  # tell the camera the host has room (libgphoto2 does the same)
                self._tx(pc.OC.EOS_PCHDDCapacity, (0x04FFFFFF, 0x1000, 1), busy_deadline=deadline)
            except PTPError as exc:
                warn.append(f"{self.label}: PCHDDCapacity refused: {exc}")
        if self.props.get(pc.DPC.ImageFormat) != settings.image_format:
            try_set(pc.DPC.ImageFormat, settings.image_format, "large fine JPEG")
        for prop, value, what in ((pc.DPC.Aperture, settings.aperture, "aperture"),
                                  (pc.DPC.ShutterSpeed, settings.shutter, "shutter speed"),
                                  (pc.DPC.ISOSpeed, settings.iso, "ISO"),
                                  (pc.DPC.WhiteBalance, settings.white_balance, "white balance")):
            if value is not None and self.props.get(prop) != value:
                try_set(prop, value, what)
        self.drain_events()
        warn += self.check(settings)
        self.warnings = warn
        return warn

    def check(self, settings: CameraSettings) -> list[str]:
        """Compare the reported properties with what paper §3.2 fixes; one warning per difference."""
        p, out = self.props, []
        if settings.capture_to_pc and p.get(pc.DPC.CaptureDestination) != pc.CAPTUREDEST_PC:
            out.append(f"{self.label}: pictures are not sent to the computer (CaptureDestination={p.get(pc.DPC.CaptureDestination)})")
        fmt = p.get(pc.DPC.ImageFormat)
        if fmt is not None and fmt != settings.image_format:
            try:
                desc = pe.decode_image_format(fmt)
            except pc.PTPFormatError:
                desc = fmt
            out.append(f"{self.label}: image quality is {desc}, not a single large fine JPEG; set it on the camera")
        if settings.focus_manual and p.get(pc.DPC.FocusMode, FOCUS_MANUAL) != FOCUS_MANUAL:
            out.append(f"{self.label}: autofocus is on; set the lens switch to MF")
        if settings.manual_exposure and p.get(pc.DPC.AutoExposureMode, AE_MANUAL) != AE_MANUAL:
            out.append(f"{self.label}: exposure mode is {p.get(pc.DPC.AutoExposureMode)}, not M; turn the mode dial to M")
        for prop, what in ((pc.DPC.Aperture, "aperture"), (pc.DPC.ShutterSpeed, "shutter speed"), (pc.DPC.ISOSpeed, "ISO")):
            if settings.manual_exposure and p.get(prop) in _AUTO_VALUES[prop]:
                out.append(f"{self.label}: {what} is automatic; fix it")
        if settings.fixed_wb and p.get(pc.DPC.WhiteBalance, 1) == WB_AUTO:
            out.append(f"{self.label}: white balance is auto; set a fixed preset or colour temperature")
        batt = self.battery_percent()
        if batt is not None and batt < settings.min_battery_percent:
            out.append(f"{self.label}: battery at {batt}%; charge or replace it")
        return out

    def battery_percent(self) -> int | None:
        """Standard PTP BatteryLevel (0x5001), percent on EOS bodies; None if not readable."""
        try:
            res = self.transport.transaction(pc.OC.GetDevicePropValue, (pc.BATTERY_LEVEL,), data_in=True)
        except PTPError:
            return None
        return res.data[0] if res.data else None

    def close(self) -> None:
        try:
            self.transport.transaction(pc.OC.EOS_SetEventMode, (0,), check=False)
            self.transport.transaction(pc.OC.EOS_SetRemoteMode, (0,), check=False)
            self.transport.transaction(pc.OC.CloseSession, check=False)
        except PTPError:
            pass
        self.transport.close()

    # -- capture steps --------------------------------------------------------------------------
    def release(self, deadline: float) -> float:
        """Press the shutter; returns the perf_counter time the release command went out."""
        self.pending_objects.clear()
        t = time.perf_counter()
        if self.plan["release"] == "RemoteReleaseOn/Off":
            self._tx(pc.OC.EOS_RemoteReleaseOn, (3, 1), busy_deadline=deadline)  # full press, no AF
            self._tx(pc.OC.EOS_RemoteReleaseOff, (3,), busy_deadline=deadline)
        else:
            res = self._tx(pc.OC.EOS_RemoteRelease, busy_deadline=deadline)
            if res.params and res.params[0] not in (0,):
                raise CaptureError(f"{self.label} refused to release (code {res.params[0]}): "
                                   "check the lens cap, that the lens is in MF and the card/buffer is not full")
        return t

    def wait_object(self, timeout_s: float, poll_s: float = 0.02) -> pe.EventRecord | None:
        """Poll GetEvent until a new object (ObjectAddedEx / RequestObjectTransfer) or timeout."""
        end = time.monotonic() + timeout_s
        while True:
            if self.pending_objects:
                return self.pending_objects.pop(0)
            self.poll_events()
            if self.pending_objects:
                return self.pending_objects.pop(0)
            if time.monotonic() >= end:
                return None
            time.sleep(poll_s)

    def download(self, obj: pe.EventRecord, deadline: float, max_chunk_retries: int = 3) -> bytes:
        """GetPartialObject chunks (Canon 0x9107 when supported, else 0x101B), then TransferComplete."""
        handle, size = obj.object_handle, obj.object_size or 0
        # libgphoto2's EOS capture path uses the standard GetPartialObject; the Canon one is the fallback
        op = pc.OC.GetPartialObject if self.plan["download"] == "GetPartialObject" else pc.OC.EOS_GetPartialObject
        out = bytearray()
        retries = 0
        while len(out) < size:
            want = min(self.chunk_size, size - len(out))
            try:
                res = self._tx(op, (handle, len(out), want), data_in=True, busy_deadline=deadline)
            except PTPTimeout:
                retries += 1
                self.timings_ms["chunk_retries"] = self.timings_ms.get("chunk_retries", 0) + 1
                if retries > max_chunk_retries or time.monotonic() > deadline:
                    raise
                continue
            if len(res.data) != want:
                retries += 1
                self.timings_ms["chunk_retries"] = self.timings_ms.get("chunk_retries", 0) + 1
                if retries > max_chunk_retries or time.monotonic() > deadline:
                    raise PTPTimeout(f"short transfer: {len(res.data)} of {want} bytes at offset {len(out)}")
                continue
            out += res.data
        self._tx(pc.OC.EOS_TransferComplete, (handle,), busy_deadline=deadline)
        return bytes(out)


@dataclass
class CameraShot:
    role: str
    serial: str
    jpeg: bytes
    released_at: float          # perf_counter seconds when the release command went out
    released_wall: float        # time.time() of the same moment
    timings_ms: dict = field(default_factory=dict)
    name: str = ""


class StereoRig:
    """The two EOS bodies of the station, assigned to c1 (top) and c2 (bottom) by serial.

    Args:
        serials: {"c1": serial, "c2": serial} from the station configuration; "" / missing = take
            the bodies found in bus order (only acceptable for a first setup; warned).
        backend: a pyusb backend (None = the system's libusb); the tests pass the simulator.
    """

    ROLES = ("c1", "c2")

    def __init__(self, serials: dict | None = None, settings: CameraSettings | None = None, backend=None,
                 timeout_ms: int = 3000, object_timeout_s: float = 3.0):
        self.serials = {k: str(v) for k, v in (serials or {}).items() if v}
        self.settings = settings or CameraSettings()
        self.backend = backend
        self.timeout_ms = timeout_ms
        self.object_timeout_s = object_timeout_s
        self.cameras: dict[str, EOSCamera] = {}
        self.warnings: list[str] = []

    # -- discovery ---------------------------------------------------------------------------
    def _open_all(self) -> dict[str, EOSCamera]:
        found: dict[str, EOSCamera] = {}
        self.open_errors: list[str] = []
        for dev in find_eos_devices(self.backend):
            try:
                cam = EOSCamera(dev, timeout_ms=self.timeout_ms)
                cam.open_session()
            except (PTPError, CaptureError) as exc:
                self.open_errors.append(f"a Canon device at USB bus {dev.bus} address {dev.address} could not be opened: {exc}")
                continue
            found[cam.serial] = cam
        return found

    def missing_message(self, roles) -> str:
        parts = []
        for r in roles:
            s = self.serials.get(r)
            parts.append(f"camera {r}{f' (serial {s})' if s else ''} not found on USB: check that it is switched on, "
                         "its USB cable is plugged in and no other program (gphoto2, EOS Utility) holds it")
        return "; ".join(parts)

    def open(self, configure: bool = True) -> list[str]:
        """Find and assign both cameras, open their sessions, set/check §3.2 settings; return warnings."""
        by_serial = self._open_all()
        cams: dict[str, EOSCamera] = {}
        warnings: list[str] = []
        if self.serials:
            for role in self.ROLES:
                if self.serials.get(role) in by_serial:
                    cams[role] = by_serial.pop(self.serials[role])
        else:
            for role, serial in zip(self.ROLES, sorted(by_serial)):
                cams[role] = by_serial.pop(serial)
            if cams:
                warnings.append("no camera serials in the station configuration: c1/c2 assigned by serial order "
                                f"({', '.join(f'{r}={c.serial}' for r, c in cams.items())}); put them in the launch file")
        for cam in by_serial.values():
            cam.close()
        missing = [r for r in self.ROLES if r not in cams]
        if missing:
            for c in cams.values():
                c.close()
            extra = ""
            if self.serials and by_serial:
                extra = f" (found other EOS bodies with serials {', '.join(sorted(by_serial))}; fix the serials in the launch file)"
            raise CaptureError("; ".join([self.missing_message(missing) + extra] + getattr(self, "open_errors", [])))
        for role, cam in cams.items():
            cam.role = role
            if configure:
                warnings += cam.configure(self.settings)
        self.cameras = cams
        self.warnings = warnings
        return warnings

    def _reconnect(self, role: str, deadline: float) -> EOSCamera:
        """Find the body of ``role`` again by serial (after it dropped off the bus) and reopen it."""
        serial = self.cameras[role].serial
        try:
            self.cameras[role].transport.close()
        except Exception:  # noqa: BLE001
            pass
        in_use = {(c.device.bus, c.device.address) for r, c in self.cameras.items() if r != role}
        while time.monotonic() < deadline:
            for dev in find_eos_devices(self.backend):
                if (dev.bus, dev.address) in in_use:
                    continue  # the other camera: never touch its session
                try:
                    cam = EOSCamera(dev, role=role, timeout_ms=self.timeout_ms)
                    cam.open_session()
                except (PTPError, CaptureError):
                    continue
                if cam.serial == serial:
                    cam.configure(self.settings, deadline_s=max(0.5, deadline - time.monotonic()))
                    self.cameras[role] = cam
                    return cam
                cam.close()
            time.sleep(0.1)
        raise CaptureError(f"camera {role} (serial {serial}) not responding: it dropped off USB; "
                           "check its USB cable, power and battery")

    # -- capture -----------------------------------------------------------------------------
    def capture(self, deadline_s: float = 10.0) -> dict[str, CameraShot]:
        """Release both cameras together and download both JPEGs, retrying within ``deadline_s``
        (the pair release of ``pair.PairRig``: one thread per body through a barrier; no new
        picture -> both released again; DeviceBusy retried; a body off the bus found again)."""
        from avatarbooth.devices.pair import PairRig, PTPBody

        if not self.cameras:
            raise CaptureError(self.missing_message(self.ROLES))
        return PairRig({role: PTPBody(self, role) for role in self.cameras}, self.object_timeout_s).capture(deadline_s)

    def keep_alive(self) -> list[str]:
        """KeepDeviceOn (0x911D) to each body and drain its events, so an idle station's cameras stay
        awake and their event queues short between captures. Returns problems found (for the log)."""
        problems = []
        for role, cam in self.cameras.items():
            try:
                if cam.info.supports(pc.OC.EOS_KeepDeviceOn):
                    cam._tx(pc.OC.EOS_KeepDeviceOn, busy_deadline=time.monotonic() + 0.5)
                cam.drain_events(3)
            except PTPError as exc:
                problems.append(f"camera {role} (serial {cam.serial}) did not answer while idle ({exc}); "
                                "the next capture will try to reconnect it")
        return problems

    def close(self) -> None:
        for cam in self.cameras.values():
            cam.close()
        self.cameras = {}


def trigger_skew_ms(shots: dict[str, CameraShot], requested_wall: float | None = None,
                    depth_wall: float | None = None) -> dict[str, float]:
    """Trigger skew of a capture, milliseconds: c2 - c1 release, and each device against the trigger.

    Keys: ``c1_c2`` (c2 released after c1, signed), ``c1``/``c2`` (release after the trigger was
    requested), ``depth`` (depth frame time after the trigger) and ``depth_c1`` when the depth time
    is known.
    """
    out: dict[str, float] = {}
    if "c1" in shots and "c2" in shots:
        out["c1_c2"] = round((shots["c2"].released_at - shots["c1"].released_at) * 1e3, 3)
    if requested_wall:
        for role, s in shots.items():
            out[role] = round((s.released_wall - requested_wall) * 1e3, 3)
        if depth_wall:
            out["depth"] = round((depth_wall - requested_wall) * 1e3, 3)
    if depth_wall and "c1" in shots:
        out["depth_c1"] = round((depth_wall - shots["c1"].released_wall) * 1e3, 3)
    return out
