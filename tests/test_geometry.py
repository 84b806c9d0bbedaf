"""No spike, saw-tooth or flipped triangle on an exported avatar (avatarbooth.gltf.geometry).

Every triangle's normal stays within 60° of the template's and every edge within 3× its template
length. The real rig's cases: a short subject, whose head_size is re-set toward 1 to keep the
head metric after the scale-down (§5.3.1) — the head scale used to fold the throat into a spike
under the chin — and the body shapes at every corner of their box (the female macro with the
bust, waist and hips targets used to flip and stretch the small triangles of the crotch,
nipples, toes and neck).
"""
from __future__ import annotations

import itertools
import re

import numpy as np
import pytest

from avatarbooth.gltf import glb as G
from avatarbooth.gltf.geometry import (exported_geometry_check, fold_check, identity_displacement, mesh_flaws,
                                      part_flaws, unfold_identity)
from avatarbooth.gltf.identity import bake_identity
from avatarbooth.nodes.exporter.export import export_avatar_full
from avatarbooth.rig import load_rig


@pytest.fixture(scope="module")
def real_rig():
    return load_rig()


def _grid_mesh(n: int = 6):
    """A flat n × n grid in the XY plane facing +Z, 2 triangles per cell."""
    ys, xs = np.mgrid[0:n, 0:n]
    verts = np.stack([xs.ravel() * 0.01, ys.ravel() * 0.01, np.zeros(n * n)], 1)
    tris = []
    for y, x in itertools.product(range(n - 1), range(n - 1)):
        a = y * n + x
        tris += [(a, a + 1, a + n + 1), (a, a + n + 1, a + n)]
    return verts, np.array(tris)


def test_mesh_flaws_finds_a_flip_and_a_spike():
    verts, tris = _grid_mesh()
    assert mesh_flaws(verts, verts, tris).ok
    # a uniform scale is not a flaw (edges are compared after dividing it out)
    assert mesh_flaws(verts * 0.8, verts, tris, 0.8).ok
    spike = verts.copy()
    spike[14, 2] += 0.05                     # one vertex pulled 5 cm out of a 1 cm grid
    rep = mesh_flaws(spike, verts, tris)
    assert len(rep.stretched) > 0 and len(rep.flipped) > 0 and rep.worst_edge_ratio > 3
    touching = np.flatnonzero((tris == 14).any(1))
    assert set(rep.stretched) <= set(touching)
    fold = verts.copy()
    fold[14, :2] = verts[21, :2] + 0.004     # pushed across its neighbours: its fan flips
    rep = mesh_flaws(fold, verts, tris)
    assert len(rep.flipped) > 0 and rep.worst_normal_deg > 90 and set(rep.flipped) <= set(touching)
    assert "turned" in rep.summary()


def _cases(rig):
    nf, nb = len(rig.face_names), len(rig.body_names)
    mid = np.full(nf, 0.5)
    cases = [(f"short-{h}", mid, np.zeros(nb), h) for h in (1.50, 1.55)]
    for v in itertools.product((0.0, 1.0), repeat=nb):
        for h in (1.55, 1.90):
            cases.append((f"body{''.join(str(int(x)) for x in v)}-{h}", mid, np.array(v), h))
    return cases


def test_baked_avatars_keep_every_triangle(real_rig):
    """The head scale of a short subject and every corner of the body-shape box: no flaw."""
    bad = {}
    for name, w, v, h in _cases(real_rig):
        b = bake_identity(real_rig, w, v, h)
        reps = part_flaws(real_rig, b.vertices, b.scale)
        failing = {p: r.summary() for p, r in reps.items() if not r.ok}
        if failing:
            bad[name] = failing
    assert not bad, bad


@pytest.mark.slow
def test_exported_files_pass_the_geometry_check(real_rig, tmp_path):
    """The same check on the .glb and .vrm as written (what `avatarbooth validate` runs)."""
    from avatarbooth.gltf.template import ExportTemplate

    tpl = ExportTemplate(real_rig, with_normal_targets=False)
    tex = real_rig.reference_texture()
    nb = len(real_rig.body_names)
    for i, (w, v, h) in enumerate([(np.full(15, 0.5), np.zeros(nb), 1.50),
                                   (np.full(15, 0.5), np.ones(nb), 1.55),
                                   (np.full(15, 0.5), np.r_[np.zeros(nb - 1), 1.0], 1.90)]):
        res = export_avatar_full(real_rig, f"geo{i}", w, v, h, 63.0, tex, tmp_path, helmet=bool(i % 2))
        for k in ("glb", "vrm"):
            doc, binary = G.read_glb(open(res.files[k], "rb").read())
            out = exported_geometry_check(doc, binary, real_rig, template=tpl)
            assert out["ok"], (res.files[k], out["detail"])
            assert sum(r.triangles for r in out["per_mesh"].values()) > 28000   # every triangle checked


def test_validate_reports_a_spike_in_a_file(real_rig, tmp_path):
    """`validate_files(..., rig=...)` runs the geometry check: one vertex of the body pulled 10 cm
    out (a spike) is found and named; the untouched file passes."""
    from avatarbooth.gltf.validate import validate_files

    nb = len(real_rig.body_names)
    res = export_avatar_full(real_rig, "spike", np.full(15, 0.5), np.zeros(nb), 1.75, 63.0,
                             real_rig.reference_texture(), tmp_path, update_index=False)
    data = open(res.files["glb"], "rb").read()
    doc, binary = G.read_glb(data)
    body = next(m for m in doc["meshes"] if m["name"] == "Body")
    acc = doc["accessors"][body["primitives"][0]["attributes"]["POSITION"]]
    view = doc["bufferViews"][acc["bufferView"]]
    pos = np.frombuffer(binary, np.float32, acc["count"] * 3, view.get("byteOffset", 0) + acc.get("byteOffset", 0))
    pos = pos.reshape(-1, 3).copy()
    i = int(np.argmax(pos[:, 2]))            # the most forward body vertex
    pos[i, 2] += 0.10
    acc["max"] = [float(x) for x in pos.max(0)]
    start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
    spiked = bytearray(binary)
    spiked[start:start + pos.nbytes] = pos.tobytes()
    bad = tmp_path / "spiked.glb"
    bad.write_bytes(b"".join(bytes(c) for c in G.glb_chunks(doc, bytes(spiked))))
    good_r, bad_r = validate_files([res.files["glb"], str(bad)], khronos=False, rig=real_rig)
    geo = {r["file"]: next(c for c in r["checks"] if c["check"] == "geometry") for r in (good_r, bad_r)}
    assert geo[res.files["glb"]]["ok"]
    detail = geo[str(bad)]["detail"]
    assert not geo[str(bad)]["ok"] and detail.startswith("Body/body"), detail
    assert geo[str(bad)]["severity"] == "error" and not bad_r["ok"] and good_r["ok"]
    stretched = int(re.search(r"(\d+) with an edge", detail).group(1))
    assert 1 <= stretched <= 12, detail         # the spike's fan of triangles, nothing else


def _face_extremes(rig, corners: int, seed: int = 0):
    """Face weights at their extremes: every weight alone at 0 and at 1 (the others mid), all at 1,
    and random corners of the box (``head_size`` there at 1: below ~0.2 the rig's head-size shape
    folds the lips by itself, see test_a_fold_left_is_named_and_an_error_of_validate)."""
    nf = len(rig.face_names)
    k_hs = list(rig.face_names).index("head_size")
    out = [("all1", np.ones(nf))]
    for i in range(nf):
        for x in (0.0, 1.0):
            if i == k_hs and x == 0.0:
                continue
            w = np.full(nf, 0.5)
            w[i] = x
            out.append((f"{rig.face_names[i]}={x:g}", w))
    rng = np.random.default_rng(seed)
    for c in range(corners):
        w = rng.integers(0, 2, nf).astype(float)
        w[k_hs] = 1.0
        out.append((f"corner{c}", w))
    return out


def _unfold_sweep(rig, cases, heights, bodies):
    from avatarbooth.rig.metric_head import metric_shapes_displacement

    chk = fold_check(rig)
    folded_before, left = 0, {}
    for (name, w), h, v in itertools.product(cases, heights, bodies):
        b = bake_identity(rig, w, v, h)
        r = unfold_identity(b.vertices, lambda: metric_shapes_displacement(rig, b.face_weights, b.scale), chk, b.scale)
        before = part_flaws(rig, b.vertices, b.scale)
        after = part_flaws(rig, r.vertices, b.scale)
        folded_before += any(not x.ok for x in before.values())
        bad = {p: x.summary() for p, x in after.items() if not x.ok}
        if bad:
            left[f"{name} h={h} body={v.tolist()}"] = bad
    return folded_before, left


def test_face_extremes_are_unfolded(real_rig):
    """Face weights at their extremes fold the lips, nostrils and jaw (all at 1: ~100 triangles);
    the exporter's damping (unfold_identity) leaves none past the limits, on every part."""
    nb = len(real_rig.body_names)
    cases = [c for c in _face_extremes(real_rig, 2) if c[0] in ("all1", "mouth_height=0", "corner0", "corner1")]
    folded_before, left = _unfold_sweep(real_rig, cases, (1.55,), [np.ones(nb)])
    assert folded_before >= 3 and not left, left


@pytest.mark.slow
def test_face_extremes_are_unfolded_everywhere(real_rig):
    """Every face weight alone at 0 and 1, all at 1 and 12 random corners, short and tall, with
    no body shape and with all of them."""
    nb = len(real_rig.body_names)
    folded_before, left = _unfold_sweep(real_rig, _face_extremes(real_rig, 12), (1.55, 1.90),
                                        [np.zeros(nb), np.ones(nb)])
    assert folded_before >= 20 and not left, left


def test_a_fold_left_is_named_and_an_error_of_validate(real_rig, tmp_path, monkeypatch):
    """What the damping does not unfold is named in the sidecar, and `validate` fails the file with
    the geometry check. A small head (the head-size shape at 0 folds the lips on its own) takes the
    damping 50 rounds; cut to 3, folds are left."""
    import functools

    from avatarbooth.gltf import geometry
    from avatarbooth.gltf.validate import validate_files

    monkeypatch.setattr(geometry, "unfold_identity", functools.partial(geometry.unfold_identity, max_rounds=3))

    nb = len(real_rig.body_names)
    w = np.full(15, 0.5)
    w[list(real_rig.face_names).index("head_size")] = 0.0
    res = export_avatar_full(real_rig, "small-head", w, np.zeros(nb), 1.90, 63.0, real_rig.reference_texture(),
                             tmp_path, update_index=False)
    rec = res.sidecar["unfolded"]
    assert rec["folded_left"] > 0 and re.search(r"fold \d+ triangles .*head size 0.00.*retake", rec["detail"])
    (rep,) = validate_files([res.files["glb"]], khronos=False, rig=real_rig)
    geo = next(c for c in rep["checks"] if c["check"] == "geometry")
    assert not rep["ok"] and not geo["ok"] and geo["severity"] == "error" and "re-fit the face" in geo["detail"]


def test_unfolding_tests_only_the_moved_triangles_and_finds_the_same(real_rig, monkeypatch):
    """Each round of unfold_identity tests only the triangles with a damped vertex; testing all of
    them every round gives the same vertices, rounds and factors (all weights at 1, the exporter's
    displacement: 37 rounds)."""
    from avatarbooth.rig.metric_head import metric_shapes_displacement

    nb = len(real_rig.body_names)
    b = bake_identity(real_rig, np.ones(len(real_rig.face_names)), np.ones(nb), 1.55)
    disp = metric_shapes_displacement(real_rig, b.face_weights, b.scale)
    chk = fold_check(real_rig)
    tested = []
    full = type(chk).failing

    def counted(self, verts, scale=1.0, *, rows=None, **kw):
        tested.append(len(self.tris) if rows is None else len(rows))
        return full(self, verts, scale, rows=rows, **kw)

    monkeypatch.setattr(type(chk), "failing", counted)
    fast = unfold_identity(b.vertices, disp, chk, b.scale)
    assert fast.rounds >= 3 and fast.failing_after == 0
    assert max(tested[1:]) < len(chk.tris) / 4, tested         # a fraction of the moving triangles

    def everything(self, verts, scale=1.0, *, rows=None, **kw):    # every triangle, every round
        return full(self, verts, scale, **kw)

    monkeypatch.setattr(type(chk), "failing", everything)
    slow = unfold_identity(b.vertices, disp, chk, b.scale)
    assert np.array_equal(fast.vertices, slow.vertices)
    assert (fast.rounds, fast.damped, fast.min_factor) == (slow.rounds, slow.damped, slow.min_factor)


def test_the_triangles_left_past_the_limits_are_among_those_that_moved(real_rig):
    """What unfold_face tests after the damping (the moved triangles only) finds what testing every
    triangle finds, on face extremes that fold, one beyond repair (a small head) included."""
    chk = fold_check(real_rig)
    nb = len(real_rig.body_names)
    k_hs = list(real_rig.face_names).index("head_size")
    cases = [w for name, w in _face_extremes(real_rig, 4, seed=2)][:12]
    small = np.full(len(real_rig.face_names), 0.5)
    small[k_hs] = 0.0
    seen_left = 0
    for w, h in [(w, 1.55) for w in cases] + [(small, 1.90)]:
        b = bake_identity(real_rig, w, np.zeros(nb), h)
        r = unfold_identity(b.vertices, lambda: identity_displacement(real_rig, b.face_weights, b.scale), chk, b.scale)
        assert r.settled
        full = chk.failing(np.asarray(r.vertices, np.float64), b.scale)
        assert np.array_equal(chk.failing(np.asarray(r.vertices, np.float64), b.scale, rows=r.moved), full)
        seen_left += len(full) > 0
    assert seen_left >= 1       # the small head keeps folded triangles: the test sees one
    loose = unfold_identity(b.vertices, lambda: identity_displacement(real_rig, b.face_weights, b.scale), chk,
                            b.scale, normal_deg=65.0)
    assert not loose.settled    # margins looser than the limits: every triangle is tested again


def test_unfolding_stops_once_a_fold_is_damped_to_the_floor(real_rig):
    """A triangle folded without the displacement (the fold-free mesh is not fold-free there) cannot
    be unfolded by damping: the rounds stop once its vertices are damped to the floor (a micrometre
    of a 10 mm displacement) instead of running all of ``max_rounds``; it is reported as left."""
    from avatarbooth.gltf.geometry import template_mesh

    chk = fold_check(real_rig)
    v = template_mesh(real_rig).astype(np.float64).copy()
    a, b, c = chk.tris[len(chk.tris) // 2]
    v[a] = v[b] + v[c] - v[a]                  # a reflected across the edge bc: the triangle turned over
    d = np.zeros_like(v)
    d[[a, b, c]] = [0.01, 0.0, 0.0]            # 10 mm the damping may take back, which cannot mend it
    stopped = unfold_identity(v + d, d, chk)
    assert stopped.failing_after >= 1 and stopped.rounds <= 30
    assert stopped.min_factor <= 1e-4
    assert unfold_identity(v + d, d, chk, floor=0.0).rounds == 100   # without the floor: every round
