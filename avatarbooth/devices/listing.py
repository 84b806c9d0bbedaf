"""What ``avatarbooth devices`` prints: each camera and depth sensor found, and the launch-file
stanza that uses it (``launch/station.yaml``: the ``dslr_trigger`` / ``depth_grabber`` nodes)."""
from __future__ import annotations

import json

#: depth device kind as listed -> depth_grabber impl word
DEPTH_IMPL = {"realsense": "realsense", "kinect2": "kinect", "orbbec": "orbbec", "azure-kinect": "azure-kinect"}


def _flow(d: dict) -> str:
    """A YAML flow mapping (JSON is YAML): {serial: "X", port: "usb:001,001"}."""
    return "{" + ", ".join(f"{k}: {json.dumps(v)}" for k, v in d.items()) + "}"


def depth_stanza(dev: dict) -> str:
    """The depth_grabber node of a launch file for this listed sensor."""
    params = {"serial": dev.get("serial", "")}
    if dev.get("recorded"):
        params["recorded"] = dev["recorded"]
    params.update(calibration="station/calibration.json", background="station/background.png")
    return (f"- name: depth_grabber\n  impl: {DEPTH_IMPL.get(dev.get('kind'), dev.get('kind'))}\n  restart: never\n"
            f"  params: {_flow(params)}")


def camera_stanza(cams: list[dict]) -> str:
    """The dslr_trigger node for the first two listed cameras (c1 = the first): impl gphoto2 with a
    backend per camera, or impl ptp when both are Canon EOS bodies found by the PTP client."""
    pair = cams[:2]
    if pair and all(c.get("backend") == "ptp" for c in pair):
        serials = {r: c.get("serial", "") for r, c in zip(("c1", "c2"), pair)}
        return f"- name: dslr_trigger\n  impl: ptp\n  restart: never\n  params: {{serials: {_flow(serials)}}}"
    lines = ["- name: dslr_trigger", "  impl: gphoto2", "  restart: never", "  params:", "    cameras:"]
    for role, c in zip(("c1", "c2"), pair + pair[-1:] * (2 - len(pair))):
        spec = {"backend": c.get("backend", "gphoto2"), "serial": c.get("serial", "")}
        if c.get("backend") == "gphoto2" and c.get("port"):
            spec["port"] = c["port"]
        lines.append(f"      {role}: {_flow(spec)}")
    return "\n".join(lines)


def list_recorded_depth(paths) -> list[dict]:
    """Recorded SDK frames (``recorded_sdk``) listed like attached sensors: kind, name, serial, firmware."""
    from avatarbooth.devices.recorded_sdk import read_recording

    out = []
    for path in paths or []:
        entry = {"recorded": str(path)}
        for kind, sdk in (("orbbec", "pyorbbecsdk"), ("azure-kinect", "pyk4a")):
            try:
                _, meta = read_recording(path, sdk)
            except ValueError as exc:
                entry["error"] = str(exc)
                continue
            entry = {"kind": kind, "name": f"{meta.get('device', kind)} (recorded frame)", "serial": meta.get("serial", ""),
                     "firmware": meta.get("firmware", "not recorded"), "recorded": str(path)}
            break
        out.append(entry)
    return out


def devices_text(cameras: list[dict], depth: list[dict]) -> str:
    """The plain-text listing: one line per device, then the stanza to paste into the launch file."""
    lines = [f"cameras: {len(cameras)}"]
    for c in cameras:
        where = c.get("port") or f"bus {c.get('bus', '?')} address {c.get('address', '?')}"
        focal = f"  focal {c['focal_length_mm']:g} mm" if c.get("focal_length_mm") else ""
        batt = c.get("battery") or (f"{c['battery_percent']}%" if c.get("battery_percent") is not None else "?")
        firmware = c.get("firmware") or c.get("device_version") or "?"
        lines.append(f"  [{c.get('backend', 'ptp')}] {c.get('model', '?')}  serial {c.get('serial', '?')}  firmware {firmware}  "
                     f"{where}  battery {batt}{focal}  {c.get('error', '')}".rstrip())
    if cameras and not all("error" in c for c in cameras):
        lines += ["  launch-file stanza:"] + ["    " + s for s in camera_stanza([c for c in cameras if "error" not in c]).splitlines()]
    lines.append(f"depth sensors: {len(depth)}")
    for d in depth:
        lines.append(f"  [{d.get('kind', '?')}] {d.get('name', d.get('kind'))}  serial {d.get('serial', '?')}  "
                     f"firmware {d.get('firmware', '?')}  {d.get('error', '')}".rstrip())
        if "error" not in d:
            lines += ["    " + s for s in depth_stanza(d).splitlines()]
    return "\n".join(lines)
