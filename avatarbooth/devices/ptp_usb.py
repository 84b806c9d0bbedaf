"""PTP transactions over USB bulk endpoints with pyusb (paper §3: DSLRs over USB 2).

One transaction = command container out, optional data phase (out or in), response container in,
all with the same transaction id. A data container whose length is a multiple of the endpoint's
max packet size is followed by a zero-length packet, which is read and dropped. Errors:

* :class:`PTPResponseError` - the camera answered with a response code other than OK
  (``.code``, e.g. 0x2019 DeviceBusy);
* :class:`PTPDisconnected` - the device is gone from the bus (ENODEV / EIO / pipe errors);
* :class:`PTPTimeout` - nothing (or only part of a container) arrived within the timeout; the
  transport has already sent the class Cancel Request and waited for the device to be ready.
"""
from __future__ import annotations

import errno
import struct
import threading
import time
from dataclasses import dataclass

from avatarbooth.devices import ptp_codec as pc


PTPError = pc.PTPError   # any failure of a PTP exchange (defined beside the codec's PTPFormatError)


class PTPResponseError(PTPError):
    def __init__(self, op: int, code: int, params: tuple = ()):
        self.op, self.code, self.params = op, code, params
        name = pc.RC_NAMES.get(code, f"0x{code:04X}")
        super().__init__(f"{pc.OC_NAMES.get(op, f'0x{op:04X}')} answered {name} (0x{code:04X})")


class PTPDisconnected(PTPError):
    """The camera dropped off the bus."""


class PTPTimeout(PTPError):
    """The camera did not answer (or cut a transfer short) within the timeout."""


@dataclass
class Result:
    """A finished transaction: response code and params, and the data received (``b""`` if none)."""

    code: int
    params: tuple[int, ...]
    data: bytes


#: the largest container accepted (an 18 MP JPEG is ~10 MB, a RAW ~30 MB; more is a corrupt length field)
MAX_CONTAINER_BYTES = 256 << 20
#: the most asked of one bulk read (pyusb allocates the whole buffer before the transfer)
READ_CHUNK_BYTES = 4 << 20

_GONE_ERRNOS = {errno.ENODEV, errno.EIO, errno.EPIPE, errno.ENOENT, errno.ESHUTDOWN}


def _is_timeout(exc: Exception) -> bool:
    import usb.core

    return isinstance(exc, usb.core.USBTimeoutError) or getattr(exc, "errno", None) in (errno.ETIMEDOUT, 110)


class PTPUSBTransport:
    """PTP over the bulk endpoints of one pyusb ``usb.core.Device`` with a still-image interface."""

    def __init__(self, device, timeout_ms: int = 5000):
        import usb.util

        self.device = device
        self.timeout_ms = int(timeout_ms)
        self._lock = threading.Lock()
        self._tid = 0
        self._surplus = b""
        try:
            try:
                device.get_active_configuration()
            except Exception:  # noqa: BLE001 - unconfigured device: choose the first configuration
                device.set_configuration()
            cfg = device.get_active_configuration()
            intf = usb.util.find_descriptor(cfg, bInterfaceClass=pc.USB_CLASS_STILL_IMAGE)
            if intf is None:
                raise PTPError("the USB device has no still-image (PTP) interface")
            self.interface = intf.bInterfaceNumber
            try:
                if device.is_kernel_driver_active(self.interface):
                    device.detach_kernel_driver(self.interface)
            except (NotImplementedError, Exception):  # noqa: BLE001 - not on every OS/backend
                pass
            usb.util.claim_interface(device, self.interface)

            def ep(direction, etype):
                return usb.util.find_descriptor(
                    intf, custom_match=lambda e: usb.util.endpoint_direction(e.bEndpointAddress) == direction
                    and usb.util.endpoint_type(e.bmAttributes) == etype)

            self.ep_in = ep(usb.util.ENDPOINT_IN, usb.util.ENDPOINT_TYPE_BULK)
            self.ep_out = ep(usb.util.ENDPOINT_OUT, usb.util.ENDPOINT_TYPE_BULK)
            self.ep_int = ep(usb.util.ENDPOINT_IN, usb.util.ENDPOINT_TYPE_INTR)
            if self.ep_in is None or self.ep_out is None:
                raise PTPError("the still-image interface lacks its bulk endpoints")
            self.max_packet = int(self.ep_in.wMaxPacketSize) or 512
        except PTPError:
            raise
        except Exception as exc:  # noqa: BLE001
            raise self._wrap(exc, "opening the USB interface") from exc

    # -- low level ------------------------------------------------------------------------
    def _wrap(self, exc: Exception, what: str) -> PTPError:
        if _is_timeout(exc):
            return PTPTimeout(f"timed out {what}")
        if getattr(exc, "errno", None) == errno.EBUSY:
            return PTPError(f"the camera is held by another program ({exc}): stop gphoto2, EOS Utility or the desktop's "
                            "camera monitor (gvfs-gphoto2-volume-monitor) and try again")
        if getattr(exc, "errno", None) in (errno.EACCES, errno.EPERM):
            return PTPError(f"no permission to use the camera's USB device ({exc}): add a udev rule for vendor 04a9 "
                            "(libgphoto2 ships one) or add the user to the plugdev group")
        if getattr(exc, "errno", None) in _GONE_ERRNOS or "No such device" in str(exc):
            return PTPDisconnected(f"USB device gone while {what}: {exc}")
        return PTPError(f"USB error while {what}: {exc}")

    def _write(self, buf: bytes, what: str) -> None:
        try:
            n = self.device.write(self.ep_out.bEndpointAddress, buf, self.timeout_ms)
        except Exception as exc:  # noqa: BLE001
            raise self._wrap(exc, what) from exc
        if n != len(buf):
            raise PTPTimeout(f"short write while {what}: {n} of {len(buf)} bytes")

    def _read(self, size: int, what: str, timeout_ms: int | None = None) -> bytes:
        try:
            arr = self.device.read(self.ep_in.bEndpointAddress, size, timeout_ms or self.timeout_ms)
        except Exception as exc:  # noqa: BLE001
            raise self._wrap(exc, what) from exc
        return bytes(arr)

    def _read_container(self, what: str) -> bytes:
        """Read one whole container (header first, then the rest by its length field).

        A device that sends no zero-length packet after a data phase of whole packets lets the
        response run into the same read; the surplus is kept for the next container."""
        first, self._surplus = self._surplus, b""
        while len(first) < pc.HEADER_SIZE:
            first += self._read(self.max_packet * 64, what)  # (a stray zero-length packet adds nothing)
        length = pc.decode_header(first)[0]
        if length < pc.HEADER_SIZE:
            raise pc.PTPFormatError(f"{what}: container length field {length} is shorter than its header")
        if length > MAX_CONTAINER_BYTES:
            self._surplus = b""
            raise pc.PTPFormatError(f"{what}: container length field {length} is beyond any EOS dataset "
                                    f"({MAX_CONTAINER_BYTES >> 20} MB); the transfer is corrupt — reconnect the camera")
        if len(first) > length:
            first, self._surplus = first[:length], first[length:]
        chunks, got = [first], len(first)
        while got < length:
            want = min(READ_CHUNK_BYTES, length - got)   # bounded: the read buffer is allocated at this size
            chunk = self._read(max(self.max_packet, ((want + self.max_packet - 1) // self.max_packet) * self.max_packet),
                               f"{what} ({got} of {length} bytes received)")
            if not chunk:
                break
            chunks.append(chunk)
            got += len(chunk)
        buf = b"".join(chunks)
        if len(buf) != length:
            raise PTPTimeout(f"{what}: transfer cut short ({len(buf)} of {length} bytes)")
        if length % self.max_packet == 0 and not self._surplus:
            try:  # the zero-length packet that ends a transfer of whole packets (or, without one, the next container)
                self._surplus = self._read(self.max_packet * 64, what, timeout_ms=50)
            except PTPTimeout:
                pass
        return buf

    # -- class requests (USB Still Image Capture Device Definition §5.2) ------------------------
    def cancel_and_wait_ready(self, tid: int, wait_s: float = 2.0) -> bool:
        """Cancel Request for ``tid``, drain the pipe, poll Get Device Status until OK."""
        try:
            self.device.ctrl_transfer(0x21, pc.CLASS_CANCEL_REQUEST, 0, self.interface,
                                      struct.pack("<HI", pc.CANCEL_CODE, tid), 500)
        except Exception:  # noqa: BLE001
            pass
        for _ in range(8):  # drop whatever the camera still had queued
            try:
                if not self._read(self.max_packet * 64, "draining", timeout_ms=20):
                    continue
            except PTPError:
                break
        end = time.monotonic() + wait_s
        while time.monotonic() < end:
            try:
                st = bytes(self.device.ctrl_transfer(0xA1, pc.CLASS_GET_DEVICE_STATUS, 0, self.interface, 20, 500))
                if len(st) >= 4 and struct.unpack_from("<H", st, 2)[0] == pc.RC.OK:
                    return True
            except Exception:  # noqa: BLE001
                return False
            time.sleep(0.01)
        return False

    # -- transactions ---------------------------------------------------------------------
    def transaction(self, op: int, params: tuple[int, ...] = (), data_out: bytes | None = None,
                    data_in: bool = False, check: bool = True) -> Result:
        """Run one PTP transaction; raise PTPResponseError unless the response is OK (when ``check``)."""
        name = pc.OC_NAMES.get(op, f"0x{op:04X}")
        with self._lock:
            tid = self._tid
            self._tid = (self._tid + 1) & 0xFFFFFFFF
            try:
                self._write(pc.command(op, tid, *params), f"sending {name}")
                payload = b""
                if data_out is not None:
                    self._write(pc.data(op, tid, data_out), f"sending {name} data")
                buf = self._read_container(f"reading {name} {'data' if data_in else 'response'}")
                c = pc.decode_container(buf)
                if c.type == pc.DATA:
                    payload = c.payload
                    c = pc.decode_container(self._read_container(f"reading {name} response"))
                if c.type != pc.RESPONSE:
                    raise PTPError(f"{name}: expected a response container, got {c.kind}")
            except PTPTimeout:
                self._surplus = b""
                self.cancel_and_wait_ready(tid)
                raise
        if check and c.code != pc.RC.OK:
            raise PTPResponseError(op, c.code, c.params)
        return Result(c.code, c.params, payload)

    def close(self) -> None:
        import usb.util

        try:
            usb.util.release_interface(self.device, self.interface)
            usb.util.dispose_resources(self.device)
        except Exception:  # noqa: BLE001
            pass
