"""Check a station's device nodes against what is attached, naming every missing device.

``missing_devices(launch_dict)`` runs each device node's own setup checks (``dslr_trigger`` impl
``ptp``, ``depth_grabber`` impl ``realsense``/``kinect``) without starting the station and returns
one sentence per problem - all of them, not just the first. ``avatarbooth devices --check FILE``
prints them; the launcher calls ``device_problems`` on its parsed nodes before it spawns any
process, so a station launched with devices missing fails fast naming each of them.
"""
from __future__ import annotations

from pathlib import Path

DEVICE_IMPLS = {("dslr_trigger", "ptp"): "avatarbooth.nodes.dslr_trigger.ptp:DSLRTriggerPTP",
                ("dslr_trigger", "gphoto2"): "avatarbooth.nodes.dslr_trigger.gphoto2:DSLRTriggerGPhoto",
                ("depth_grabber", "realsense"): "avatarbooth.nodes.depth_grabber.realsense:DepthGrabberRealSense",
                ("depth_grabber", "kinect"): "avatarbooth.nodes.depth_grabber.kinect:DepthGrabberKinect",
                ("depth_grabber", "orbbec"): "avatarbooth.nodes.depth_grabber.orbbec:DepthGrabberOrbbec",
                ("depth_grabber", "azure-kinect"): "avatarbooth.nodes.depth_grabber.azure_kinect:DepthGrabberAzureKinect"}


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


def _setup_problem(node_cls, params: dict, usb_backend=None) -> str | None:
    """Run one device node's ``setup()`` (then ``teardown()``); its error text, or None when it is ready."""
    params = dict(params)
    if usb_backend is not None:
        params["usb_backend"] = usb_backend
    node = node_cls(params)
    try:
        node.setup()
    except Exception as exc:  # noqa: BLE001 - each setup error is one operator-facing sentence
        return str(exc)
    finally:
        try:
            node.teardown()
        except Exception:  # noqa: BLE001
            pass
    return None


def _device_classes() -> set:
    from avatarbooth.runtime.worker import resolve_node_class

    return {resolve_node_class(target) for target in DEVICE_IMPLS.values()}


def device_problems(nodes, usb_backend=None) -> list[str]:
    """Every device problem of ``nodes`` = [(node class, params)] (the launcher's resolved nodes);
    nodes that are not device implementations are skipped."""
    devices = _device_classes()
    problems = []
    for node_cls, params in nodes:
        if node_cls in devices:
            problem = _setup_problem(node_cls, params, usb_backend if node_cls.__module__.endswith((".ptp", ".gphoto2")) else None)
            if problem:
                problems.append(problem)
    return problems


def missing_devices(launch: dict, usb_backend=None) -> list[str]:
    """Every device problem of the launch file's device nodes (empty list = all present)."""
    from avatarbooth.runtime.worker import resolve_node_class

    station = launch.get("station") or {}
    nodes = []
    for nd in launch.get("nodes") or []:
        target = DEVICE_IMPLS.get((nd.get("name"), nd.get("impl")))
        if target is not None:
            nodes.append((resolve_node_class(target), _substitute(dict(nd.get("params") or {}), station)))
    return device_problems(nodes, usb_backend)


def missing_devices_in_file(path: str | Path, usb_backend=None) -> list[str]:
    import yaml

    return missing_devices(yaml.safe_load(Path(path).read_text()) or {}, usb_backend)
