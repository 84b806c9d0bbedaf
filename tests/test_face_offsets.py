"""Face shape beyond the 15 identity shapes: the fit reports the frontal landmark residuals its
weights could not reach, and the avatar's face takes them (the eyes, and so the IPD, kept)."""
from __future__ import annotations

import numpy as np
import pytest


@pytest.fixture(scope="module")
def rig():
    from avatarbooth.rig import load_rig

    return load_rig()


def test_spread_offsets_move_the_landmarks_and_keep_skull_and_eyes(rig):
    from avatarbooth.rig.face_offsets import spread_landmark_offsets

    M = np.asarray(rig.face_mesh(np.full(len(rig.face_names), 0.5)), np.float64)
    P = M[rig.landmark_vertices]
    r = np.zeros((68, 2))
    r[:, 0] = 0.004 * (P[:, 0] - P[30, 0]) / np.ptp(P[:, 0])   # a wider face ...
    r += np.random.default_rng(3).normal(0.0, 0.0005, (68, 2))   # ... and detail the shapes lack
    off, _ = spread_landmark_offsets(rig, r, pin_eyes=True)
    moved = np.r_[0:36, 48:60]
    assert np.abs(off[rig.landmark_vertices[moved], :2] - r[moved]).max() < 1e-5
    assert np.abs(off[rig.landmark_vertices[36:48]]).max() < 1e-5    # the lids stay with the eyes
    head = rig.parts["head"].vertices
    crown = head.start + int(np.argmax(M[head, 1]))
    assert np.abs(off[crown]).max() == 0.0
    for side in ("left", "right"):
        assert np.abs(off[rig.eye_vertices[side]]).max() == 0.0
    # smooth: neighbouring head vertices move alike (no spikes between the landmarks)
    tris = np.asarray(rig.parts["head"].triangles)
    d = np.linalg.norm(off[tris[:, 0]] - off[tris[:, 1]], axis=1)
    assert d.max() < 0.003


def test_offsets_fold_no_triangle(rig):
    """Offsets as large as the fit passes on (σ 2 mm, clipped at MAX_LANDMARK_OFFSET_M) turn no triangle of the
    head or of the openings' skin past the geometry check's 60° (the closed lips move in pairs)."""
    from avatarbooth.gltf.geometry import mesh_flaws, template_mesh
    from avatarbooth.nodes.face_fitter.fit import MAX_LANDMARK_OFFSET_M
    from avatarbooth.rig.face_holes import face_hole_triangles
    from avatarbooth.rig.face_offsets import spread_landmark_offsets

    ref = template_mesh(rig)
    holes, _, _ = face_hole_triangles(rig)
    tris = np.concatenate([np.asarray(rig.parts["head"].triangles), np.asarray(rig.parts["body"].triangles)[holes]])
    for seed in range(3):
        r = np.random.default_rng(seed).normal(0.0, 0.002, (68, 2))
        r *= np.minimum(1.0, MAX_LANDMARK_OFFSET_M / np.linalg.norm(r, axis=1, keepdims=True))
        off, _ = spread_landmark_offsets(rig, r, pin_eyes=True)
        rep = mesh_flaws(ref + off, ref, tris)
        assert rep.ok, rep.summary()


def test_fit_reports_what_the_weights_cannot_fit(rig):
    from avatarbooth.nodes.face_fitter.fit import MAX_LANDMARK_OFFSET_M, fit_face_shape

    w = np.full(len(rig.face_names), 0.5)
    q = np.asarray(rig.face_landmarks(w), np.float64)
    extra = np.zeros((68, 3))
    extra[0:17, 0] = np.sign(q[0:17, 0] - q[8, 0]) * 0.003     # a jaw 6 mm wider than any shape makes
    fit = fit_face_shape(q + extra, rig)
    assert fit.landmark_offsets.shape == (68, 2)
    assert np.abs(fit.landmark_offsets).max() <= MAX_LANDMARK_OFFSET_M + 1e-12
    jaw = fit.landmark_offsets[[0, 1, 15, 16], 0] * np.sign(q[[0, 1, 15, 16], 0] - q[8, 0])
    assert np.all(jaw > 0.0008)                                 # the widening the weights left over
    clean = fit_face_shape(q, rig)
    assert np.abs(clean.landmark_offsets).max() < 0.0005


def test_exported_face_takes_the_offsets(rig, tmp_path):
    from avatarbooth.gltf import glb as G
    from avatarbooth.nodes.exporter.export import export_avatar_full

    w = {n: 0.5 for n in rig.face_names}
    v = {n: 0.2 for n in rig.body_names}
    tex = np.full((rig.face_texture_size,) * 2 + (3,), 160, np.uint8)
    r = np.zeros((68, 2))
    r[0:17, 0] = np.sign(np.arange(17) - 8) * 0.003
    plain = export_avatar_full(rig, "plain", w, v, 1.75, 63.0, tex, tmp_path, update_index=False)
    wide = export_avatar_full(rig, "wide", w, v, 1.75, 63.0, tex, tmp_path, update_index=False,
                              landmark_offsets=r)

    doc_p, bin_p = G.read_glb((tmp_path / "plain" / "avatar.glb").read_bytes())
    doc_w, bin_w = G.read_glb((tmp_path / "wide" / "avatar.glb").read_bytes())

    def positions(doc, binary, mesh_name, material):
        mats = [m.get("name") for m in doc["materials"]]
        for mesh in doc["meshes"]:
            if mesh["name"] == mesh_name:
                for prim in mesh["primitives"]:
                    if mats[prim["material"]] == material:
                        return G.read_accessor(doc, binary, prim["attributes"]["POSITION"]).astype(np.float64)
        raise AssertionError(f"no {mesh_name}/{material}")

    fp, fw = positions(doc_p, bin_p, "HeadMesh", "face"), positions(doc_w, bin_w, "HeadMesh", "face")
    jaw = rig.landmark_vertices[[0, 16]] - rig.parts["head"].vertices.start   # head skin leads the primitive
    width_p, width_w = (float(np.diff(f[jaw, 0])[0]) for f in (fp, fw))
    assert width_w > width_p + 0.004                             # the jaw is 6 mm wider (less the scale)
    ep, ew = positions(doc_p, bin_p, "HeadMesh", "eye"), positions(doc_w, bin_w, "HeadMesh", "eye")
    assert np.abs(ep - ew).max() < 1e-6                          # the eyes stay
    assert plain.sidecar["ipd_mm"] == wide.sidecar["ipd_mm"]
