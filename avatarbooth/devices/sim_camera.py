"""A simulated Canon EOS body on a simulated USB bus: a pyusb backend (``usb.backend.IBackend``).

``usb.core.find(backend=SimulatedBus([...]))`` sees each :class:`SimulatedEOS` as a Canon device
(vendor 0x04A9, product 0x3215 as the EOS 60D of the traces) with one still-image interface
(class 6/1/1) and endpoints 0x81 bulk in, 0x02 bulk out, 0x83 interrupt in, max packet 512. The
camera answers PTP like the 60D in ``../shared/data/ptp/``: the DeviceInfo of that trace (with its
own serial), the EOS property dump on the first GetEvent, CaptureDestination / ImageFormat /
PCHDDCapacity, and on a release an ObjectAddedEx record for a JPEG it serves (a recording's
``c1.jpg``/``c2.jpg`` or any bytes) through GetPartialObject, then TransferComplete.

Fault injection (:class:`Faults`), one knob per recovery path of the driver:

* ``busy_release`` / ``busy_setprop``: answer that many of those commands DeviceBusy (0x2019);
* ``drop_on``: the operation name at which the body falls off the bus (ENODEV afterwards);
  ``reappear_after_s`` brings it back (a new session is needed) or ``None`` = gone for good;
* ``missing_object``: that many releases take no picture (no ObjectAddedEx);
* ``short_transfer``: that many GetPartialObject data phases stop half way (the host times out,
  sends the class Cancel Request and asks again);
* ``release_delay_s``: shutter latency before the object appears;
* ``late_event``: that many pictures are reported only ``late_event_s`` later (after the host
  gave up waiting: the stale object must be released with TransferComplete);
* ``no_zlp``: like some bodies, send no zero-length packet after a data phase of whole packets.
"""
from __future__ import annotations

import array
import errno
import struct
import threading
import time
from dataclasses import dataclass, field

import usb.backend
import usb.core

from avatarbooth.devices import ptp_codec as pc
from avatarbooth.devices import ptp_eos as pe

EOS60D_PRODUCT_ID = 0x3215
_OPS_60D = [
    0x1014, 0x1015, 0x1016, 0x1001, 0x1002, 0x1003, 0x1006, 0x1004, 0x9101, 0x1005, 0x9102, 0x1007,
    0x1008, 0x9103, 0x1009, 0x9104, 0x100A, 0x101B, 0x9107, 0x100C, 0x100D, 0x100B, 0x9105, 0x100F,
    0x9106, 0x9110, 0x9127, 0x910B, 0x9108, 0x9109, 0x910C, 0x910E, 0x910F, 0x9115, 0x9114, 0x9113,
    0x9116, 0x9117, 0x9120, 0x91F0, 0x9118, 0x9121, 0x91F1, 0x911D, 0x910A, 0x911B, 0x911C, 0x911E,
    0x911A, 0x9153, 0x9154, 0x9160, 0x9155, 0x9157, 0x9158, 0x9159, 0x915A, 0x911F, 0x91FE, 0x91FF,
    0x9128, 0x9129, 0x912D, 0x912E, 0x912F, 0x912C, 0x9130, 0x9131, 0x9132, 0x9133, 0x9134, 0x912B,
    0x9135, 0x9136, 0x9137, 0x9801, 0x9802, 0x9803, 0x9804, 0x9805, 0x9052, 0x9053, 0x9057, 0x9058,
    0x9059, 0x905A, 0x905F,
]  # the EOS 60D's OperationsSupported, in its order (canon-eos60d-debug.log, GetDeviceInfo)


def eos60d_device_info(serial: str, model: str = "Canon EOS 60D") -> pc.DeviceInfo:
    """The DeviceInfo the EOS 60D of the trace returns, with another serial (and model name)."""
    return pc.DeviceInfo(100, 6, 200, "", 0, list(_OPS_60D), [0x4009, 0x4004, 0x4005, 0x4003, 0x4002, 0x4007, 0xC101],
                         [0xD402, 0xD407, 0xD406, 0xD303, 0x5001], [0x3801],
                         [0x3001, 0x3002, 0x3006, 0x300A, 0x3008, 0x3801, 0xB101, 0xB103, 0xBF02, 0x3800, 0xB104, 0xB105],
                         "Canon Inc.", model, "3-1.0.8", serial)


def studio_props() -> dict[int, int | bytes]:
    """Property values of a body set up as paper §3.2 asks (M, MF, fixed WB, large fine JPEG)."""
    D = pc.DPC
    return {D.AutoExposureMode: 3, D.FocusMode: 3, D.WhiteBalance: 1, D.Aperture: 0x40, D.ShutterSpeed: 0x6D,
            D.ISOSpeed: 0x48, D.DriveMode: 0, D.MeteringMode: 3, D.BatteryPower: 1, D.AvailableShots: 0x1F85,
            D.CaptureDestination: 2, D.ImageFormat: pe.IMAGE_FORMAT_LARGE_FINE_JPEG,
            D.ImageFormatSD: pe.IMAGE_FORMAT_LARGE_FINE_JPEG}


@dataclass
class Faults:
    busy_release: int = 0
    busy_setprop: int = 0
    drop_on: str | None = None          # e.g. "release", "GetPartialObject", "OpenSession"
    reappear_after_s: float | None = None
    missing_object: int = 0
    short_transfer: int = 0
    release_delay_s: float = 0.03
    late_event: int = 0                 # that many releases report their object only after late_event_s
    late_event_s: float = 1.0
    no_zlp: bool = False                # no zero-length packet after whole-packet data: the response runs on
    hang: bool = False                  # never answers anything (a frozen body)


class _Desc:
    def __init__(self, **kw):
        self.__dict__.update(kw)


@dataclass
class SimulatedEOS:
    """One simulated EOS body. ``jpeg`` is what each release produces (bytes or a callable)."""

    serial: str
    jpeg: bytes | object = b"\xff\xd8\xff\xd9"
    model: str = "Canon EOS 60D"
    faults: Faults = field(default_factory=Faults)
    battery_percent: int = 100
    props: dict = field(default_factory=studio_props)
    bus: int = 1
    address: int = 5

    def __post_init__(self):
        self.info = eos60d_device_info(self.serial, self.model)
        self.attached = True
        self._gone_until: float | None = None
        self.session_open = False
        self._out = bytearray()
        self._in: list[bytes] = []       # transfers queued for the host (each ends in a short packet)
        self._events: list[pe.EventRecord] = []
        self._objects: dict[int, bytes] = {}
        self._next_handle = 0x9000_0001
        self._pending_release: list[float] = []
        self._first_getevent = True
        self.log: list[tuple[str, tuple]] = []  # (operation name, params) of every command received
        self.lock = threading.Lock()
        self._pending_data_cmd: pc.Container | None = None

    # -- bus presence ----------------------------------------------------------------------------
    def present(self) -> bool:
        if not self.attached and self._gone_until is not None and time.monotonic() >= self._gone_until:
            self.attached, self._gone_until = True, None
            self.session_open = False
            self._in.clear()
            self._out.clear()
            self._first_getevent = True
        return self.attached

    def drop(self) -> None:
        self.attached = False
        self.session_open = False
        self._in.clear()
        self._out.clear()
        if self.faults.reappear_after_s is not None:
            self._gone_until = time.monotonic() + self.faults.reappear_after_s
        self.faults.drop_on = None

    def _check_present(self):
        if not self.present():
            raise usb.core.USBError("No such device (it may have been disconnected)", errno=errno.ENODEV)

    # -- host -> camera ----------------------------------------------------------------------------
    def write(self, buf: bytes) -> int:
        with self.lock:
            self._check_present()
            if self.faults.hang:
                return len(buf)
            self._out += buf
            while len(self._out) >= pc.HEADER_SIZE:
                length = pc.decode_header(self._out)[0]
                if len(self._out) < length:
                    break
                raw, self._out = bytes(self._out[:length]), self._out[length:]
                self._container(pc.decode_container(raw))
            return len(buf)

    def read(self, size: int) -> bytes:
        with self.lock:
            self._check_present()
            self._materialise_releases()
            if not self._in:
                raise usb.core.USBTimeoutError("Operation timed out", errno=errno.ETIMEDOUT)
            head = self._in[0]
            if head is None:  # a transfer the camera stopped sending (short-transfer fault)
                raise usb.core.USBTimeoutError("Operation timed out", errno=errno.ETIMEDOUT)
            n = min(size, len(head))
            out, rest = head[:n], head[n:]
            if rest:
                self._in[0] = rest
            else:
                self._in.pop(0)
            return out

    def control(self, bmRequestType: int, bRequest: int, wValue: int, wIndex: int, data) -> bytes | int:
        with self.lock:
            self._check_present()
            if bmRequestType == 0x21 and bRequest == pc.CLASS_CANCEL_REQUEST:
                self._in.clear()
                self._out.clear()
                return len(data)
            if bmRequestType == 0xA1 and bRequest == pc.CLASS_GET_DEVICE_STATUS:
                return struct.pack("<HH", 4, pc.RC.OK)
            if bmRequestType == 0x21 and bRequest == pc.CLASS_DEVICE_RESET:
                self._in.clear()
                self.session_open = False
                return 0
            if bmRequestType == 0x80 and bRequest == 6:  # GET_DESCRIPTOR
                dtype, index = wValue >> 8, wValue & 0xFF
                if dtype == 3:
                    if index == 0:
                        return bytes([4, 3, 0x09, 0x04])
                    s = {1: "Canon Inc.", 2: "Canon Digital Camera", 3: self.serial}.get(index, "")
                    raw = s.encode("utf-16-le")
                    return bytes([2 + len(raw), 3]) + raw
            raise usb.core.USBError("Pipe error", errno=errno.EPIPE)

    # -- PTP ---------------------------------------------------------------------------------------
    def _respond(self, code: int, tid: int, *params: int) -> None:
        buf = pc.response(code, tid, *params)
        if getattr(self, "_merge_next", False) and self._in:
            self._merge_next = False
            self._in[-1] = self._in[-1] + buf
            return
        self._in.append(buf)

    def _send_data(self, code: int, tid: int, payload: bytes, cut: bool = False) -> None:
        buf = pc.data(code, tid, payload)
        if cut:
            self._in.append(buf[: max(pc.HEADER_SIZE + 1, len(buf) // 2)])
            self._in.append(None)  # type: ignore[arg-type]  # the rest never comes
            return
        self._in.append(buf)
        if len(buf) % 512 == 0:
            if self.faults.no_zlp:
                self._merge_next = True   # the response is appended to this transfer
            else:
                self._in.append(b"")  # zero-length packet

    def _container(self, c: pc.Container) -> None:
        if c.type == pc.COMMAND:
            name = pc.OC_NAMES.get(c.code, f"0x{c.code:04X}")
            self.log.append((name, c.params))
            if self.faults.drop_on and self.faults.drop_on in (name, name.replace("EOS_", "")) or (
                    self.faults.drop_on == "release" and c.code in (pc.OC.EOS_RemoteRelease, pc.OC.EOS_RemoteReleaseOn)):
                self.drop()
                raise usb.core.USBError("No such device (it may have been disconnected)", errno=errno.ENODEV)
            if c.code == pc.OC.EOS_SetDevicePropValueEx:
                self._pending_data_cmd = c  # data phase follows
                return
            self._command(c, b"")
        elif c.type == pc.DATA and self._pending_data_cmd is not None:
            cmd, self._pending_data_cmd = self._pending_data_cmd, None
            self._command(cmd, c.payload)

    def _command(self, c: pc.Container, payload: bytes) -> None:  # noqa: C901 - one branch per opcode
        op, tid, p = c.code, c.transaction_id, c.params
        OC, RC = pc.OC, pc.RC
        self._materialise_releases()  # pictures due by now are in the event queue before it is read
        if op == OC.OpenSession:
            if self.session_open:
                return self._respond(RC.SessionAlreadyOpened, tid)
            self.session_open = True
            self._first_getevent = True
            return self._respond(RC.OK, tid)
        if op == OC.GetDeviceInfo:
            self._send_data(op, tid, pc.encode_device_info(self.info))
            return self._respond(RC.OK, tid)
        if not self.session_open:
            return self._respond(RC.SessionNotOpen, tid)
        if op == OC.CloseSession:
            self.session_open = False
            return self._respond(RC.OK, tid)
        if op in (OC.EOS_SetRemoteMode, OC.EOS_SetEventMode, OC.EOS_KeepDeviceOn, OC.EOS_PCHDDCapacity,
                  OC.EOS_RequestDevicePropValue, OC.EOS_SetUILock, OC.EOS_ResetUILock):
            return self._respond(RC.OK, tid)
        if op == OC.EOS_GetEvent:
            recs = []
            if self._first_getevent:
                self._first_getevent = False
                recs = [pe.prop_changed(k, v) for k, v in self.props.items()]
            recs += self._events
            self._events = []
            self._send_data(op, tid, pe.encode_eos_events(recs))
            return self._respond(RC.OK, tid)
        if op == OC.EOS_SetDevicePropValueEx:
            if self.faults.busy_setprop > 0:
                self.faults.busy_setprop -= 1
                return self._respond(RC.DeviceBusy, tid)
            prop, value = pe.decode_eos_prop_value(payload)
            self.props[prop] = value
            self._events.append(pe.prop_changed(prop, value))
            return self._respond(RC.OK, tid)
        if op == OC.GetDevicePropValue:
            if p and p[0] == pc.BATTERY_LEVEL:
                self._send_data(op, tid, bytes([self.battery_percent]))
                return self._respond(RC.OK, tid)
            return self._respond(RC.DevicePropNotSupported, tid)
        if op in (OC.EOS_RemoteRelease, OC.EOS_RemoteReleaseOn):
            if self.faults.busy_release > 0:
                self.faults.busy_release -= 1
                return self._respond(RC.DeviceBusy, tid)
            if self.props.get(pc.DPC.CaptureDestination) != pc.CAPTUREDEST_PC:
                # the picture goes to the card only; the host is told nothing it can download
                return self._respond(RC.OK, tid, 0) if op == OC.EOS_RemoteRelease else self._respond(RC.OK, tid)
            if self.faults.missing_object > 0:
                self.faults.missing_object -= 1
            elif self.faults.late_event > 0:
                self.faults.late_event -= 1
                self._pending_release.append(time.monotonic() + self.faults.late_event_s)
            else:
                self._pending_release.append(time.monotonic() + self.faults.release_delay_s)
            return self._respond(RC.OK, tid, 0) if op == OC.EOS_RemoteRelease else self._respond(RC.OK, tid)
        if op == OC.EOS_RemoteReleaseOff:
            return self._respond(RC.OK, tid)
        if op in (OC.GetPartialObject, OC.EOS_GetPartialObject):
            handle, offset, size = (list(p) + [0, 0, 0])[:3]
            blob = self._objects.get(handle)
            if blob is None:
                return self._respond(RC.InvalidObjectHandle, tid)
            chunk = blob[offset:offset + size]
            if self.faults.short_transfer > 0:
                self.faults.short_transfer -= 1
                self._send_data(op, tid, chunk, cut=True)
                return
            self._send_data(op, tid, chunk)
            return self._respond(RC.OK, tid, len(chunk))
        if op == OC.EOS_TransferComplete:
            self._objects.pop(p[0] if p else 0, None)
            return self._respond(RC.OK, tid)
        if op in (OC.EOS_GetStorageIDs, OC.GetStorageIDs):
            self._send_data(op, tid, pc.pack_array32([0x00010001]))
            return self._respond(RC.OK, tid)
        return self._respond(RC.OperationNotSupported, tid)

    def _materialise_releases(self) -> None:
        now = time.monotonic()
        due = [t for t in self._pending_release if t <= now]
        if not due:
            return
        self._pending_release = [t for t in self._pending_release if t > now]
        for _ in due:
            blob = self.jpeg() if callable(self.jpeg) else bytes(self.jpeg)
            h = self._next_handle
            self._next_handle += 1
            self._objects[h] = blob
            self._events.append(pe.object_added(h, 0x00010001, len(blob), f"IMG_{h & 0xFFFF:04d}.JPG", parent=0x90000000))


class SimulatedBus(usb.backend.IBackend):
    """A pyusb backend whose bus holds the given simulated cameras."""

    def __init__(self, cameras: list[SimulatedEOS]):
        super().__init__()
        self.cameras = list(cameras)

    # -- descriptors -----------------------------------------------------------------------------
    def enumerate_devices(self):
        return [c for c in self.cameras if c.present()]

    def get_parent(self, dev):
        return None

    def get_device_descriptor(self, dev: SimulatedEOS):
        return _Desc(bLength=18, bDescriptorType=1, bcdUSB=0x0200, bDeviceClass=0, bDeviceSubClass=0,
                     bDeviceProtocol=0, bMaxPacketSize0=64, idVendor=pc.CANON_VENDOR_ID, idProduct=EOS60D_PRODUCT_ID,
                     bcdDevice=0x0002, iManufacturer=1, iProduct=2, iSerialNumber=3, bNumConfigurations=1,
                     address=dev.address, bus=dev.bus, port_number=dev.address, port_numbers=(dev.address,), speed=3)

    def get_configuration_descriptor(self, dev, config):
        return _Desc(bLength=9, bDescriptorType=2, wTotalLength=39, bNumInterfaces=1, bConfigurationValue=1,
                     iConfiguration=0, bmAttributes=0xC0, bMaxPower=1, extra_descriptors=[])

    def get_interface_descriptor(self, dev, intf, alt, config):
        if intf != 0 or alt != 0:
            raise IndexError("no such interface")
        return _Desc(bLength=9, bDescriptorType=4, bInterfaceNumber=0, bAlternateSetting=0, bNumEndpoints=3,
                     bInterfaceClass=pc.USB_CLASS_STILL_IMAGE, bInterfaceSubClass=1, bInterfaceProtocol=1,
                     iInterface=0, extra_descriptors=[])

    def get_endpoint_descriptor(self, dev, ep, intf, alt, config):
        eps = [(0x81, 2, 512), (0x02, 2, 512), (0x83, 3, 8)]
        if ep >= len(eps):
            raise IndexError("no such endpoint")
        addr, attr, mps = eps[ep]
        return _Desc(bLength=7, bDescriptorType=5, bEndpointAddress=addr, bmAttributes=attr, wMaxPacketSize=mps,
                     bInterval=0 if attr == 2 else 16, bRefresh=0, bSynchAddress=0, extra_descriptors=[])

    # -- handles ----------------------------------------------------------------------------------
    def open_device(self, dev: SimulatedEOS):
        dev._check_present()
        return dev

    def close_device(self, dev_handle):
        pass

    def set_configuration(self, dev_handle, config_value):
        dev_handle._check_present()

    def get_configuration(self, dev_handle):
        dev_handle._check_present()
        return 1

    def set_interface_altsetting(self, dev_handle, intf, altsetting):
        pass

    def claim_interface(self, dev_handle, intf):
        dev_handle._check_present()

    def release_interface(self, dev_handle, intf):
        pass

    def is_kernel_driver_active(self, dev_handle, intf):
        return False

    def detach_kernel_driver(self, dev_handle, intf):
        pass

    def clear_halt(self, dev_handle, ep):
        pass

    def reset_device(self, dev_handle):
        dev_handle.control(0x21, pc.CLASS_DEVICE_RESET, 0, 0, b"")

    # -- transfers ---------------------------------------------------------------------------------
    def bulk_write(self, dev_handle: SimulatedEOS, ep, intf, data, timeout):
        if dev_handle.faults.hang:
            time.sleep(min(timeout, 50) / 1e3)
        return dev_handle.write(bytes(data))

    def bulk_read(self, dev_handle: SimulatedEOS, ep, intf, buff, timeout):
        end = time.monotonic() + min(timeout, 2000) / 1e3
        while True:
            try:
                out = dev_handle.read(len(buff))
                break
            except usb.core.USBTimeoutError:
                if time.monotonic() >= end:
                    raise
                time.sleep(0.002)
        buff[: len(out)] = array.array("B", out)
        return len(out)

    def intr_read(self, dev_handle, ep, intf, buff, timeout):
        time.sleep(min(timeout, 10) / 1e3)
        raise usb.core.USBTimeoutError("Operation timed out", errno=errno.ETIMEDOUT)

    def ctrl_transfer(self, dev_handle: SimulatedEOS, bmRequestType, bRequest, wValue, wIndex, data, timeout):
        out = dev_handle.control(bmRequestType, bRequest, wValue, wIndex, bytes(data) if data is not None else b"")
        if isinstance(out, int):
            return out
        n = min(len(out), len(data))
        data[:n] = array.array("B", out[:n])
        return n
