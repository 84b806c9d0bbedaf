"""The closed mouth's lip seam shut (avatarbooth.rig.lip_seam): the teeth no longer show through
the slit between the lips as bright dashes, and the lips fold nothing."""
from __future__ import annotations

import numpy as np
import pytest

from avatarbooth.gltf.geometry import part_flaws
from avatarbooth.gltf.identity import bake_identity
from avatarbooth.rig import load_rig
from avatarbooth.rig.lip_seam import close_lip_seam, front_slit, lip_seam


@pytest.fixture(scope="module")
def real_rig():
    return load_rig()


def _seen(rig, M):
    """Pixels (0.1 mm) of teeth or tongue seen between the lips from the front."""
    return len(front_slit(rig, np.asarray(M, np.float64))[0])


def test_the_slit_between_the_lips_is_shut(real_rig):
    """Mid identity and two fitted-like faces: ~1000 px of teeth seen through the slit before,
    under a third of that after (what is left: specks at the mouth corners), and no triangle
    flipped or stretched by the closing."""
    seam = lip_seam(real_rig)
    assert len(seam.rows) > 50
    nb = len(real_rig.body_names)
    rng = np.random.default_rng(3)
    meshes = [("mid", np.asarray(real_rig.face_mesh(np.full(15, 0.5)), np.float64), 1.0)]
    for k in range(2):
        b = bake_identity(real_rig, rng.uniform(0.3, 0.7, 15), np.zeros(nb), 1.70)
        meshes.append((f"face{k}", np.asarray(b.vertices, np.float64), b.scale))
    for name, M, scale in meshes:
        before = _seen(real_rig, M)
        closed = close_lip_seam(M, M[real_rig.landmark_vertices], seam)
        after = _seen(real_rig, closed)
        assert before > 500 and after < 0.3 * before, (name, before, after)
        assert np.abs(closed - M).max() < 0.001, name          # the lips move under a millimetre

        def flaws(x):
            return sum(len(r.flipped) + len(r.stretched) for r in part_flaws(real_rig, x, scale).values())

        assert flaws(closed) <= flaws(M), name


def test_the_lips_stay_shut_when_the_unfolding_damps_them(real_rig, monkeypatch):
    """A fitted face whose export damps the lips' face shapes where they fold (a real capture's
    fit, tests/fixtures/face_fit_lips_damped.json): damped with one factor along the seam, the
    lips stay shut (a few specks of teeth); each vertex damped on its own, the lower lip's shapes
    went and the upper's stayed, and ~100 mm² of teeth showed between the parted lips."""
    import json
    from pathlib import Path

    from avatarbooth.gltf import geometry
    from avatarbooth.nodes.exporter.export import bake_avatar, get_template

    fit = json.loads((Path(__file__).parent / "fixtures" / "face_fit_lips_damped.json").read_text())
    w = np.array([fit["face_weights"][n] for n in real_rig.face_names])
    offsets = np.asarray(fit["landmark_offsets_mm"], np.float64) / 1000.0
    nb = len(real_rig.body_names)
    baked, unfolded, _ = bake_avatar(real_rig, w, np.zeros(nb), fit["height_m"], get_template(real_rig), offsets)
    assert unfolded.damped > 100 and unfolded.left == 0
    assert _seen(real_rig, baked.vertices) < 200

    untied = geometry.unfold_identity

    def without_tie(*a, **k):
        k.pop("tie", None)
        return untied(*a, **k)

    monkeypatch.setattr(geometry, "unfold_identity", without_tie)
    apart, _, _ = bake_avatar(real_rig, w, np.zeros(nb), fit["height_m"], get_template(real_rig), offsets)
    assert _seen(real_rig, apart.vertices) > 5000
