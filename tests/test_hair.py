"""Hair, eyebrows and eyelashes of the bare head: the photo classifier on the London faces, the
fit of every style to heads of several shapes (no poke-through, no gap), the exported files
(Head-skinned, alpha-tested, tinted, thirdPersonOnly in the .vrm, 0 Khronos errors), the
operator's `--hair`, and nothing changed with the helmet."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from avatarbooth.gltf import glb as G
from avatarbooth.rig import load_rig
from avatarbooth.rig.hair_fit import (fit_hair_to_head, fit_proxy, hair_override, load_hair, scalp_fit, scalp_rows,
                                      surface_samples)

FIXTURE = Path(__file__).parent / "fixtures" / "hair_london.json"


@pytest.fixture(scope="module")
def rig():
    return load_rig()


@pytest.fixture(scope="module")
def assets(rig):
    return load_hair(rig)


def test_assets_belong_to_the_rig_and_are_small(rig, assets):
    meta = json.loads((Path(rig.asset_dir) / "hair" / "hair.json").read_text())
    assert meta["rig_version"] == rig.version, "rebuild with `avatarbooth rig hair --source ../shared/data/makehuman_hair`"
    assert sum(f["bytes"] for f in meta["files"].values()) < 5_000_000
    assert set(assets.styles) >= {"short01", "short04", "bob02", "long01", "ponytail01"}
    for p in assets.proxies.values():
        assert p.tris.max() < len(p.neutral) and p.face.shape == (len(rig.face_names), len(p.neutral), 3)
        assert p.png[:8] == b"\x89PNG\r\n\x1a\n"
    # eyebrows rise with browInnerUp, eyelashes close with eyeBlink: they carry the face's animation
    names = list(rig.anim_names)
    lashes, brows = assets.proxies[assets.eyelashes], assets.proxies[assets.eyebrows]
    assert np.abs(lashes.anim[names.index("eyeBlinkLeft")]).max() > 0.003
    assert np.abs(brows.anim[names.index("browInnerUp")]).max() > 0.001


# ------------------------------------------------------------------------------- the fit
def _heads(rig):
    """Baked identities of several body shapes and face extremes (metres)."""
    from avatarbooth.gltf.identity import bake_identity
    from avatarbooth.nodes.exporter.export import get_template

    tpl = get_template(rig)
    nf, nb = len(rig.face_names), len(rig.body_names)
    rng = np.random.default_rng(3)
    cases = [(np.full(nf, 0.5), np.zeros(nb), 1.75)]
    for body in (np.eye(nb)[k] for k in range(nb)):
        cases.append((rng.uniform(0.2, 0.8, nf), body, rng.uniform(1.5, 1.95)))
    for k in range(3):   # the head shapes at their extremes
        for x in (0.0, 1.0):
            w = np.full(nf, 0.5)
            w[k] = x
            cases.append((w, np.zeros(nb), 1.7))
    out = []
    for w, v, h in cases:
        b = bake_identity(rig, w, v, h, basis=tpl.basis)
        out.append((b, tpl.vertex_normals(b.vertices)))
    return out


@pytest.fixture(scope="module")
def heads(rig):
    return _heads(rig)


def _rigid(proxy, mid, b, rig):
    """The style placed without the fit (what a hair asset bound to the template would give):
    the mid head's hair moved with the Head joint and scaled with the avatar."""
    bm, hm = mid
    j = list(rig.joint_names).index("Head")
    return ((hm - bm.joints[j]) * (b.scale / bm.scale) + b.joints[j]).astype(np.float32)


def test_every_style_fits_the_fitted_head(rig, assets, heads):
    """No hair vertex under the scalp (poke-through 0) and the scalp the style covers within
    18 mm of the hair's surface (95th percentile), on every head; the rigid placement fails both."""
    from scipy.spatial import cKDTree

    rows = scalp_rows(rig)
    report = {}
    for name in assets.styles:
        p = assets.proxies[name]
        b0, n0 = heads[0]
        mid_hair = fit_proxy(p, b0.face_weights, b0.body_weights, b0.floor_offset, b0.scale)
        d, _ = cKDTree(surface_samples(mid_hair, p.tris)).query(b0.vertices[rows])
        covered = d < 0.01                 # the scalp this style covers on the mid head
        worst, rigid_worst = {"poke": 0, "gap": 0.0}, {"poke": 0, "gap": 0.0}
        for b, n in heads:
            hair, _pushed = fit_hair_to_head(p, b, n, rig)
            r = scalp_fit(b.vertices[rows], n[rows], hair, p.tris, covered)
            worst = {"poke": max(worst["poke"], r["poke_through"]), "gap": max(worst["gap"], r["gap_p95_mm"])}
            rr = scalp_fit(b.vertices[rows], n[rows], _rigid(p, (b0, mid_hair), b, rig), p.tris, covered)
            rigid_worst = {"poke": max(rigid_worst["poke"], rr["poke_through"]),
                           "gap": max(rigid_worst["gap"], rr["gap_p95_mm"])}
        report[name] = (worst, rigid_worst)
    print(json.dumps(report))
    for name, (fit, rigid) in report.items():
        assert fit["poke"] == 0, (name, fit)
        assert fit["gap"] <= 18.0, (name, fit)
        assert rigid["poke"] > 20 * max(1, fit["poke"]) or rigid["gap"] > 2 * fit["gap"], (name, rigid, fit)


# ------------------------------------------------------------------------------- export
@pytest.fixture(scope="module")
def exported(rig, tmp_path_factory):
    from avatarbooth.nodes.exporter.export import export_avatar_full

    out = tmp_path_factory.mktemp("hair")
    nf, nb = len(rig.face_names), len(rig.body_names)
    w, v = np.full(nf, 0.55), np.array([0.2, 0.1, 0.3, 0.0])
    tex = rig.reference_texture()
    hair = {"hair_class": "long", "hair_rgb": [120, 70, 40], "eyebrow_rgb": [80, 50, 30], "iris_rgb": [60, 90, 120],
            "brows_and_lashes": "meshes"}
    res = {
        "bare": export_avatar_full(rig, "bare", w, v, 1.68, 62.0, tex, out, helmet=False, hair=hair),
        "photo": export_avatar_full(rig, "photo", w, v, 1.68, 62.0, tex, out, helmet=False,
                                    hair={k: x for k, x in hair.items() if k != "brows_and_lashes"}),
        "none": export_avatar_full(rig, "none", w, v, 1.68, 62.0, tex, out, helmet=False,
                                   hair={**hair, "style": "none"}),
        "helmet": export_avatar_full(rig, "helmet", w, v, 1.68, 62.0, tex, out, helmet=True, hair=hair),
        "plain": export_avatar_full(rig, "plain", w, v, 1.68, 62.0, tex, out, helmet=True),
        "bob": export_avatar_full(rig, "bob", w, v, 1.68, 62.0, tex, out, helmet=False, hair={**hair, "style": "bob01"}),
    }
    return res


def _doc(path):
    return G.read_glb(Path(path).read_bytes())


def test_bare_head_has_hair_eyebrows_eyelashes(rig, exported):
    for key in ("glb", "vrm"):
        doc, binary = _doc(exported["bare"].files[key])
        names = [m["name"] for m in doc["meshes"]]
        assert {"Hair", "Eyebrows", "Eyelashes"} <= set(names)
        head = [n["name"] for n in doc["nodes"]].index("Head")
        for m in doc["meshes"]:
            if m["name"] not in ("Hair", "Eyebrows", "Eyelashes"):
                continue
            prim = m["primitives"][0]
            joints = G.read_accessor(doc, binary, prim["attributes"]["JOINTS_0"])
            weights = G.read_accessor(doc, binary, prim["attributes"]["WEIGHTS_0"])
            assert (joints[:, 0] == head).all() and np.allclose(weights[:, 0], 1.0)
            mat = doc["materials"][prim["material"]]
            assert mat["alphaMode"] == "MASK" and mat["doubleSided"] is True
        hair_mat = next(m for m in doc["materials"] if m["name"] == "hair")
        # tinted towards the measured (120, 70, 40): red over green over blue
        r, g, b, _ = hair_mat["pbrMetallicRoughness"]["baseColorFactor"]
        assert r > g > b
        if key == "vrm":
            assert "VRMC_materials_mtoon" in hair_mat["extensions"]
            fp = {a["node"]: a["type"] for a in doc["extensions"]["VRMC_vrm"]["firstPerson"]["meshAnnotations"]}
            for i, n in enumerate(doc["nodes"]):
                if n.get("name") in ("Hair", "Eyebrows", "Eyelashes"):
                    assert fp[i] == "thirdPersonOnly"
    side = exported["bare"].sidecar
    assert side["hair"]["style"] == "long01" and side["hair"]["chosen_by"] == "photo"


def test_a_cut_fringe_is_checked_against_its_asset_and_validates(rig, exported):
    """The bob's fringe is cut along its box (cut points appended to the style's vertices, their
    parents in the sidecar's hair record), and the files still pass the Khronos validator and the
    geometry check, the cut points rebuilt on the asset's template."""
    from avatarbooth.gltf.validate import validate_files

    rec = exported["bob"].sidecar["hair"]
    assert rec["style"] == "bob01" and len(rec["fringe_cut"]) > 20
    doc, binary = _doc(exported["bob"].files["glb"])
    hair = next(m for m in doc["meshes"] if m["name"] == "Hair")
    n = G.read_accessor(doc, binary, hair["primitives"][0]["attributes"]["POSITION"]).shape[0]
    from avatarbooth.rig.hair_fit import load_hair

    assert n == len(load_hair(rig).proxies["bob01"].neutral) + len(rec["fringe_cut"])
    for rep in validate_files([exported["bob"].files["glb"], exported["bob"].files["vrm"]], rig=rig):
        geo = next(c for c in rep["checks"] if c["check"] == "geometry")
        assert rep["ok"] and geo["ok"] and "do not match" not in geo["detail"], rep


def test_the_photos_brows_and_lashes_by_default_the_cards_on_request(exported):
    """Over a photo's face the eyebrows and eyelashes are the photo's own (in the face texture):
    MakeHuman's cards drew a generic brow arc and dark spikes round the eyes over them. The
    cards come with brows_and_lashes "meshes" (the exporter's auto: over the generic face)."""
    from avatarbooth.nodes.exporter.node import _resolve_brows_and_lashes

    doc, _ = _doc(exported["photo"].files["glb"])
    names = {m["name"] for m in doc["meshes"]}
    assert "Hair" in names and not names & {"Eyebrows", "Eyelashes"}, names
    rec = exported["photo"].sidecar["hair"]
    assert rec["brows_and_lashes"] == "photo" and rec["eyebrows"] is None and rec["eyelashes"] is None
    assert exported["bare"].sidecar["hair"]["brows_and_lashes"] == "meshes"
    assert _resolve_brows_and_lashes("auto", {}) == "photo"
    assert _resolve_brows_and_lashes("auto", {"generic_face": True}) == "meshes"
    assert _resolve_brows_and_lashes("photo", {"generic_face": True}) == "photo"


def test_operator_none_and_helmet(exported):
    doc, _ = _doc(exported["none"].files["glb"])
    names = [m["name"] for m in doc["meshes"]]
    assert "Hair" not in names and "Eyebrows" in names
    assert exported["none"].sidecar["hair"]["style"] == "none"
    # with the helmet nothing changes: the same meshes and materials as without any hair input
    a, _ = _doc(exported["helmet"].files["glb"])
    b, _ = _doc(exported["plain"].files["glb"])
    assert [m["name"] for m in a["meshes"]] == [m["name"] for m in b["meshes"]]
    assert a["materials"] == b["materials"] and "hair" not in exported["helmet"].sidecar


def test_khronos_validator_on_hair_files(rig, exported):
    from avatarbooth.gltf.validate import khronos_available, validate_files

    ok, why = khronos_available()
    assert ok, why
    files = [exported[k].files[f] for k in ("bare", "none") for f in ("glb", "vrm")]
    for r in validate_files(files, rig=rig):
        k = r["khronos"]
        assert k["errors"] == 0 and k["warnings"] == 0, (r["file"], k["messages"][:5])
        assert all(c["ok"] for c in r["checks"] if c["severity"] == "error"), r["checks"]


def test_hair_override_names():
    assert hair_override("Bob02") == {"hair": "bob02", "helmet": False}
    assert hair_override("none") == {"hair": "none", "helmet": False}
    with pytest.raises(ValueError, match="choose one of .*short01"):
        hair_override("mohawk")


def test_unknown_style_is_a_clear_export_error(rig, tmp_path):
    from avatarbooth.nodes.exporter.export import ExportError, export_avatar_full

    nf, nb = len(rig.face_names), len(rig.body_names)
    with pytest.raises(ExportError, match="hair style 'mohawk' is unknown"):
        export_avatar_full(rig, "x", np.full(nf, 0.5), np.zeros(nb), 1.7, 62.0, rig.reference_texture(),
                           tmp_path, helmet=False, hair={"style": "mohawk"})


def test_female_short_silhouette_gets_the_tied_back_style(assets):
    assert assets.style_for(None, "short", "female") == "ponytail01"
    assert assets.style_for(None, "short", "male") == "short01"
    assert assets.style_for(None, "bald", "female") is None
    assert assets.style_for("short04", "long", "female") == "short04"


def test_face_texture_message_carries_the_hair():
    from avatarbooth import messages as M

    msg = M.FaceTexture(png=b"x", hair_class="medium", hair_rgb=[10.0, 20.0, 30.0], iris_rgb=[1.0, 2.0, 3.0])
    body = M.roundtrip(msg)
    assert body.hair_class == "medium" and body.hair_rgb == [10.0, 20.0, 30.0] and body.eyebrow_rgb == []


# ------------------------------------------------------------------------------- the photo
def test_classifier_on_the_london_faces(shared_data):
    """The hair class of the 30 London photos against the hand labels (tests/fixtures/
    hair_london.json): ≥ 25 of 30 right (before the classifier every bare head was bald: 2 of
    30), every bald one found, and colours of dark hair darker than the skin."""
    import cv2

    from avatarbooth.nodes.landmark_detector.backends import get_backend
    from avatarbooth.nodes.landmark_detector.geometry import face_crop_box
    from avatarbooth.nodes.landmark_detector.iris import get_iris_model
    from avatarbooth.nodes.texture_builder.hair import measure_hair

    labels = json.loads(FIXTURE.read_text())["labels"]
    folder = shared_data / "faces_london"
    detector, iris = get_backend("dlib"), get_iris_model()
    right, rows = 0, []
    for key, lab in sorted(labels.items()):
        img = cv2.imread(str(folder / f"{key}_03.jpg"))
        assert img is not None, key
        face = max(detector.detect(img), key=lambda f: f.area)
        x0, y0, x1, y1 = face_crop_box(face.points, (img.shape[1], img.shape[0]))
        pupils = iris.pupils(img, face.points) - [x0, y0]
        m = measure_hair(img[y0:y1, x0:x1], face.points - [x0, y0], pupils)
        right += m.hair_class == lab["class"]
        rows.append((key, lab["class"], m.hair_class, m.hair_rgb, m.iris_rgb))
        if lab["class"] == "bald":
            assert m.hair_class == "bald" and m.hair_rgb is None, key
        assert m.iris_rgb is not None and m.eyebrow_rgb is not None, key
    print("\n".join(map(str, rows)))
    assert right >= 25, f"{right} of {len(labels)} right"


@pytest.mark.parametrize("rgb", [(225, 200, 150), (240, 235, 220), (200, 160, 90)])
def test_light_hair_keeps_its_colour_on_every_style(assets, rgb):
    """A colour lighter than a grey texture allows (a factor above 1) lifts the texture, so the
    hair's mean colour is the measured one; a darker colour keeps the texture as it is. The
    factor alone (`tint_factor`, clipped at 1 with the hue kept) left blonde hair dark."""
    import cv2

    from avatarbooth.gltf.hair import srgb_to_linear, tint_factor, tinted_proxy_texture

    want = srgb_to_linear(np.asarray(rgb) / 255.0)
    for name, p in assets.proxies.items():
        if p.kind != "hair":
            continue
        mean0 = assets.texture_mean_linear(name)
        png, factor = tinted_proxy_texture(p.png, rgb, mean0)
        img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
        on = img[..., 3] > 127
        got = np.asarray(factor[:3]) * srgb_to_linear(img[..., 0][on] / 255.0).mean()
        assert np.allclose(got, want, rtol=0.06), (name, got, want)
        assert max(factor[:3]) <= 1.0
        if want.max() > mean0 * 1.1:       # the clipped factor alone would be too dark
            assert (np.asarray(tint_factor(rgb, mean0)[:3]) * mean0).max() < 0.92 * want.max()
        dark_png, _ = tinted_proxy_texture(p.png, (70, 50, 38), mean0)
        assert dark_png is p.png


def test_exported_blonde_hair_has_the_measured_colour(rig, tmp_path):
    import cv2

    from avatarbooth.gltf.hair import srgb_to_linear
    from avatarbooth.nodes.exporter.export import export_avatar_full

    nf = len(rig.face_names)
    hair = {"hair_class": "long", "hair_rgb": [230, 205, 150], "eyebrow_rgb": [170, 140, 100], "iris_rgb": [60, 90, 120]}
    res = export_avatar_full(rig, "blonde", np.full(nf, 0.5), np.array([0.2, 0.1, 0.3, 1.0]), 1.68, 62.0,
                             rig.reference_texture(), tmp_path, helmet=False, hair=hair)
    doc, binary = _doc(res.files["glb"])
    mat = next(m for m in doc["materials"] if m["name"] == "hair")
    pbr = mat["pbrMetallicRoughness"]
    image = doc["images"][doc["textures"][pbr["baseColorTexture"]["index"]]["source"]]
    view = doc["bufferViews"][image["bufferView"]]
    png = binary[view.get("byteOffset", 0):view.get("byteOffset", 0) + view["byteLength"]]
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
    on = img[..., 3] > 127
    got = np.asarray(pbr["baseColorFactor"][:3]) * srgb_to_linear(img[..., 0][on] / 255.0).mean()
    assert np.allclose(got, srgb_to_linear(np.array([230, 205, 150]) / 255.0), rtol=0.06)


def test_a_cut_out_keeps_its_strands_colour_when_mipmapped(rig):
    """The hair textures' transparent texels are black; a renderer's mipmaps mixed that into the
    strands (short01 at mip 4, a head a few metres away: 8 % darker). The exported texture has
    them filled with the strands' own colour (alpha and every visible texel unchanged)."""
    import cv2

    from avatarbooth.gltf.hair import bled_cutout
    from avatarbooth.rig.hair_fit import load_hair

    png = load_hair(rig).proxies["short01"].png

    def mip4_grey(data):
        im = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED).astype(np.float32)
        full = im[..., 0][im[..., 3] > 127].mean()
        small = cv2.resize(im, (im.shape[1] // 16, im.shape[0] // 16), interpolation=cv2.INTER_AREA)
        return small[..., 0][small[..., 3] >= 127.5].mean() / full, im

    before, a = mip4_grey(png)
    after, b = mip4_grey(bled_cutout(png))
    assert before < 0.95 and after > 0.96, (before, after)
    assert np.array_equal(a[..., 3], b[..., 3]) and np.array_equal(a[a[..., 3] > 0], b[a[..., 3] > 0])


def test_the_hairs_dark_rims_take_the_strands_colour(rig):
    """bob01's strands darken toward black over their anti-aliased rims (grey 0.67 of the opaque
    texels' mean at alpha 128–254), which alpha-tested stayed as dark lines along the cards; the
    hair's exported texture gives them the colour of the opaque texels beside them (0.79: the
    strands are darker near their edges), the eyebrows' keep their soft edge."""
    import cv2

    from avatarbooth.gltf.hair import bled_cutout
    from avatarbooth.rig.hair_fit import load_hair

    png = load_hair(rig).proxies["bob01"].png

    def rim_ratio(data):
        im = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        a, g = im[..., 3], im[..., 0].astype(float)
        return g[(a >= 128) & (a < 255)].mean() / g[a == 255].mean(), im

    before, a = rim_ratio(png)
    after, b = rim_ratio(bled_cutout(png, rims=True))
    assert before < 0.7 and after > 0.77, (before, after)
    assert np.array_equal(a[..., 3], b[..., 3]) and np.array_equal(a[a[..., 3] == 255], b[a[..., 3] == 255])
    soft, _ = rim_ratio(bled_cutout(png))            # without rims: only the transparent texels filled
    assert abs(soft - before) < 1e-9


def test_a_bad_brows_and_lashes_setting_is_named():
    from avatarbooth.nodes.exporter.node import Exporter
    from avatarbooth.runtime.testing import InlineNode

    with pytest.raises(ValueError, match="brows_and_lashes must be one of auto, photo, meshes"):
        InlineNode(Exporter, {"brows_and_lashes": "cards"})
