"""Hair, eyebrows and eyelashes for the template rig: MakeHuman's CC0 system proxies re-expressed
on the rig (paper §7 leaves the head bald or helmeted; this gives the bare head its hair).

`avatarbooth rig hair --source DIR` reads a folder of MakeHuman proxies (``hair/<style>/``,
``eyebrows/<name>/``, ``eyelashes/<name>/`` with ``.mhclo`` + ``.obj`` + ``.mhmat`` + diffuse
PNG; see that folder's SOURCES.md) and writes ``assets/rig/hair/``:

- ``hair.npz``: per proxy its vertices on the rig's neutral head F0 (metres, T-pose), UVs,
  triangles, and its deltas for every face identity shape, every body shape and (eyebrows,
  eyelashes) every animation shape — the same linear model as the rig itself, so an exported
  avatar computes its hair as ``neutral + Σ w_k D_k`` with the face fit's and body fit's weights;
- ``<proxy>.png``: the diffuse texture down-scaled, its colour taken out (grey detail in RGB,
  the cut-out in alpha), so the exporter tints it with the colour measured in the photo;
- ``hair.json``: the styles, their class (short/medium/long/volume), vertex counts, the files'
  sha256 and the source folder's licence.

How a proxy vertex is placed (MakeHuman ``shared/proxy.py``, ``Proxy.getCoords``): the .mhclo
binds it to three hm08 vertices with barycentric weights plus an offset scaled by the head's
extent, p = Σ_i w_i B[r_i] + S(B) δ. hm08's helper vertices (the eyelash and hair helpers that
bob01, long01 and braid01 bind to) are not rig vertices, so the builder rebuilds the whole hm08
mesh — helpers included — in the rig's state (B0's macro, the F0 face, the T-pose, metres) from
the anny wheel, and evaluates the binding there and on every shape's target: each shape delta of
a proxy is p(B + Δ_k) − p(B). head_size scales the proxy rigidly with the head about the neck
pivot; the body shapes (built fold-free on the rig) are carried over from the nearest scalp
vertices. The result follows the fitted head per subject with no binding at export time.
"""
from __future__ import annotations

import hashlib
import json
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .spec import ARKIT_NAMES, BODY, DM, FACE_PAIRS, VISEME_NAMES, VISEME_RECIPES

#: the styles built, their class as the photo classifier names them, and their draw order
#: (MakeHuman's z_depth). short02 and afro01 are left out: their diffuse textures are missing
#: from the source (Git LFS objects that could not be fetched), see SOURCES.md there.
HAIR_STYLES = {
    "short04": "short",     # cropped, the closest to a buzz cut
    "short01": "short",
    "short03": "short",
    "bob02": "medium",
    "bob01": "medium",
    "ponytail01": "long",
    "long01": "long",
    "braid01": "long",
}
#: the style each photo class gets by default ("volume": the fullest of the medium styles;
#: the afro has no texture in the source)
CLASS_DEFAULT = {"short": "short01", "medium": "bob02", "long": "long01", "volume": "bob01"}
EYEBROWS = "eyebrow001"
EYELASHES = "eyelashes01"
HAIR_TEX = 512
SMALL_TEX = 256
SCALP_HEAD_WEIGHT = 0.6


@dataclass
class Binding:
    """One .mhclo: (n, 3) hm08 vertex indices, (n, 3) weights, (n, 3) offsets (dm), the three
    axis scale references (a, b, reference distance) and the header."""
    refs: np.ndarray
    weights: np.ndarray
    offsets: np.ndarray
    scales: dict
    header: dict


def read_mhclo(path: Path) -> Binding:
    """Parse a MakeHuman .mhclo (header keys, ``verts 0``, one row per proxy vertex: three hm08
    indices, three weights, an offset; or one index = copy that vertex)."""
    header, scales, rows = {}, {}, []
    in_verts = False
    for line in Path(path).read_text(encoding="utf-8", errors="replace").splitlines():
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.split()
        if in_verts and re.fullmatch(r"-?\d+", parts[0]):
            if len(parts) == 1:
                rows.append([int(parts[0])] * 3 + [1.0, 0.0, 0.0, 0.0, 0.0, 0.0])
            elif len(parts) >= 9:
                rows.append([int(parts[0]), int(parts[1]), int(parts[2])] + [float(x) for x in parts[3:9]])
            else:
                raise ValueError(f"{path}: binding row {s!r} has {len(parts)} fields, expected 1 or 9")
            continue
        key = parts[0]
        if key == "verts":
            in_verts = True
        elif key in ("x_scale", "y_scale", "z_scale"):
            scales[key[0]] = (int(parts[1]), int(parts[2]), float(parts[3]))
        else:
            header.setdefault(key, []).append(" ".join(parts[1:]))
    if not rows:
        raise ValueError(f"{path}: no binding rows after `verts 0`")
    a = np.array(rows, np.float64)
    return Binding(a[:, :3].astype(np.int64), a[:, 3:6], a[:, 6:9], scales, header)


def proxy_coords(b: Binding, verts_dm: np.ndarray) -> np.ndarray:
    """MakeHuman's Proxy.getCoords: p = Σ_i w_i B[r_i] + S δ, S = diag(|B[a]−B[b]| / d) per axis.
    verts_dm (19158, 3) hm08 coordinates → (n, 3) in the same unit."""
    p = np.einsum("nk,nkc->nc", b.weights, verts_dm[b.refs])
    s = np.ones(3)
    for axis, c in (("x", 0), ("y", 1), ("z", 2)):
        if axis in b.scales:
            i, j, d = b.scales[axis]
            s[c] = abs(verts_dm[i, c] - verts_dm[j, c]) / d
    return p + b.offsets * s


def read_obj(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Wavefront .obj of a proxy: (n, 3) vertices, (t, 2) UVs, (f, k) vertex and UV indices of
    its faces (quads; triangles padded by repeating the last corner)."""
    v, vt, fv, ft = [], [], [], []
    for line in Path(path).read_text(encoding="utf-8", errors="replace").splitlines():
        if line.startswith("v "):
            v.append(line.split()[1:4])
        elif line.startswith("vt "):
            vt.append(line.split()[1:3])
        elif line.startswith("f "):
            corners = [c.split("/") for c in line.split()[1:]]
            if len(corners) == 3:
                corners.append(corners[-1])
            if len(corners) != 4:
                raise ValueError(f"{path}: a face with {len(corners)} corners (expected 3 or 4)")
            fv.append([int(c[0]) - 1 for c in corners])
            ft.append([int(c[1]) - 1 if len(c) > 1 and c[1] else 0 for c in corners])
    return (np.array(v, np.float64), np.array(vt, np.float64), np.array(fv, np.int64), np.array(ft, np.int64))


def split_at_uv_seams(fv: np.ndarray, ft: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One glTF vertex per (proxy vertex, UV) pair. Returns (source proxy vertex (m,), UV index
    (m,), triangles (T, 3) into the m vertices; degenerate padded triangles dropped)."""
    key = fv.astype(np.int64) * 1_000_000 + ft
    ukeys, inv = np.unique(key.ravel(), return_inverse=True)
    q = inv.reshape(-1, 4)
    tris = np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]])
    tris = tris[(tris[:, 0] != tris[:, 1]) & (tris[:, 1] != tris[:, 2]) & (tris[:, 0] != tris[:, 2])]
    return ukeys // 1_000_000, ukeys % 1_000_000, tris


def grey_cutout(rgba: np.ndarray, size: int) -> np.ndarray:
    """The diffuse RGBA texture as tintable grey detail: luminance normalised so the bright
    strands are 1 (its 90th percentile under the cut-out) and its contrast halved (square root:
    tinted dark, the artist's highlights would read as grey streaks), alpha kept; resized to
    size². (H, W, 4) uint8 BGRA → (size, size, 4) uint8."""
    import cv2

    if rgba.ndim != 3 or rgba.shape[2] != 4:
        raise ValueError("the diffuse texture has no alpha channel (hair cards need the cut-out)")
    small = cv2.resize(rgba, (size, size), interpolation=cv2.INTER_AREA)
    lum = small[..., :3].astype(np.float32) @ np.array([0.114, 0.587, 0.299], np.float32)
    on = small[..., 3] > 127
    ref = float(np.percentile(lum[on], 90)) if on.any() else 255.0
    g = np.round(np.sqrt(np.clip(lum / max(ref, 1.0), 0, 1)) * 255.0).astype(np.uint8)
    # a faint cut-out (the eyebrows' strands stay under 70 % alpha) is stretched so its strands
    # pass the exporter's alpha test
    a = small[..., 3].astype(np.float32)
    top = float(np.percentile(a[a > 10], 97)) if (a > 10).any() else 255.0
    alpha = np.clip(a * (255.0 / max(top, 64.0)), 0, 255).astype(np.uint8)
    return np.dstack([g, g, g, alpha])


#: where the photo's eyebrows lie in the face texture: the 68 landmarks 17–26 trace the brows'
#: upper edge, the brow's middle is this far below them (metres)
BROW_BELOW_LANDMARKS_M = 0.0035


def align_eyebrows(neutral: np.ndarray, face: np.ndarray, rig) -> np.ndarray:
    """The eyebrow proxy moved up or down, each side on its own, so that on the mid identity its
    middle lies BROW_BELOW_LANDMARKS_M under the rig's brow landmarks 17–21 / 22–26 — where the
    face texture paints the photo's own brows (MakeHuman's brows sit lower, and drawn there they
    show as a second line under the painted ones). neutral (n, 3), face (15, n, 3) → (n, 3)."""
    w = np.full(len(rig.face_names), 0.5)
    mid = neutral + np.tensordot(w, face, 1)
    lm = rig.face_landmarks(w)
    out = neutral.copy()
    for side, rows in ((-1, slice(17, 22)), (1, slice(22, 27))):
        sel = np.sign(mid[:, 0]) == side
        if sel.any():
            out[sel, 1] += float(lm[rows, 1].mean()) - BROW_BELOW_LANDMARKS_M - float(mid[sel, 1].mean())
    return out


class _RigState:
    """hm08 rebuilt in the rig's state (every vertex, helpers included), and its shape deltas."""

    def __init__(self, wheel_path, rig):
        from .build import face_identity_targets
        from .makehuman import Wheel, macro_mesh, read_base_mesh
        from .skeleton import apply_lbs, lbs_linear, read_skeleton, tpose_transforms

        wheel = Wheel(wheel_path)
        base = read_base_mesh(wheel)
        n = len(base.verts)
        skel = read_skeleton(wheel, n, base.verts)
        b0_a = macro_mesh(wheel, base, **rig.meta["b0_macro"])
        R, t, _ = tpose_transforms(skel, base, b0_a)
        body_t = apply_lbs(skel.weights, R, t, b0_a)[BODY[0]:BODY[1] + 1]
        self.offset = np.array([-(body_t[:, 0].max() + body_t[:, 0].min()) / 2, -body_t[:, 1].min(),
                                -(body_t[:, 2].max() + body_t[:, 2].min()) / 2])
        face_d, f0_a, _ = face_identity_targets(wheel, b0_a)
        self.f0_dm = apply_lbs(skel.weights, R, t, f0_a)            # (n, 3) T-pose dm
        self.face_d_dm = lbs_linear(skel.weights, R, face_d)         # (14, n, 3)
        self.units_dm = {u: lbs_linear(skel.weights, R, wheel.faceunit(u)) for u in ARKIT_NAMES}
        self.rig = rig
        src = np.asarray(rig.source_index)
        self.rows = np.flatnonzero(src >= 0)
        self.src = src[self.rows]
        # the rig's neutral head is F0 scaled by s(0) about the pivot with head weight a_v:
        # check the rebuilt state against it (a wrong wheel or a changed builder shows here)
        a = np.asarray(rig.head_weight, np.float64)[self.rows, None]
        self.s0 = rig.head_scale(0.0)
        pivot = np.asarray(rig.face_pivot, np.float64)
        mine = self.to_m(self.f0_dm[self.src])
        mine = mine + (self.s0 - 1.0) * a * (mine - pivot)
        err = float(np.abs(mine - np.asarray(rig.neutral, np.float64)[self.rows]).max())
        if err > 5e-4:
            raise ValueError(f"the wheel's hm08 rebuilt in the rig's state is {err * 1e3:.2f} mm off the rig's "
                             "neutral mesh: rebuild the rig (`avatarbooth rig build`) from the same wheel first")
        self.rebuild_error_m = err

    def to_m(self, p_dm):
        return (np.asarray(p_dm) + self.offset) * DM

    def proxy(self, b: Binding) -> dict:
        """Neutral positions (n, 3) m and the face (15, n, 3), body (4, n, 3), animation
        (67, n, 3) deltas of one binding in the rig's frame."""
        rig = self.rig
        pivot = np.asarray(rig.face_pivot, np.float64)
        p0 = self.to_m(proxy_coords(b, self.f0_dm))
        neutral = p0 + (self.s0 - 1.0) * (p0 - pivot)            # rigid with the head (a = 1)
        face = np.zeros((len(rig.face_names), len(p0), 3))
        for k in range(len(FACE_PAIRS)):
            face[k] = (proxy_coords(b, self.f0_dm + self.face_d_dm[k]) - proxy_coords(b, self.f0_dm)) * DM
        k_hs = rig.head_size_index
        span = rig.head_scale(1.0) - rig.head_scale(0.0)
        face[k_hs] = span * (p0 - pivot)        # the rig: SPAN · (unscaled F0 − pivot)
        # body shapes: carried from the nearest scalp/face vertices of the rig (they move the head
        # nearly rigidly); inverse-distance weights of the 12 nearest
        from .shapes import knn_transport

        head = self._head_rows()
        ti, tw = knn_transport(np.asarray(rig.neutral, np.float64)[head], neutral, k=12)
        body = np.einsum("nk,bnkc->bnc", tw, np.asarray(rig.body_deltas, np.float64)[:, head[ti]])
        unit = {u: (proxy_coords(b, self.f0_dm + self.units_dm[u]) - proxy_coords(b, self.f0_dm)) * DM
                for u in ARKIT_NAMES}
        anim = np.zeros((len(rig.anim_names), len(p0), 3))
        for i, v in enumerate(VISEME_NAMES):
            for name, w in VISEME_RECIPES[v].items():
                for un in ([name[:-1] + "Left", name[:-1] + "Right"] if name.endswith("*") else [name]):
                    anim[i] += w * unit[un]
        for j, u in enumerate(ARKIT_NAMES):
            anim[len(VISEME_NAMES) + j] = unit[u]
        return {"neutral": neutral, "face": face, "body": body, "anim": anim}

    def _head_rows(self) -> np.ndarray:
        rig = self.rig
        rows = np.concatenate([np.arange(rig.parts[p].vertices.start, rig.parts[p].vertices.stop)
                               for p in ("body", "head")])
        j = list(rig.joint_names).index("Head")
        w = np.where(np.asarray(rig.skin_joints)[rows] == j, np.asarray(rig.skin_weights)[rows], 0).sum(1)
        return rows[w > SCALP_HEAD_WEIGHT]


def _proxy_dir(source: Path, kind: str, name: str) -> Path:
    d = source / kind / name
    if not (d / f"{name}.mhclo").is_file():
        raise FileNotFoundError(f"{d}/{name}.mhclo: missing — give --source the folder of MakeHuman proxies "
                                "(with hair/, eyebrows/, eyelashes/)")
    return d


def _diffuse(d: Path, name: str) -> Path:
    mat = d / f"{name}.mhmat"
    for line in mat.read_text(encoding="utf-8", errors="replace").splitlines():
        if line.startswith("diffuseTexture"):
            p = d / line.split(None, 1)[1].strip()
            if p.is_file():
                return p
            raise FileNotFoundError(f"{p}: the diffuse texture {mat.name} names is missing")
    raise ValueError(f"{mat}: names no diffuseTexture")


def build_hair(wheel_path, source: str | Path, rig, out_dir: str | Path, log=print) -> dict:
    """Build ``out_dir`` (assets/rig/hair/) from the proxies in ``source`` for ``rig``.
    Returns the summary written to hair.json."""
    import cv2

    from .build import write_npz_deterministic

    source = Path(source)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    state = _RigState(wheel_path, rig)
    log(f"hm08 rebuilt in the rig's state: {state.rebuild_error_m * 1e3:.3f} mm off the rig's neutral")
    arrays, proxies = {}, {}
    todo = [("hair", s, HAIR_TEX) for s in HAIR_STYLES] + [("eyebrows", EYEBROWS, HAIR_TEX),
                                                           ("eyelashes", EYELASHES, SMALL_TEX)]
    for kind, name, tex_size in todo:
        d = _proxy_dir(source, kind, name)
        b = read_mhclo(d / f"{name}.mhclo")
        v, vt, fv, ft = read_obj(d / b.header.get("obj_file", [f"{name}.obj"])[0])
        if len(v) != len(b.refs):
            raise ValueError(f"{d}: the .obj has {len(v)} vertices, the .mhclo binds {len(b.refs)}")
        shapes = state.proxy(b)
        if kind == "eyebrows":
            shapes["neutral"] = align_eyebrows(shapes["neutral"], shapes["face"], rig)
        vsrc, uvi, tris = split_at_uv_seams(fv, ft)
        key = name
        arrays[f"{key}_neutral"] = shapes["neutral"][vsrc].astype(np.float32)
        uv = vt[uvi].copy()
        uv[:, 1] = 1.0 - uv[:, 1]                 # obj v up -> glTF v down
        arrays[f"{key}_uv"] = uv.astype(np.float32)
        arrays[f"{key}_tris"] = tris.astype(np.int32)
        for group in ("face", "body", "anim"):
            if group == "anim" and kind == "hair":
                continue                          # hair rides the head bone, it has no face animation
            d_all = shapes[group][:, vsrc].astype(np.float32)
            moved = np.flatnonzero(np.abs(d_all).max((1, 2)) > 1e-7)
            arrays[f"{key}_{group}_ids"] = moved.astype(np.int32)
            arrays[f"{key}_{group}"] = d_all[moved]
        img = cv2.imread(str(_diffuse(d, name)), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise ValueError(f"{_diffuse(d, name)}: unreadable PNG")
        png = cv2.imencode(".png", grey_cutout(img, tex_size), [cv2.IMWRITE_PNG_COMPRESSION, 9])[1].tobytes()
        (out / f"{name}.png").write_bytes(png)
        grey = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
        on = grey[..., 3] > 127
        g = grey[..., 0][on].astype(np.float64) / 255.0
        mean_lin = float(np.where(g <= 0.04045, g / 12.92, ((g + 0.055) / 1.055) ** 2.4).mean()) if on.any() else 1.0
        proxies[name] = {"kind": kind, "class": HAIR_STYLES.get(name, kind), "vertices": int(len(vsrc)),
                         "triangles": int(len(tris)), "texture": f"{name}.png", "texture_size": tex_size,
                         "texture_mean_linear": round(mean_lin, 5),
                         "tags": b.header.get("tag", []), "uuid": (b.header.get("uuid") or [""])[0]}
        log(f"{kind} {name}: {len(vsrc)} vertices, {len(tris)} triangles, texture {len(png) / 1e3:.0f} kB")
    write_npz_deterministic(out / "hair.npz", arrays)
    files = {f: {"bytes": (out / f).stat().st_size, "sha256": hashlib.sha256((out / f).read_bytes()).hexdigest()}
             for f in ["hair.npz"] + [p["texture"] for p in proxies.values()]}
    meta = {
        "rig_version": rig.version, "proxies": proxies, "class_default": CLASS_DEFAULT,
        "eyebrows": EYEBROWS, "eyelashes": EYELASHES,
        "source": "MakeHuman system assets (makehumancommunity/makehuman-assets), CC0 1.0; "
                  "hair textures from the MakeHuman 1.1 data of the same styles (see THIRD_PARTY.md)",
        "rebuild_error_mm": round(state.rebuild_error_m * 1e3, 4),
        "files": files,
    }
    (out / "hair.json").write_text(json.dumps(meta, indent=1, sort_keys=True) + "\n")
    (out / "LICENSES.md").write_text(LICENSES_MD)
    return meta


LICENSES_MD = """# Licences of the hair assets (assets/rig/hair/)

Built by `avatarbooth rig hair --source DIR` (avatarbooth.rig.hair) from MakeHuman's system
proxies: hair styles short01, short03, short04, bob01, bob02, ponytail01, long01, braid01,
eyebrows eyebrow001, eyelashes eyelashes01 (makehumancommunity/makehuman-assets, commit
8cf9645b975a; textures of the hair styles from the MakeHuman 1.1 data of the same styles).

| part | source | licence |
|---|---|---|
| proxy meshes, their UVs and their binding to the hm08 mesh (re-expressed on the rig's vertices and shapes) | MakeHuman system assets, (c) 2020 Data Collection AB, Joel Palmius, Jonas Hauquier, released as CC0 in September 2020 | CC0 1.0 |
| textures (down-scaled, colour removed for tinting) | the same assets' diffuse textures | CC0 1.0 (the assets' README also allows their earlier AGPL/GPL licences) |
"""
