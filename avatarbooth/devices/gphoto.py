"""Cameras through libgphoto2 (python-gphoto2, LGPL-2.1+, optional extra ``pip install avatarbooth[gphoto2]``).

The PTP client (``eos.py``) stays the low-latency path for Canon EOS bodies; this backend drives any
of libgphoto2's 2,500+ cameras with the same capture contract (paper §3): both bodies released
together through a barrier (``pair.py``), each waits for its new-file event, downloads the JPEG, and
the release times give the trigger skew. The identity of each body (model, serial) comes from its
configuration tree, the focal length from the configuration (``focallength``) or the JPEG's EXIF.

Two layers:

* :class:`LibGPhoto2` - the libgphoto2 call layer (autodetect, open a port, config values, trigger,
  wait for an event, read a file). Nothing else here touches the ``gphoto2`` module.
* :class:`GPhotoBody` - one body as the pair release sees it: ``prepare`` / ``release`` /
  ``wait_object`` / ``download`` / ``metadata``, with busy retries and clear errors.

libgphoto2's virtual camera (its ``vusb`` port driver, shipped in the python-gphoto2 wheel) emulates
a PTP body serving the JPEGs of a folder; :func:`use_virtual_camera` selects it (the same switch as
python-gphoto2's own ``VCAMERADIR`` environment variable) for demos and the tests.
"""
from __future__ import annotations

import importlib
import io
import os
import threading
import time
from dataclasses import dataclass

#: libgphoto2 result codes the backend reacts to (gphoto2/gphoto2-result.h, gphoto2-port-result.h)
GP_ERROR_CAMERA_BUSY = -110
GP_ERROR_NO_SPACE = -115
#: IO (-7), TIMEOUT (-10), IO_READ (-34), IO_WRITE (-35), IO_USB_CLEAR_HALT (-51), IO_USB_FIND (-52),
#: IO_USB_CLAIM (-53): the body is gone from the bus, asleep, or held by another program
GP_ERROR_IO_CODES = {-7, -10, -34, -35, -51, -52, -53}
EXIF_FOCAL_LENGTH = 0x920A
EXIF_BODY_SERIAL = 0xA431
EXIF_IFD = 0x8769


class GPhotoMissing(RuntimeError):
    """python-gphoto2 is not installed."""


class GPhotoCameraError(RuntimeError):
    """A libgphoto2 camera failed; the message names the camera and what to check."""


def use_virtual_camera(folder: str | os.PathLike) -> None:
    """Make libgphoto2 see only its virtual camera, which serves the JPEG(s) in ``folder``.

    Sets ``VCAMERADIR`` and points ``IOLIBS`` at the wheel's ``vusb`` port driver (what
    python-gphoto2 does at import when ``VCAMERADIR`` is set); takes effect for port lists loaded
    afterwards, so call it before the first :meth:`LibGPhoto2.autodetect` of the process."""
    gp = _gphoto2()
    vusb = os.path.join(os.path.dirname(gp.__file__), "libgphoto2", "vusb")
    if not os.path.isdir(vusb):
        raise GPhotoMissing(f"this python-gphoto2 build has no virtual camera driver ({vusb} is missing); "
                            "install the PyPI wheel: pip install avatarbooth[gphoto2]")
    os.environ["VCAMERADIR"] = str(folder)
    os.environ["IOLIBS"] = vusb


def _gphoto2():
    try:
        return importlib.import_module("gphoto2")
    except ImportError as exc:
        raise GPhotoMissing(f"the gphoto2 camera backend needs python-gphoto2, which is not installed ({exc}); "
                            "install it with `pip install avatarbooth[gphoto2]`") from None


#: libgphoto2 is not thread-safe (its documentation says so, and two bodies waiting for events in
#: two threads crashed its virtual camera driver in a test run): every call into it, from any
#: camera's thread, holds this lock. The pair's two releases are therefore one trigger call apart
#: (the skew the pair measures and reports includes it); the waits are sliced so that neither
#: body's events wait long for the other's.
_LIB_LOCK = threading.RLock()
#: how long a body's thread keeps off the lock between two sliced waits, seconds
LOCK_HANDOVER_S = 0.002


def hand_over_the_lock() -> None:
    """Between two sliced waits: stay off :data:`_LIB_LOCK` a moment. A Python lock released
    and at once taken again by the same thread is seldom won by the thread waiting for it, so
    on a loaded machine one body's event loop could keep the other's from ever being served
    (seen as "did not take a picture" on the body starved)."""
    time.sleep(LOCK_HANDOVER_S)


def virtual_camera_selected() -> bool:
    """True when libgphoto2 is pointed at its virtual camera (:func:`use_virtual_camera`)."""
    return bool(os.environ.get("VCAMERADIR"))


class LibGPhoto2:
    """The libgphoto2 call layer: every call into python-gphoto2 goes through here, under one lock.

    libgphoto2's virtual camera is one emulated body per process: its picture tree and its queue of
    PTP events are process-wide (static in ``vcamera.c``), so two sessions opened on it would take
    each other's "object added" events, and a role whose event the other session had read waited out
    its timeout (every third pair capture did). On the virtual camera the roles therefore share one
    session (reference-counted); each release still adds its own picture and event to it. Two real
    bodies never share a port: there a second open of a port is refused (see ``pair.py``)."""

    def __init__(self):
        self.gp = _gphoto2()
        self._shared: dict[str, list] = {}   # port -> [camera, users], virtual camera only

    def autodetect(self) -> list[tuple[str, str]]:
        """[(model, port)] of the cameras libgphoto2 finds (e.g. ("Canon EOS 60D", "usb:001,007"))."""
        with _LIB_LOCK:
            found = self.gp.Camera.autodetect()
        return [(found.get_name(i), found.get_value(i)) for i in range(found.count())]

    def open(self, model: str, port: str):
        """An initialised ``gphoto2.Camera`` on ``port`` using the driver for ``model`` (on the
        virtual camera, the session already open on ``port`` when there is one)."""
        gp = self.gp
        if virtual_camera_selected() and port in self._shared:
            self._shared[port][1] += 1
            return self._shared[port][0]
        with _LIB_LOCK:
            cam = gp.Camera()
            ports = gp.PortInfoList()
            ports.load()
            cam.set_port_info(ports[ports.lookup_path(port)])
            abilities = gp.CameraAbilitiesList()
            abilities.load()
            cam.set_abilities(abilities[abilities.lookup_model(model)])
            cam.init()
        if virtual_camera_selected():
            self._shared[port] = [cam, 1]
        return cam

    def config_value(self, cam, name: str) -> str | None:
        """A configuration widget's value as text (``serialnumber``, ``cameramodel``, ``batterylevel``,
        ``focallength``, ``lensname``...); None when the body has no such widget."""
        try:
            with _LIB_LOCK:
                return str(cam.get_single_config(name).get_value())
        except self.gp.GPhoto2Error:
            return None

    def trigger(self, cam) -> None:
        """Press the shutter (gp_camera_trigger_capture) without waiting for the picture."""
        with _LIB_LOCK:
            cam.trigger_capture()

    def wait_file(self, cam, timeout_ms: int) -> tuple[str, str] | None:
        """(folder, name) of the next new file on the body, or None after ``timeout_ms`` without one."""
        gp = self.gp
        end = time.monotonic() + timeout_ms / 1e3
        while True:
            left = int(max(0.0, end - time.monotonic()) * 1e3)
            with _LIB_LOCK:
                kind, data = cam.wait_for_event(max(1, min(left, 50)))
            if kind == gp.GP_EVENT_FILE_ADDED:
                return data.folder, data.name
            if kind == gp.GP_EVENT_TIMEOUT and time.monotonic() >= end:
                return None
            hand_over_the_lock()

    def drain(self, cam, max_events: int = 20) -> list[tuple[str, str]]:
        """Read pending events without waiting; the new files among them."""
        gp = self.gp
        files = []
        for _ in range(max_events):
            with _LIB_LOCK:
                kind, data = cam.wait_for_event(1)
            if kind == gp.GP_EVENT_TIMEOUT:
                break
            hand_over_the_lock()
            if kind == gp.GP_EVENT_FILE_ADDED:
                files.append((data.folder, data.name))
        return files

    def read_file(self, cam, folder: str, name: str) -> bytes:
        with _LIB_LOCK:
            f = cam.file_get(folder, name, self.gp.GP_FILE_TYPE_NORMAL)
            return bytes(memoryview(f.get_data_and_size()))

    def delete_file(self, cam, folder: str, name: str) -> None:
        try:
            with _LIB_LOCK:
                cam.file_delete(folder, name)
        except self.gp.GPhoto2Error:
            pass  # read-only stores (a card locked, the virtual camera's folder) keep the file

    def close(self, cam) -> None:
        for port, (shared, users) in list(self._shared.items()):
            if shared is cam:
                if users > 1:
                    self._shared[port][1] -= 1
                    return
                del self._shared[port]
        try:
            with _LIB_LOCK:
                cam.exit()
        except self.gp.GPhoto2Error:
            pass

    def error_code(self, exc: BaseException) -> int | None:
        return getattr(exc, "code", None) if isinstance(exc, self.gp.GPhoto2Error) else None


# --- pure functions ---------------------------------------------------------------------------
def parse_focal_length_mm(text: str | None) -> float | None:
    """A focal length as libgphoto2 widgets print it ("55", "55 mm", "5500" in 1/100 mm on Nikon) -> mm."""
    if not text:
        return None
    digits = "".join(ch for ch in str(text) if ch.isdigit() or ch == ".")
    try:
        v = float(digits)
    except ValueError:
        return None
    return v / 100.0 if v > 2000 else v   # no photographic lens is 2 m long: that is 1/100 mm


def exif_focal_length_mm(jpeg: bytes) -> float | None:
    """FocalLength (EXIF 0x920A, millimetres) of a JPEG; None when absent."""
    exif = _exif(jpeg)
    v = exif.get(EXIF_FOCAL_LENGTH) if exif else None
    try:
        return round(float(v), 3) if v is not None else None
    except (TypeError, ValueError, ZeroDivisionError):
        return None


def exif_body_serial(jpeg: bytes) -> str:
    """BodySerialNumber (EXIF 0xA431) of a JPEG, "" when absent."""
    exif = _exif(jpeg)
    return str(exif.get(EXIF_BODY_SERIAL, "")).strip() if exif else ""


def _exif(jpeg: bytes) -> dict:
    from PIL import Image

    try:
        with Image.open(io.BytesIO(jpeg)) as im:
            return dict(im.getexif().get_ifd(EXIF_IFD))
    except Exception:  # noqa: BLE001 - a JPEG without EXIF, or not an image: no metadata
        return {}


# --- one body --------------------------------------------------------------------------------
@dataclass
class GPhotoFile:
    folder: str
    name: str


class GPhotoBody:
    """One camera on libgphoto2, as the synchronised pair release (``pair.py``) drives it."""

    backend = "gphoto2"
    keep_on_camera = False   # True: leave each picture on the card (else deleted once downloaded)

    def __init__(self, lib: LibGPhoto2, model: str, port: str, role: str = ""):
        self.lib, self.model, self.port, self.role = lib, model, port, role
        self.timings_ms: dict[str, float] = {}
        try:
            self.cam = lib.open(model, port)
        except Exception as exc:  # noqa: BLE001 - every libgphoto2 failure is one sentence for the operator
            raise GPhotoCameraError(f"{model} at {port} could not be opened ({exc}); close other programs "
                                    "using it (gvfs-gphoto2-volume-monitor, a running station) and replug it") from None
        self.serial = (lib.config_value(self.cam, "serialnumber") or "").strip()
        self.model = lib.config_value(self.cam, "cameramodel") or model
        self.focal_length_mm = parse_focal_length_mm(lib.config_value(self.cam, "focallength"))
        self.lens = lib.config_value(self.cam, "lensname") or ""
        self.firmware = lib.config_value(self.cam, "deviceversion") or ""

    @property
    def label(self) -> str:
        return f"camera {self.role or '?'} ({self.model}, serial {self.serial or '?'}, {self.port})"

    who = label   # how capture errors name this body (its own errors already do)

    def battery(self) -> str:
        return self.lib.config_value(self.cam, "batterylevel") or ""

    def _call(self, what: str, fn, deadline: float):
        """Run a libgphoto2 call, repeating it while the body answers busy, until ``deadline``."""
        delay = 0.01
        while True:
            try:
                return fn()
            except Exception as exc:  # noqa: BLE001
                code = self.lib.error_code(exc)
                if code == GP_ERROR_CAMERA_BUSY and time.monotonic() + delay < deadline:
                    self.timings_ms["busy_retries"] = self.timings_ms.get("busy_retries", 0) + 1
                    time.sleep(delay)
                    delay = min(2 * delay, 0.2)
                    continue
                if code == GP_ERROR_NO_SPACE:
                    raise GPhotoCameraError(f"{self.label}: its card or buffer is full ({exc}); free it, or set the "
                                            "capture target to the camera's RAM") from None
                if code in GP_ERROR_IO_CODES:
                    raise GPhotoCameraError(f"{self.label} not responding during {what} ({exc}): check its USB cable, "
                                            "power and that it has not gone to sleep") from None
                if code is not None:
                    raise GPhotoCameraError(f"{self.label}: {what} failed ({exc})") from None
                raise

    def prepare(self, deadline: float) -> None:
        """Before a release: read out pending events so an old picture is not taken for the new one."""
        self._call("event drain", lambda: self.lib.drain(self.cam), deadline)

    def release(self, deadline: float) -> float:
        """Press the shutter; returns the perf_counter time the trigger went out."""
        t = time.perf_counter()
        self._call("release", lambda: self.lib.trigger(self.cam), deadline)
        return t

    def wait_object(self, timeout_s: float) -> GPhotoFile | None:
        found = self.lib.wait_file(self.cam, int(timeout_s * 1e3))
        return GPhotoFile(*found) if found else None

    def download(self, obj: GPhotoFile, deadline: float) -> bytes:
        data = self._call("download", lambda: self.lib.read_file(self.cam, obj.folder, obj.name), deadline)
        if not self.keep_on_camera:
            self.lib.delete_file(self.cam, obj.folder, obj.name)   # keep the card / RAM buffer from filling
        if self.focal_length_mm is None:
            self.focal_length_mm = exif_focal_length_mm(data)
        if not self.serial:
            self.serial = exif_body_serial(data)
        return data

    def metadata(self) -> dict:
        """What the capture records of this body: backend, model, serial, port, focal length, lens."""
        return {"backend": self.backend, "model": self.model, "serial": self.serial, "port": self.port,
                "focal_length_mm": self.focal_length_mm, "lens": self.lens}

    def reopen(self, deadline: float) -> None:
        """After a drop off the bus: find the body again (same serial, else the same port) and open it."""
        self.close()
        while time.monotonic() < deadline:
            for model, port in self.lib.autodetect():
                if not self.serial and port != self.port:
                    continue
                try:
                    cam = self.lib.open(model, port)
                except Exception:  # noqa: BLE001 - still booting: try again
                    continue
                if self.serial and (self.lib.config_value(cam, "serialnumber") or "").strip() != self.serial:
                    self.lib.close(cam)
                    continue
                self.cam, self.port = cam, port
                return
            time.sleep(0.2)
        raise GPhotoCameraError(f"{self.label} not responding: it dropped off USB; check its USB cable, power and battery")

    def keep_alive(self) -> None:
        self.lib.drain(self.cam, 5)

    def close(self) -> None:
        self.lib.close(self.cam)


def list_gphoto_cameras(lib: LibGPhoto2 | None = None) -> list[dict]:
    """Cameras libgphoto2 finds, each opened briefly for its serial, battery and focal length
    ([] when python-gphoto2 is not installed). A body that cannot be opened is listed with the error."""
    try:
        lib = lib or LibGPhoto2()
    except GPhotoMissing:
        return []
    out = []
    for model, port in lib.autodetect():
        entry = {"backend": "gphoto2", "model": model, "port": port}
        try:
            body = GPhotoBody(lib, model, port)
        except GPhotoCameraError as exc:
            entry["error"] = str(exc)
        else:
            entry.update(body.metadata(), battery=body.battery(), firmware=body.firmware)
            body.close()
        out.append(entry)
    return out
