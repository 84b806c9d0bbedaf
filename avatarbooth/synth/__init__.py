"""Synthetic captures with ground truth: the station of paper §3 rendered around
subjects made from the template rig, in the recording format of DESIGN.md.

``avatarbooth synth --out DIR --count N --seed S [--faces DIR]`` (see :mod:`.commands`).
"""
from __future__ import annotations

from avatarbooth.synth.station import station_calibration  # noqa: F401

__all__ = ["station_calibration", "synthesize", "synthesize_capture"]


def __getattr__(name):
    if name in ("synthesize_capture", "SynthOptions"):
        from avatarbooth.synth import capture

        return getattr(capture, name)
    if name == "synthesize":
        from avatarbooth.synth.commands import synthesize

        return synthesize
    raise AttributeError(name)
