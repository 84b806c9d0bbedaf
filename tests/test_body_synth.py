"""A small synthetic depth-capture generator for the body fitter's tests (and its own checks).

``fake_rig()`` is a stand-in with the rig API the body fitter uses (``parts``, ``face_names``,
``body_names``, ``body_mesh(w, v, height_m)``, ``version``): a 2.00 m T-pose figure of ellipsoids
and capsules with four body shapes that widen the chest, waist and hips and a "female" one.
``depth_capture(rig, height_m)`` renders a rig's body into the reference depth camera in front of
an empty station (floor + wall) with Kinect-like noise, flying pixels and missing readings.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from avatarbooth.nodes.body_fitter.render import body_triangles, default_depth_camera, render_depth, render_depth_numpy, simulate_depth_frame, station_plate


@dataclass
class _Part:
    name: str
    vertices: slice
    triangles: np.ndarray
    material: str


class FakeRig:
    """A geometric stand-in for avatarbooth.rig (only what the body fitter touches)."""

    version = "fake-1"
    height_m = 2.0
    face_names = [f"f{i}" for i in range(14)] + ["head_size"]
    body_names = ["torso_upper", "torso_middle", "torso_lower", "female"]

    def __init__(self):
        import trimesh

        meshes = []

        def add(mesh, name):
            meshes.append((name, mesh))

        head = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
        head.apply_scale([0.085, 0.12, 0.105])
        head.apply_translation([0.0, 2.0 - 0.12, -0.01])
        add(head, "head")
        neck = trimesh.creation.cylinder(radius=0.055, height=0.16, sections=24)
        neck.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
        neck.apply_translation([0, 1.74, -0.01])
        add(neck, "body")
        torso = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
        torso.apply_scale([0.19, 0.34, 0.12])
        torso.apply_translation([0, 1.34, 0.0])
        add(torso, "body")
        for sx in (-1, 1):
            arm = trimesh.creation.capsule(height=0.78, radius=0.05, count=[16, 16])
            arm.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
            arm.apply_translation([sx * (0.17 + 0.39), 1.61, -0.01])
            add(arm, "body")
            leg = trimesh.creation.capsule(height=0.92, radius=0.075, count=[16, 16])
            leg.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
            leg.apply_translation([sx * 0.10, 0.085 + 0.46, 0.0])
            add(leg, "body")
            foot = trimesh.creation.box(extents=[0.09, 0.07, 0.26])
            foot.apply_translation([sx * 0.10, 0.035, 0.06])
            add(foot, "body")
        verts, tris, parts = [], [], {}
        off = 0
        for i, (name, m) in enumerate(meshes):
            v = np.asarray(m.vertices, np.float32)
            t = np.asarray(m.faces, np.int32) + off
            verts.append(v)
            tris.append(t)
            parts[f"{name}_{i}"] = _Part(name, slice(off, off + len(v)), t, "face" if name == "head" else "body")
            off += len(v)
        self.neutral = np.concatenate(verts)
        self.parts = parts
        V = len(self.neutral)
        y = self.neutral[:, 1]
        x = self.neutral[:, 0]
        torso_idx = np.zeros(V, bool)
        for p in parts.values():
            if p.name == "body":
                sl = p.vertices
                vv = self.neutral[sl]
                torso_idx[sl] = (np.abs(vv[:, 0]) < 0.25) & (vv[:, 1] > 0.95) & (vv[:, 1] < 1.70)
        def bump(centre, sigma, gain):
            d = np.zeros((V, 3), np.float32)
            wgt = np.exp(-0.5 * ((y - centre) / sigma) ** 2) * torso_idx
            d[:, 0] = gain * wgt * x
            d[:, 2] = 0.6 * gain * wgt * self.neutral[:, 2]
            return d
        self.body_deltas = np.stack([
            bump(1.47, 0.07, 0.35), bump(1.30, 0.07, 0.45), bump(1.12, 0.07, 0.40),
            bump(1.30, 0.06, -0.12) + bump(1.10, 0.06, 0.15),
        ]).astype(np.float32)
        self.face_deltas = np.zeros((15, V, 3), np.float32)

    def body_mesh(self, w, v, height_m=None):
        verts = self.neutral + np.tensordot(np.asarray(v, np.float32), self.body_deltas, axes=1)
        if height_m is not None:
            verts = verts * (float(height_m) / self.height_m)
        return verts.astype(np.float32)


_FAKE = None


def fake_rig() -> FakeRig:
    global _FAKE
    if _FAKE is None:
        _FAKE = FakeRig()
    return _FAKE


def depth_capture(rig, height_m: float, v=None, camera=None, seed: int = 0, noise: bool = True,
                  shift=(0.0, 0.0), wall_z: float = -1.2):
    """(depth, background, camera) uint16 mm of ``rig.body_mesh(0, v, height_m)`` on the mark.

    ``shift`` moves the subject (x, z) metres off the mark.
    """
    camera = camera or default_depth_camera()
    w = np.zeros(len(rig.face_names))
    v = np.zeros(len(rig.body_names)) if v is None else np.asarray(v, float)
    verts = rig.body_mesh(w, v, height_m=height_m).astype(np.float64)
    verts[:, 0] += shift[0]
    verts[:, 2] += shift[1]
    z = render_depth(verts, body_triangles(rig), camera)
    plate = station_plate(camera, wall_z=wall_z)
    d, bg = simulate_depth_frame(z, plate, np.random.default_rng(seed), noise=noise)
    return d, bg, camera


def true_top(rig, height_m, v=None) -> float:
    w = np.zeros(len(rig.face_names))
    v = np.zeros(len(rig.body_names)) if v is None else v
    return float(rig.body_mesh(w, v, height_m=height_m)[:, 1].max())


def test_generator_renders_body_in_front_of_plate():
    rig = fake_rig()
    d, bg, cam = depth_capture(rig, 1.75, noise=False)
    assert d.shape == (424, 512) and d.dtype == np.uint16
    nearer = (bg.astype(int) - d.astype(int)) > 50
    assert 5000 < nearer.sum() < 60000            # a body's worth of pixels
    rows = np.flatnonzero(nearer.any(axis=1))
    # the projected top of the head is where the camera predicts (within a few pixels)
    top = cam.project(np.array([[0.0, true_top(rig, 1.75), -0.01]]))[0, 1]
    assert abs(rows[0] - top) < 6


def test_fast_rasterizer_matches_the_numpy_reference():
    rig = fake_rig()
    cam = default_depth_camera()
    verts = rig.body_mesh(np.zeros(15), np.zeros(4), height_m=1.7).astype(np.float64)
    verts[:, 0] += 0.05                                    # off-centre: exercises the principal point
    tris = body_triangles(rig)
    a, b = render_depth(verts, tris, cam), render_depth_numpy(verts, tris, cam)
    both = (a > 0) & (b > 0)
    assert ((a > 0) ^ (b > 0)).sum() <= 0.002 * (b > 0).sum()
    diff = np.abs(a[both] - b[both])   # screen-linear (numpy) vs perspective-correct (OpenCV) z
    assert np.percentile(diff, 95) < 1e-3 and diff.max() < 1e-2


def test_render_depth_matches_plane_depth():
    cam = default_depth_camera()
    # a square 1 m x 1 m at z = 0 (depth 1.9 m) facing the camera
    verts = np.array([[-0.5, 0.5, 0], [0.5, 0.5, 0], [0.5, 1.5, 0], [-0.5, 1.5, 0]], float)
    tris = np.array([[0, 1, 2], [0, 2, 3]])
    z = render_depth(verts, tris, cam)
    inside = z > 0
    assert np.allclose(z[inside], 1.9, atol=1e-4)
    # 1 m at 1.9 m with f = 365 px spans 192 px
    cols = np.flatnonzero(inside.any(axis=0))
    assert abs((cols[-1] - cols[0] + 1) - 365 / 1.9) <= 2
