"""The synchronised release of the DSLR pair with a backend chosen per camera (paper §3).

Each of c1/c2 is a *body* - a :class:`~avatarbooth.devices.gphoto.GPhotoBody` (libgphoto2) or a
:class:`PTPBody` (the project's Canon EOS PTP client) - with the same five steps: ``prepare``
(drain old events), ``release`` (returns the perf_counter time the trigger went out),
``wait_object``, ``download``, ``metadata``. :class:`PairRig` runs them the way
``eos.StereoRig`` does for two EOS bodies: one thread per body, both released through a barrier,
every step timed, and within the capture deadline a body without a new picture makes *both*
release again (a true pair), a busy body is retried, a body gone from the bus is found again. The
skew is measured from the release times (``eos.trigger_skew_ms``).

Launch stanza (``dslr_trigger`` ``impl: gphoto2``)::

    cameras:
      c1: {backend: gphoto2, serial: "", port: ""}   # serial and/or libgphoto2 port ("usb:001,007")
      c2: {backend: ptp, serial: "..."}              # a Canon EOS body on the low-latency PTP client
"""
from __future__ import annotations

import threading
import time

from avatarbooth.devices.eos import CameraShot, CaptureError

ROLES = ("c1", "c2")
BACKENDS = ("gphoto2", "ptp")


class NoPicture(RuntimeError):
    """A released body reported no new picture in time."""


class PartnerFailed(RuntimeError):
    """This body was held back because the other failed before the release (keeps the pair together)."""


class PTPBody:
    """An EOS body of the PTP client (``eos.EOSCamera``) behind the pair-release interface."""

    backend = "ptp"

    def __init__(self, rig, role: str):
        self.rig, self.role = rig, role   # a one-body eos.StereoRig: it owns the reconnect logic

    @property
    def cam(self):
        return self.rig.cameras[self.role]

    @property
    def serial(self) -> str:
        return self.cam.serial

    @property
    def label(self) -> str:
        return self.cam.label

    @property
    def who(self) -> str:
        """How capture errors name this body: "camera c2 (serial 0311C0FFEE02)"."""
        return f"camera {self.role}" + (f" (serial {self.serial})" if self.serial else "")

    def explain(self, exc: BaseException) -> str | None:
        """What a PTP failure means for the operator (after ``who``); None = say the error itself."""
        from avatarbooth.devices.eos import BUSY_CODES
        from avatarbooth.devices.ptp_usb import PTPDisconnected, PTPResponseError, PTPTimeout

        if isinstance(exc, PTPDisconnected):
            return "not responding: it dropped off USB; check its USB cable"
        if isinstance(exc, PTPResponseError) and exc.code in BUSY_CODES:
            return "stayed busy: wait for it to finish writing, then capture again"
        if isinstance(exc, PTPTimeout):
            return f"not responding (transfer stalled: {exc}); check its USB cable"
        return None

    @property
    def timings_ms(self) -> dict:
        return self.cam.timings_ms

    @timings_ms.setter
    def timings_ms(self, value: dict) -> None:
        self.cam.timings_ms = value

    def prepare(self, deadline: float) -> None:
        from avatarbooth.devices import ptp_codec as pc
        from avatarbooth.devices.ptp_usb import PTPError

        self.cam.drain_events(5)
        for stale in self.cam.pending_objects:   # a picture of an earlier attempt: free the body's buffer
            try:
                self.cam._tx(pc.OC.EOS_TransferComplete, (stale.object_handle,), busy_deadline=deadline)
            except PTPError:
                pass
        self.cam.pending_objects.clear()

    def release(self, deadline: float) -> float:
        return self.cam.release(deadline)

    def wait_object(self, timeout_s: float):
        return self.cam.wait_object(timeout_s)

    def download(self, obj, deadline: float) -> bytes:
        return self.cam.download(obj, deadline)

    def metadata(self) -> dict:
        from avatarbooth.devices.gphoto import exif_focal_length_mm

        info = self.cam.info
        return {"backend": self.backend, "model": info.model if info else "", "serial": self.serial,
                "port": f"usb:{self.cam.device.bus:03d},{self.cam.device.address:03d}",
                "focal_length_mm": exif_focal_length_mm(getattr(self, "last_jpeg", b"")), "lens": ""}

    def reopen(self, deadline: float) -> None:
        self.rig._reconnect(self.role, deadline)

    def keep_alive(self) -> None:
        for problem in self.rig.keep_alive():
            raise CaptureError(problem)

    def close(self) -> None:
        self.rig.close()


def _is_disconnect(exc: BaseException) -> bool:
    from avatarbooth.devices.gphoto import GPhotoCameraError
    from avatarbooth.devices.ptp_usb import PTPDisconnected

    return isinstance(exc, PTPDisconnected) or (isinstance(exc, GPhotoCameraError) and "not responding" in str(exc))


class PairRig:
    """c1/c2 bodies of any backend released together; ``capture`` -> {role: CameraShot}."""

    def __init__(self, bodies: dict, object_timeout_s: float = 3.0):
        self.bodies = bodies
        self.object_timeout_s = object_timeout_s

    def capture(self, deadline_s: float = 10.0) -> dict[str, CameraShot]:
        deadline = time.monotonic() + deadline_s
        attempts, errors = 0, {}
        while time.monotonic() < deadline:
            attempts += 1
            results: dict = {}
            barrier = threading.Barrier(len(self.bodies))
            threads = [threading.Thread(target=self._shoot_one, args=(role, barrier, deadline, results), daemon=True)
                       for role in self.bodies]
            for t in threads:
                t.start()
            for t in threads:
                t.join(max(0.1, deadline - time.monotonic()) + 2.0)
            errors = {r: e for r, e in results.items() if isinstance(e, BaseException)}
            errors.update({r: CaptureError(f"{self.bodies[r].who} not responding: check its USB cable")
                           for r in self.bodies if r not in results})
            if not errors:
                for shot in results.values():
                    shot.timings_ms["attempts"] = attempts
                return results
            for role, exc in errors.items():
                if "refused" in str(exc):
                    raise CaptureError(str(exc))
                if _is_disconnect(exc) and time.monotonic() < deadline and hasattr(self.bodies[role], "reopen"):
                    self.bodies[role].reopen(deadline)
        raise CaptureError(self.failure_reason(errors, deadline_s))

    def failure_reason(self, errors: dict, deadline_s: float) -> str:
        if not errors:
            return f"capture did not finish within its {deadline_s:.0f} s deadline"
        real = {r: e for r, e in errors.items() if not isinstance(e, PartnerFailed)} or errors
        parts = []
        for role, exc in sorted(real.items()):
            body = self.bodies[role]
            meaning = body.explain(exc) if hasattr(body, "explain") else None
            if isinstance(exc, NoPicture):
                parts.append(f"{body.who} did not take a picture: check the lens cap, that the lens is in MF, "
                             "the card/buffer is not full and the camera is not asleep")
            elif meaning:
                parts.append(f"{body.who} {meaning}")
            elif body.who in str(exc):
                parts.append(str(exc))
            else:
                parts.append(f"{body.who}: {exc}")
        return f"capture failed within {deadline_s:.0f} s: " + "; ".join(parts)

    def _shoot_one(self, role: str, barrier: threading.Barrier, deadline: float, results: dict) -> None:
        body = self.bodies[role]
        tm: dict[str, float] = {}
        body.timings_ms = tm
        try:
            body.prepare(deadline)
            try:
                barrier.wait(timeout=max(0.1, deadline - time.monotonic()))
            except threading.BrokenBarrierError:
                raise PartnerFailed(f"camera {role} held back: the other camera failed before the release") from None
            wall = time.time()
            t_release = body.release(deadline)
            t1 = time.perf_counter()
            tm["release"] = (t1 - t_release) * 1e3
            obj = body.wait_object(min(self.object_timeout_s, max(0.05, deadline - time.monotonic())))
            t2 = time.perf_counter()
            tm["wait_object"] = (t2 - t1) * 1e3
            if obj is None:
                raise NoPicture(f"camera {role}: no new picture within {self.object_timeout_s:.1f} s")
            jpeg = body.download(obj, deadline)
            t3 = time.perf_counter()
            tm.update(download=(t3 - t2) * 1e3, bytes=len(jpeg), MB_per_s=round(len(jpeg) / 1e6 / max(t3 - t2, 1e-6), 2),
                      total=(t3 - t_release) * 1e3)
            name = getattr(obj, "object_name", None) or getattr(obj, "name", "") or ""   # PTP record / gphoto2 file
            if not jpeg.startswith(b"\xff\xd8"):
                raise CaptureError(f"{body.who} sent a file that is not a JPEG ({name}); "
                                   "set the image quality to large fine JPEG only")
            body.last_jpeg = jpeg
            results[role] = CameraShot(role, body.serial, jpeg, t_release, wall, tm, name)
        except BaseException as exc:  # noqa: BLE001 - reported to the capture loop
            barrier.abort()
            results[role] = exc

    def metadata(self) -> dict:
        return {role: body.metadata() for role, body in self.bodies.items()}

    def keep_alive(self) -> list[str]:
        problems = []
        for role, body in self.bodies.items():
            try:
                body.keep_alive()
            except Exception as exc:  # noqa: BLE001
                problems.append(f"{body.label} did not answer while idle ({exc}); the next capture will try to reconnect it")
        return problems

    def close(self) -> None:
        for body in self.bodies.values():
            body.close()
        self.bodies = {}


# --- opening the bodies of a launch file --------------------------------------------------------
def camera_specs(params: dict) -> dict[str, dict]:
    """{role: {backend, serial, port}} from the ``cameras`` launch parameter; the text of a bad one
    names the key and what to write."""
    cams = params.get("cameras") or {}
    out = {}
    for role in ROLES:
        spec = dict(cams.get(role) or {})
        backend = str(spec.get("backend") or "gphoto2")
        if backend not in BACKENDS:
            raise ValueError(f"dslr_trigger cameras.{role}.backend is {backend!r}; use one of {list(BACKENDS)}")
        out[role] = {"backend": backend, "serial": str(spec.get("serial") or ""), "port": str(spec.get("port") or "")}
    return out


def open_gphoto_body(lib, role: str, serial: str, port: str, taken: set):
    """The libgphoto2 body for ``role``: on ``port`` when given, else the first body not yet taken
    (with ``serial`` when given). Raises CaptureError naming the camera and what was found."""
    from avatarbooth.devices.gphoto import GPhotoBody, GPhotoCameraError, virtual_camera_selected

    if port and port in taken and not virtual_camera_selected():
        raise CaptureError(f"camera {role}: port {port} is already the other camera's; each body of the pair has "
                           "its own USB port: run `avatarbooth devices` and put each camera's serial or port into "
                           "the launch file")
    found = lib.autodetect()
    candidates = [(m, p) for m, p in found if (p == port if port else p not in taken)]
    problems = []
    for model, p in candidates:
        try:
            body = GPhotoBody(lib, model, p, role)
        except GPhotoCameraError as exc:
            problems.append(str(exc))
            continue
        if serial and body.serial != serial:
            body.close()
            continue
        taken.add(p)
        return body
    want = " ".join(x for x in (f"serial {serial}" if serial else "", f"port {port}" if port else "") if x) or "any"
    seen = ", ".join(f"{m} at {p}" for m, p in found) or "none"
    raise CaptureError(f"camera {role} ({want}) not found by libgphoto2 (found: {seen}): check that it is switched on, "
                       "in PC-connection mode, its USB cable is plugged in and no other program holds it"
                       + ("; " + "; ".join(problems) if problems else ""))


def open_bodies(specs: dict, *, settings=None, usb_backend=None, timeout_ms: int = 3000,
                object_timeout_s: float = 3.0, keep_on_camera: bool = False) -> tuple[dict, list[str]]:
    """Open c1/c2 as ``specs`` says; returns ({role: body}, warnings). Every missing body is named.
    ``keep_on_camera``: gphoto2 bodies leave each picture on the card after the download."""
    from avatarbooth.devices.eos import StereoRig

    bodies, warnings, problems, taken = {}, [], [], set()
    lib = None
    for role, spec in specs.items():
        try:
            if spec["backend"] == "ptp":
                rig = StereoRig({role: spec["serial"]} if spec["serial"] else {}, settings, backend=usb_backend,
                                timeout_ms=timeout_ms, object_timeout_s=object_timeout_s)
                rig.ROLES = (role,)
                warnings += rig.open()
                bodies[role] = PTPBody(rig, role)
            else:
                if lib is None:
                    from avatarbooth.devices.gphoto import LibGPhoto2

                    lib = LibGPhoto2()
                bodies[role] = open_gphoto_body(lib, role, spec["serial"], spec["port"], taken)
                bodies[role].keep_on_camera = keep_on_camera
                if not spec["serial"] and not spec["port"]:
                    warnings.append(f"no serial or port for {role} in the launch file: took {bodies[role].label}; "
                                    "put its serial into the launch file")
        except Exception as exc:  # noqa: BLE001 - name every missing body, not only the first
            problems.append(str(exc))
    if problems:
        for body in bodies.values():
            body.close()
        raise CaptureError("; ".join(problems))
    return bodies, warnings
