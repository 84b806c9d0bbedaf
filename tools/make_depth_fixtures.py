"""Writes the recorded depth-SDK frames the tests replay (tests/fixtures/depth/): an empty booth -
floor and back wall - seen by a sensor 1.05 m above the floor, tilted 8 degrees down, the wall 3.2 m
away, in each SDK's native layout (``avatarbooth.devices.recorded_sdk``).

* ``orbbec_femto_nfov_binned``: pyorbbecsdk, Y16 320x288 (the Femto's NFOV 2x2-binned mode) with a
  depth scale of 0.5 mm per unit, so the decode's scaling is exercised.
* ``azure_kinect_nfov_binned``: pyk4a, uint16 mm 320x288 (NFOV_2X2BINNED) with the colour
  registered to depth (``transformed_color``, BGRA): floor grey, wall beige.

The intrinsics are typical values of those modes, not a particular unit's factory calibration.
Run: python tools/make_depth_fixtures.py [OUT_DIR]
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from avatarbooth.devices.recorded_sdk import synthetic_room_depth, write_recording

SCENE = {"height_m": 1.05, "tilt_deg": -8.0, "wall_m": 3.2}
SIZE = (320, 288)


def holes(shape) -> np.ndarray:
    """A fixed sparse pattern of pixels without a reading (ToF dropouts), ~2 %."""
    idx = np.arange(shape[0] * shape[1]).reshape(shape)
    return (idx * 2654435761 % 97) < 2


def orbbec(out: Path) -> None:
    fx, fy, cx, cy = 252.3, 252.4, 160.6, 166.2
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    mm = synthetic_room_depth(K, SIZE, **SCENE)
    scale_mm = 0.5
    raw = np.rint(mm / scale_mm).astype(np.uint16)
    raw[holes(raw.shape)] = 0
    intr = {"fx": fx, "fy": fy, "cx": cx, "cy": cy, "width": SIZE[0], "height": SIZE[1]}
    dist = {"k1": 0.41, "k2": -0.02, "k3": -0.001, "k4": 0.75, "k5": 0.05, "k6": -0.01, "p1": 0.0001, "p2": -0.00004}
    meta = {"sdk": "pyorbbecsdk", "device": "Orbbec Femto Bolt", "serial": "CL8F25300EX", "firmware": "1.0.9",
            "format": "Y16", "depth_scale": scale_mm, "timestamp_us": 1234567, "aligned_to_colour": False,
            "camera_param": {"depth_intrinsic": intr, "depth_distortion": dist,
                             "rgb_intrinsic": intr, "rgb_distortion": dist},
            "scene": SCENE, "note": "synthetic frame (tools/make_depth_fixtures.py); typical intrinsics, not a unit's"}
    write_recording(out / "orbbec_femto_nfov_binned", raw, meta)


def azure_kinect(out: Path) -> None:
    fx, fy, cx, cy = 252.1, 252.2, 160.3, 164.8
    K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]]
    mm = synthetic_room_depth(np.array(K), SIZE, **SCENE)
    depth = np.rint(mm).astype(np.uint16)
    depth[holes(depth.shape)] = 0
    up = -np.cos(np.radians(SCENE["tilt_deg"]))
    v = np.arange(SIZE[1])[:, None] * np.ones((1, SIZE[0]))
    ray_y = (v - cy) / fy
    floor = (up * ray_y + np.sin(np.radians(SCENE["tilt_deg"]))) < 0
    floor &= (depth < np.rint(SCENE["wall_m"] * 1000 / (np.sin(np.radians(SCENE["tilt_deg"])) * ray_y
                                                        + np.cos(np.radians(SCENE["tilt_deg"])))))
    bgra = np.empty(SIZE[::-1] + (4,), np.uint8)
    bgra[...] = (150, 190, 220, 255)            # wall: beige (B, G, R, A)
    bgra[floor] = (128, 128, 128, 255)          # floor: grey
    bgra[depth == 0] = 0                        # no depth: nothing registered there
    meta = {"sdk": "pyk4a", "device": "Azure Kinect DK", "serial": "000123201712", "depth_mode": "NFOV_2X2BINNED",
            "depth_timestamp_usec": 7654321,
            "calibration": {"depth": {"camera_matrix": K, "distortion": [0.45, -0.01, 0.0002, -0.0001, 0.0, 0.78, 0.06, -0.005]}},
            "scene": SCENE, "note": "synthetic frame (tools/make_depth_fixtures.py); typical intrinsics, not a unit's"}
    write_recording(out / "azure_kinect_nfov_binned", depth, meta, colour=bgra)


if __name__ == "__main__":
    target = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).resolve().parents[1] / "tests" / "fixtures" / "depth"
    orbbec(target)
    azure_kinect(target)
    for f in sorted(target.iterdir()):
        print(f"{f.name}: {f.stat().st_size} bytes")
