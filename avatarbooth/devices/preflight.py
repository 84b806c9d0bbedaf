"""Check a launch file's device nodes against what is attached, naming every missing device.

``missing_devices(launch_dict)`` runs each device node's own setup checks (``dslr_trigger`` impl
``ptp``, ``depth_grabber`` impl ``realsense``/``kinect``) without starting the station and returns
one sentence per problem - all of them, not just the first. ``avatarbooth devices --check FILE``
prints them; a launcher can call it before spawning the processes.
"""
from __future__ import annotations

from pathlib import Path

DEVICE_IMPLS = {("dslr_trigger", "ptp"): "avatarbooth.nodes.dslr_trigger.ptp:DSLRTriggerPTP",
                ("depth_grabber", "realsense"): "avatarbooth.nodes.depth_grabber.realsense:DepthGrabberRealSense",
                ("depth_grabber", "kinect"): "avatarbooth.nodes.depth_grabber.kinect:DepthGrabberKinect"}


def _substitute(value, station: dict):
    if isinstance(value, str):
        for key in ("out", "store"):
            value = value.replace("${" + key + "}", str(station.get(key, key)))
        return value
    if isinstance(value, dict):
        return {k: _substitute(v, station) for k, v in value.items()}
    if isinstance(value, list):
        return [_substitute(v, station) for v in value]
    return value


def missing_devices(launch: dict, usb_backend=None) -> list[str]:
    """Every device problem of the launch file's device nodes (empty list = all present)."""
    import importlib

    station = launch.get("station") or {}
    problems = []
    for nd in launch.get("nodes") or []:
        target = DEVICE_IMPLS.get((nd.get("name"), nd.get("impl")))
        if target is None:
            continue
        mod, _, cls = target.partition(":")
        node_cls = getattr(importlib.import_module(mod), cls)
        params = _substitute(dict(nd.get("params") or {}), station)
        if usb_backend is not None and nd.get("impl") == "ptp":
            params["usb_backend"] = usb_backend
        node = node_cls(params)
        try:
            node.setup()
        except Exception as exc:  # noqa: BLE001 - each setup error is one operator-facing sentence
            problems.append(str(exc))
        finally:
            try:
                node.teardown()
            except Exception:  # noqa: BLE001
                pass
    return problems


def missing_devices_in_file(path: str | Path, usb_backend=None) -> list[str]:
    import yaml

    return missing_devices(yaml.safe_load(Path(path).read_text()) or {}, usb_backend)
