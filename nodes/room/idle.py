"""The room's idle body clip: a generated VRM Animation (.vrma) of quiet breathing and a slow
weight shift on the VRM humanoid (paper §6.2, "pre-generated body animation").

The clip is a glTF 2.0 binary with the ``VRMC_vrm_animation`` extension: one node per humanoid
bone in the VRM T-pose rest (identity rotations, so every keyframe rotation is the bone's
normalized local rotation), and one animation whose channels turn those nodes. Everything is a
function of time, made here; the file is ours (Apache-2.0, like the project).

    python -m avatarbooth.nodes.room.idle OUT.vrma        # what nodes/room/static/idle.vrma is
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from avatarbooth.gltf.glb import FLOAT, BufferLayout, accessor, pack_glb

#: seconds of one loop (breathing period 4 s, the weight shift 8 s: the clip repeats seamlessly)
DURATION_S = 8.0
FPS = 15
#: humanoid bones of the clip: name, parent, rest offset from the parent (metres, VRM: +Y up,
#: the avatar faces +Z, its left is +X); a 1.75 m adult
BONES = [
    ("hips", None, (0.0, 0.95, 0.0)),
    ("spine", "hips", (0.0, 0.10, 0.0)),
    ("chest", "spine", (0.0, 0.14, 0.0)),
    ("upperChest", "chest", (0.0, 0.12, 0.0)),
    ("neck", "upperChest", (0.0, 0.12, 0.0)),
    ("head", "neck", (0.0, 0.10, 0.0)),
    ("leftShoulder", "upperChest", (0.03, 0.09, 0.0)),
    ("leftUpperArm", "leftShoulder", (0.14, 0.0, 0.0)),
    ("leftLowerArm", "leftUpperArm", (0.27, 0.0, 0.0)),
    ("leftHand", "leftLowerArm", (0.25, 0.0, 0.0)),
    ("rightShoulder", "upperChest", (-0.03, 0.09, 0.0)),
    ("rightUpperArm", "rightShoulder", (-0.14, 0.0, 0.0)),
    ("rightLowerArm", "rightUpperArm", (-0.27, 0.0, 0.0)),
    ("rightHand", "rightLowerArm", (-0.25, 0.0, 0.0)),
    ("leftUpperLeg", "hips", (0.09, -0.05, 0.0)),
    ("leftLowerLeg", "leftUpperLeg", (0.0, -0.42, 0.0)),
    ("leftFoot", "leftLowerLeg", (0.0, -0.42, 0.0)),
    ("rightUpperLeg", "hips", (-0.09, -0.05, 0.0)),
    ("rightLowerLeg", "rightUpperLeg", (0.0, -0.42, 0.0)),
    ("rightFoot", "rightLowerLeg", (0.0, -0.42, 0.0)),
]


def euler_xyz_to_quat(x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Quaternions (N, 4) as glTF stores them (x, y, z, w) of intrinsic X-then-Y-then-Z rotations
    (three.js Euler order 'XYZ') by the angles x, y, z (N,) in radians."""
    cx, sx = np.cos(x / 2), np.sin(x / 2)
    cy, sy = np.cos(y / 2), np.sin(y / 2)
    cz, sz = np.cos(z / 2), np.sin(z / 2)
    return np.stack([sx * cy * cz + cx * sy * sz, cx * sy * cz - sx * cy * sz,
                     cx * cy * sz + sx * sy * cz, cx * cy * cz - sx * sy * sz], axis=1)


def idle_curves(t: np.ndarray) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """The idle pose over time ``t`` (N,) seconds: {bone: (N, 4) quaternion} of normalized local
    rotations and the hips' position (N, 3) in metres.

    Breathing (period 4 s): the chest and upper chest pitch back by up to 1.2° and the shoulders
    lift; the weight shift (period 8 s): the hips sway 1.5 cm sideways and roll 2°, the spine
    counter-rolls so the head stays over the feet, the knee of the loaded leg stays straight while
    the other bends slightly. The arms hang ~72° below the T-pose, elbows a little bent."""
    t = np.asarray(t, np.float64)
    zero = np.zeros_like(t)
    breath = 0.5 - 0.5 * np.cos(2 * np.pi * t / 4.0)          # 0 → 1 → 0 every 4 s
    shift = np.sin(2 * np.pi * t / 8.0)                        # −1 … 1 every 8 s
    d = np.deg2rad
    rot = {
        "hips": euler_xyz_to_quat(zero, d(2.0) * shift, d(2.0) * shift),
        "spine": euler_xyz_to_quat(d(-0.6) * breath, d(-1.0) * shift, d(-1.5) * shift),
        "chest": euler_xyz_to_quat(d(-1.2) * breath, zero, d(-0.8) * shift),
        "upperChest": euler_xyz_to_quat(d(-1.0) * breath, zero, zero),
        "neck": euler_xyz_to_quat(d(0.8) * breath, d(-1.0) * shift, d(0.5) * shift),
        "head": euler_xyz_to_quat(d(1.0) * breath, d(1.5) * np.sin(2 * np.pi * t / 8.0 + 1.0), zero),
        "leftShoulder": euler_xyz_to_quat(zero, zero, d(1.5) * breath),
        "rightShoulder": euler_xyz_to_quat(zero, zero, d(-1.5) * breath),
        "leftUpperArm": euler_xyz_to_quat(d(4.0) + zero, zero, d(-72.0) + d(1.5) * breath),
        "rightUpperArm": euler_xyz_to_quat(d(4.0) + zero, zero, d(72.0) - d(1.5) * breath),
        "leftLowerArm": euler_xyz_to_quat(zero, d(-12.0) + zero, zero),
        "rightLowerArm": euler_xyz_to_quat(zero, d(12.0) + zero, zero),
        "leftUpperLeg": euler_xyz_to_quat(d(-2.0) * np.clip(-shift, 0, 1), zero, d(-2.0) * shift),
        "rightUpperLeg": euler_xyz_to_quat(d(-2.0) * np.clip(shift, 0, 1), zero, d(-2.0) * shift),
        "leftLowerLeg": euler_xyz_to_quat(d(4.0) * np.clip(-shift, 0, 1), zero, zero),
        "rightLowerLeg": euler_xyz_to_quat(d(4.0) * np.clip(shift, 0, 1), zero, zero),
        "leftFoot": euler_xyz_to_quat(d(-2.0) * np.clip(-shift, 0, 1), zero, d(2.0) * shift),
        "rightFoot": euler_xyz_to_quat(d(-2.0) * np.clip(shift, 0, 1), zero, d(2.0) * shift),
    }
    hips_y = BONES[0][2][1]
    hips = np.stack([0.015 * shift, hips_y - 0.004 * np.abs(shift), zero], axis=1)
    return rot, hips


def idle_vrma(duration_s: float = DURATION_S, fps: int = FPS) -> bytes:
    """The idle clip as .vrma bytes (glTF binary with VRMC_vrm_animation 1.0), deterministic."""
    n = int(round(duration_s * fps)) + 1
    times = np.linspace(0.0, duration_s, n).astype(np.float32)
    rot, hips = idle_curves(times.astype(np.float64))
    index = {name: i for i, (name, _, _) in enumerate(BONES)}
    nodes = [{"name": name, "translation": [float(v) for v in off]} for name, _, off in BONES]
    for name, parent, _ in BONES:
        if parent is not None:
            nodes[index[parent]].setdefault("children", []).append(index[name])
    buf = BufferLayout()
    accessors = [accessor(buf.add(times), FLOAT, n, "SCALAR", vmin=[times.min()], vmax=[times.max()])]
    samplers, channels = [], []
    for name, q in rot.items():
        accessors.append(accessor(buf.add(q.astype(np.float32)), FLOAT, n, "VEC4"))
        samplers.append({"input": 0, "output": len(accessors) - 1, "interpolation": "LINEAR"})
        channels.append({"sampler": len(samplers) - 1, "target": {"node": index[name], "path": "rotation"}})
    accessors.append(accessor(buf.add(hips.astype(np.float32)), FLOAT, n, "VEC3"))
    samplers.append({"input": 0, "output": len(accessors) - 1, "interpolation": "LINEAR"})
    channels.append({"sampler": len(samplers) - 1, "target": {"node": index["hips"], "path": "translation"}})
    binary = buf.tobytes()
    doc = {
        "asset": {"version": "2.0", "generator": "avatarbooth room idle (Apache-2.0)"},
        "extensionsUsed": ["VRMC_vrm_animation"],
        "extensions": {"VRMC_vrm_animation": {
            "specVersion": "1.0",
            "humanoid": {"humanBones": {name: {"node": i} for i, (name, _, _) in enumerate(BONES)}}}},
        "scene": 0, "scenes": [{"nodes": [0]}], "nodes": nodes,
        "buffers": [{"byteLength": len(binary)}], "bufferViews": buf.views, "accessors": accessors,
        "animations": [{"name": "idle", "samplers": samplers, "channels": channels}],
    }
    return pack_glb(doc, binary)


#: the committed clip the page plays (regenerate with ``python -m avatarbooth.nodes.room.idle``)
IDLE_FILE = Path(__file__).resolve().parent / "static" / "idle.vrma"


def main(argv: list[str] | None = None) -> int:
    from avatarbooth.recording import write_bytes_atomic

    argv = sys.argv[1:] if argv is None else argv
    out = Path(argv[0]) if argv else IDLE_FILE
    data = idle_vrma()
    write_bytes_atomic(out, data)
    print(f"{out}: {len(data)} bytes, {DURATION_S:.0f} s at {FPS} fps")
    return 0


if __name__ == "__main__":
    sys.exit(main())
