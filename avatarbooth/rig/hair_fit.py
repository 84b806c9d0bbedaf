"""The rig's hair assets (assets/rig/hair/, built by `avatarbooth rig hair`) and their fit to
one avatar's head.

A proxy (a hair style, the eyebrows, the eyelashes) holds the same linear model as the rig:
P(w, v) = P0 + Σ_k w_k D^face_k + Σ_m v_m D^body_m, so the exporter places it on a baked
identity with the identity's own weights, floor offset and scale (``fit_proxy``), a few
thousand multiply-adds per shape. ``scalp_fit`` measures how the hair sits on the head: no
poke-through (no hair vertex under the skin) and no gap (scalp under the hair within a few mm of
it).
"""
from __future__ import annotations

import functools
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

#: the operator's word for "no hair" (a bald bare head)
NONE = "none"
#: the style of a female subject whose hair has the short silhouette from the front
TIED_BACK = "ponytail01"


def style_names(asset_dir: str | Path | None = None) -> list[str]:
    """The hair styles in assets/rig/hair/hair.json (for the CLI's --hair), [] without assets."""
    d = Path(asset_dir) if asset_dir else default_hair_dir()
    try:
        meta = json.loads((d / "hair.json").read_text())
    except (OSError, ValueError):
        return []
    return [n for n, p in meta.get("proxies", {}).items() if p.get("kind") == "hair"]


class HairAssetError(RuntimeError):
    """The hair assets are missing or do not belong to this rig."""


@dataclass(frozen=True)
class Proxy:
    """One proxy mesh: neutral (n, 3) float32 metres on F0, uv (n, 2), tris (T, 3), shape deltas
    face (15, n, 3) / body (4, n, 3) (dense), anim (67, n, 3) or None, its texture PNG bytes."""
    name: str
    kind: str            # "hair" | "eyebrows" | "eyelashes"
    hair_class: str
    neutral: np.ndarray
    uv: np.ndarray
    tris: np.ndarray
    face: np.ndarray
    body: np.ndarray
    anim: np.ndarray | None
    png: bytes


class HairAssets:
    """assets/rig/hair/: the styles, eyebrows and eyelashes of one rig version."""

    def __init__(self, asset_dir: str | Path, rig):
        self.asset_dir = Path(asset_dir)
        meta_path, npz_path = self.asset_dir / "hair.json", self.asset_dir / "hair.npz"
        if not meta_path.is_file() or not npz_path.is_file():
            raise HairAssetError(f"{self.asset_dir}: hair.json/hair.npz missing — build them with "
                                 "`avatarbooth rig hair --source DIR` (MakeHuman's CC0 hair proxies)")
        self.meta = json.loads(meta_path.read_text())
        if self.meta.get("rig_version") != rig.version:
            raise HairAssetError(f"{self.asset_dir}: built for rig {self.meta.get('rig_version')}, the rig is "
                                 f"{rig.version} — rebuild with `avatarbooth rig hair --source DIR`")
        npz = np.load(npz_path, allow_pickle=False)
        nf, nb, na = len(rig.face_names), len(rig.body_names), len(rig.anim_names)
        self.proxies: dict[str, Proxy] = {}
        for name, info in self.meta["proxies"].items():
            n = len(npz[f"{name}_neutral"])

            def dense(group, count):
                key = f"{name}_{group}"
                if key not in npz:
                    return None
                out = np.zeros((count, n, 3), np.float32)
                out[npz[key + "_ids"]] = npz[key]
                return out

            self.proxies[name] = Proxy(name, info["kind"], info["class"], npz[f"{name}_neutral"],
                                       npz[f"{name}_uv"], npz[f"{name}_tris"].astype(np.int64),
                                       dense("face", nf), dense("body", nb), dense("anim", na),
                                       (self.asset_dir / info["texture"]).read_bytes())
        self.class_default: dict[str, str] = dict(self.meta["class_default"])
        self.eyebrows: str = self.meta["eyebrows"]
        self.eyelashes: str = self.meta["eyelashes"]

    def texture_mean_linear(self, name: str) -> float:
        """Mean linear grey of a proxy's texture under its cut-out (for tinting to a colour)."""
        return float(self.meta["proxies"][name].get("texture_mean_linear", 1.0))

    @property
    def styles(self) -> list[str]:
        """Names of the hair styles (the values `--hair` takes besides `none`)."""
        return [n for n, p in self.proxies.items() if p.kind == "hair"]

    def style_for(self, requested: str | None, hair_class: str | None, gender: str | None = None) -> str | None:
        """The style to draw: the operator's `requested` (a style name or "none") first, else the
        default style of the photo's `hair_class` ("bald" → None); short-silhouette hair of a
        female subject is most often long hair tied back: the tied-back style (ponytail01).
        Raises ValueError naming the styles for an unknown name."""
        if requested:
            r = str(requested).strip().lower()
            if r == NONE:
                return None
            if r not in self.styles:
                raise ValueError(f"hair style {requested!r} is unknown: choose one of {', '.join(self.styles)} or none")
            return r
        if not hair_class or hair_class == "bald":
            return None
        if hair_class == "short" and gender == "female" and TIED_BACK in self.styles:
            return TIED_BACK
        return self.class_default.get(hair_class)


def hair_override(name: str, asset_dir: str | Path | None = None) -> dict:
    """The capture overrides of the operator's ``--hair NAME|none``: {"hair": name, "helmet":
    False} (hair shows on the bare head only). Raises ValueError naming the styles."""
    n = str(name).strip().lower()
    styles = style_names(asset_dir)
    if n != NONE and n not in styles:
        raise ValueError(f"--hair {name!r}: no such style; choose one of {', '.join(styles) or '(no hair assets: '}"
                         f"{'' if styles else 'build them with `avatarbooth rig hair --source DIR`)'} or none")
    return {"hair": n, "helmet": False}


def default_hair_dir() -> Path:
    from . import default_asset_dir

    return default_asset_dir() / "hair"


@functools.lru_cache(maxsize=4)
def _load(asset_dir: str, rig_id: int, rig) -> HairAssets:
    return HairAssets(asset_dir, rig)


def load_hair(rig, asset_dir: str | Path | None = None) -> HairAssets:
    """The hair assets next to the rig (cached per process and rig)."""
    if asset_dir is None and getattr(rig, "asset_dir", None) is None:
        raise HairAssetError("this rig has no asset folder, hence no hair assets")
    d = Path(asset_dir) if asset_dir else Path(rig.asset_dir) / "hair"
    return _load(str(d), id(rig), rig)


def fit_proxy(proxy: Proxy, face_weights, body_weights, floor_offset: float, scale: float) -> np.ndarray:
    """The proxy on one baked identity (identity.BakedIdentity's final face weights (15,), body
    weights (4,), floor offset and scale): (n, 3) float32 metres, soles on y = 0."""
    w = np.asarray(face_weights, np.float32)
    v = np.asarray(body_weights, np.float32)
    p = proxy.neutral + np.tensordot(w, proxy.face, 1) + np.tensordot(v, proxy.body, 1)
    p[:, 1] -= np.float32(floor_offset)
    return (p * np.float32(scale)).astype(np.float32)


@functools.lru_cache(maxsize=8)
def _scalp_rows(rig, min_head_weight: float) -> np.ndarray:
    rows = np.concatenate([np.arange(rig.parts[p].vertices.start, rig.parts[p].vertices.stop)
                           for p in ("body", "head")])
    j = list(rig.joint_names).index("Head")
    sj, sw = np.asarray(rig.skin_joints)[rows], np.asarray(rig.skin_weights)[rows]
    return rows[np.where(sj == j, sw, 0).sum(1) > min_head_weight]


def scalp_rows(rig, min_head_weight: float = 0.6) -> np.ndarray:
    """Rig rows of the skin skinned to the Head bone by more than `min_head_weight` (the scalp,
    forehead, face, ears); cached per rig."""
    return _scalp_rows(rig, float(min_head_weight))


def surface_samples(verts: np.ndarray, tris: np.ndarray, n: int = 3) -> np.ndarray:
    """Points spread over a triangle mesh: (T·n(n+1)/2, 3) at the barycentric grid of step 1/n
    on every triangle (the hair's surface as points, for distances to it)."""
    bary = np.array([(i, j, n - i - j) for i in range(n + 1) for j in range(n + 1 - i)], np.float32) / n
    return np.einsum("sk,tkc->tsc", bary, verts[tris]).reshape(-1, 3)


def skin_rows(rig) -> np.ndarray:
    """Rig rows of the skin (body and head parts)."""
    return np.concatenate([np.arange(rig.parts[p].vertices.start, rig.parts[p].vertices.stop)
                           for p in ("body", "head")])


def scalp_fit(skin_verts: np.ndarray, skin_normals: np.ndarray, hair: np.ndarray, hair_tris: np.ndarray,
              covered: np.ndarray, near_m: float = 0.02) -> dict:
    """How a hair mesh sits on a head (metres). skin_verts, skin_normals (S, 3): the skin (unit
    normals); hair (n, 3), hair_tris (T, 3): the fitted hair; covered (S,) bool: the skin the
    style covers (the scalp under it).

    poke-through: hair vertices within `near_m` of the skin that lie under it — signed distance
    along the nearest skin vertex's normal below −1 mm (the skin shows through the hair there);
    gap: for every covered skin vertex the distance to the hair's surface (its inner layer),
    max and 95th percentile. Returns {"poke_through": count, "min_signed_mm", "gap_max_mm",
    "gap_p95_mm"}."""
    from scipy.spatial import cKDTree

    dist, j = cKDTree(skin_verts).query(hair)
    near = dist < near_m
    signed = np.einsum("nc,nc->n", hair[near] - skin_verts[j[near]], skin_normals[j[near]])
    d, _ = cKDTree(surface_samples(hair, hair_tris)).query(skin_verts[covered])
    return {"poke_through": int((signed < -1e-3).sum()),
            "min_signed_mm": round(float(signed.min()) * 1e3, 2) if len(signed) else 0.0,
            "gap_max_mm": round(float(d.max()) * 1e3, 2) if len(d) else 0.0,
            "gap_p95_mm": round(float(np.percentile(d, 95)) * 1e3, 2) if len(d) else 0.0}


@functools.lru_cache(maxsize=32)
def _smoothing(tris_key: bytes, n: int):
    """(n, n) sparse row-normalised adjacency (with self) of a triangle mesh."""
    from scipy import sparse

    tris = np.frombuffer(tris_key, np.int64).reshape(-1, 3)
    i = np.concatenate([tris[:, 0], tris[:, 1], tris[:, 2], tris[:, 1], tris[:, 2], tris[:, 0], np.arange(n)])
    j = np.concatenate([tris[:, 1], tris[:, 2], tris[:, 0], tris[:, 0], tris[:, 1], tris[:, 2], np.arange(n)])
    a = sparse.csr_matrix((np.ones(len(i), np.float32), (i, j)), shape=(n, n))
    a.data[:] = 1.0
    return sparse.diags(1.0 / np.asarray(a.sum(1)).ravel()) @ a


def push_out_of_skin(hair: np.ndarray, skin_verts: np.ndarray, skin_normals: np.ndarray,
                     margin_m: float = 0.0015, near_m: float = 0.02, tree=None, tris=None,
                     smooth_steps: int = 4, candidates: np.ndarray | None = None) -> tuple[np.ndarray, int]:
    """Hair vertices that lie under the skin (or closer above it than `margin_m`), within `near_m`
    of it, moved out along the nearest skin vertex's normal to `margin_m` above it — where a
    subject's ears or head bulge through a style. With the hair's triangles `tris` the push is
    spread over the neighbours (`smooth_steps` rounds of averaging, never below a vertex's own
    push), so the cards bend instead of folding. hair (n, 3), skin_verts / skin_normals (S, 3)
    metres (unit normals); `candidates`: the only vertices that can be near the skin (indices),
    to look up fewer → (hair (n, 3) float32, vertices pushed)."""
    from scipy.spatial import cKDTree

    tree = tree or cKDTree(skin_verts)
    cand = np.arange(len(hair)) if candidates is None else np.asarray(candidates, np.int64)
    dist, j = tree.query(np.asarray(hair)[cand], distance_upper_bound=near_m)
    near = np.isfinite(dist)
    idx, j = cand[near], j[near]
    n = skin_normals[j]
    signed = np.einsum("nc,nc->n", hair[idx] - skin_verts[j], n)
    low = signed < margin_m - 1e-4          # (those already pushed to the margin stay)
    push = np.zeros((len(hair), 3), np.float32)
    push[idx[low]] = ((margin_m - signed[low])[:, None] * n[low]).astype(np.float32)
    if tris is not None and low.any() and smooth_steps:
        a = _smoothing(np.ascontiguousarray(tris, np.int64).tobytes(), len(hair))
        own = np.linalg.norm(push, axis=1)
        spread = push
        for _ in range(smooth_steps):
            spread = a @ spread
            keep = own > np.linalg.norm(spread, axis=1)
            spread[keep] = push[keep]
        # every vertex under the skin still gets its own push along its skin normal
        moved = idx[low]
        need = margin_m - signed[low] - np.einsum("nc,nc->n", spread[moved], n[low])
        spread[moved] += np.maximum(need, 0.0)[:, None] * n[low]
        push = spread.astype(np.float32)
    return (np.asarray(hair, np.float32) + push), int(low.sum())


def fit_hair_to_head(proxy: Proxy, baked, skin_normals: np.ndarray, rig, passes: int = 8,
                     margin_m: float = 0.0015) -> tuple[np.ndarray, int]:
    """A hair style (or the eyebrows) on one baked identity (BakedIdentity), pushed out to
    `margin_m` above the scalp where the subject's head or ears would poke through it (`passes` rounds: a moved vertex can meet
    another part of the skin). skin_normals (V, 3) of the baked mesh. Returns ((n, 3) float32
    metres, vertices pushed)."""
    from scipy.spatial import cKDTree

    pos = fit_proxy(proxy, baked.face_weights, baked.body_weights, baked.floor_offset, baked.scale)
    rows = scalp_rows(rig)
    skin, normals = baked.vertices[rows], skin_normals[rows]
    tree = cKDTree(skin)
    # the vertices that can come near the scalp: within 4 cm of it (a push moves a few mm)
    d, _ = tree.query(pos, distance_upper_bound=0.04)
    cand = np.flatnonzero(np.isfinite(d))
    pushed = 0
    for _ in range(passes):
        before = pos
        pos, moved = push_out_of_skin(pos, skin, normals, margin_m=margin_m, tree=tree, tris=proxy.tris,
                                      candidates=cand)
        # a push spread along a card can carry a far vertex towards the skin: look it up next time
        cand = np.union1d(cand, np.flatnonzero(np.any(pos != before, axis=1)))
        pushed += moved
        if not moved:
            break
    return pos, pushed


#: the eyes' box a fringe is trimmed out of: the outer eye corners' span (landmarks 36, 45) grown
#: by this fraction of it on each side, from the chin (8) up to this far above the brows' top
#: (17–26, metres), everything in front of the outer eye corners less this depth (metres)
FRINGE_SIDE_FRACTION = 0.08
FRINGE_ABOVE_BROWS_M = 0.004
FRINGE_BEHIND_CORNERS_M = 0.01


def fringe_box(landmarks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(lo (3,), hi (3,)) metres: the box in front of the eyes and brows a fringe is trimmed out
    of (:data:`FRINGE_SIDE_FRACTION` ...), for the head's 68 ``landmarks`` (68, 3) (y up, the
    face toward +z); open toward +z (hi[2] = inf)."""
    p = np.asarray(landmarks, np.float64)
    x0, x1 = sorted((p[36, 0], p[45, 0]))
    grow = FRINGE_SIDE_FRACTION * (x1 - x0)
    lo = np.array([x0 - grow, p[8, 1], min(p[36, 2], p[45, 2]) - FRINGE_BEHIND_CORNERS_M])
    hi = np.array([x1 + grow, p[17:27, 1].max() + FRINGE_ABOVE_BROWS_M, np.inf])
    return lo, hi


def _inside_box(v: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    return np.all((v > lo) & (v < hi), axis=-1)


def clear_of_eyes(verts: np.ndarray, tris: np.ndarray, landmarks: np.ndarray) -> np.ndarray:
    """The hair's triangles without those in front of the eyes and brows: a fringe trimmed to the
    brows. MakeHuman's bobs sweep a fringe over one eye, which a photo whose 68 landmarks were
    all found does not show (the eyes and brows were seen) and which hides an eye from the
    cameras. verts (n, 3) metres (y up, the face toward +z), tris (T, 3), landmarks (68, 3) of
    the same head → (T', 3), the triangles with no vertex in the box (:func:`fringe_box`).
    Whole triangles go, so the fringe's edge is a staircase of the cards' triangles;
    :func:`cut_clear_of_eyes` cuts them along the box instead."""
    lo, hi = fringe_box(landmarks)
    inside = _inside_box(np.asarray(verts, np.float64), lo, hi)
    t = np.asarray(tris)
    return t[~inside[t].any(axis=1)]


def cut_clear_of_eyes(verts: np.ndarray, tris: np.ndarray, landmarks: np.ndarray,
                      attributes: tuple = ()) -> tuple[np.ndarray, np.ndarray, list, list]:
    """:func:`clear_of_eyes` with a straight edge: the triangles with some vertices in the fringe
    box and some out are split along the box's faces and only their pieces outside kept, so the
    fringe ends in straight cuts along the brows and beside the eyes instead of a staircase of
    whole triangles (a bob's side lock showed a notch beside the eye).

    verts (n, 3) metres, tris (T, 3), landmarks (68, 3); ``attributes``: per-vertex arrays
    interpolated at the cuts like the positions, each (n, ...) or, for the animation deltas,
    (K, n, 3) (pass it with the vertex axis first: ``anim.transpose(1, 0, 2)``). Returns
    (verts (n', 3), tris (T', 3), [attributes with n' vertices], cuts); the first n vertices are
    the input's, the new ones (the cut points) follow, vertex n + k at ``a + s (b − a)`` of
    ``cuts[k] = (a, b, s)`` (a, b earlier vertices): what lets a checker rebuild the cut on the
    asset's template (:func:`extend_by_cuts`). A triangle with no vertex in the box is kept whole,
    as by :func:`clear_of_eyes`."""
    lo, hi = fringe_box(landmarks)
    v0 = np.asarray(verts, np.float64)
    a0 = [np.asarray(a) for a in attributes]
    n0 = len(v0)
    t = np.asarray(tris, np.int64)
    hit = _inside_box(v0, lo, hi)[t]
    keep = t[~hit.any(axis=1)]
    crossing = t[hit.any(axis=1) & ~hit.all(axis=1)]
    extra_v: list[np.ndarray] = []
    extra_a: list[list[np.ndarray]] = [[] for _ in attributes]
    cache: dict[tuple, int] = {}
    cuts: list[tuple[int, int, float]] = []

    def point(i: int) -> np.ndarray:
        return v0[i] if i < n0 else extra_v[i - n0]

    def cut(i: int, j: int, axis: int, c: float) -> int:
        a, b = (i, j) if i < j else (j, i)      # one cut point per edge and plane, whichever triangle asks
        key = (a, b, axis, c)
        if key not in cache:
            pa, pb = point(a), point(b)
            s = (c - pa[axis]) / (pb[axis] - pa[axis])
            extra_v.append(pa + s * (pb - pa))
            cuts.append((a, b, float(s)))
            for k, base in enumerate(a0):
                xa = np.asarray(base[a] if a < n0 else extra_a[k][a - n0], np.float64)
                xb = np.asarray(base[b] if b < n0 else extra_a[k][b - n0], np.float64)
                extra_a[k].append(xa + s * (xb - xa))
            cache[key] = n0 + len(extra_v) - 1
        return cache[key]

    def split(poly: list[int], axis: int, c: float) -> list[list[int]]:
        """A convex polygon (vertex ids) -> its pieces below and above the plane x[axis] = c."""
        side = [point(i)[axis] < c for i in poly]
        if all(side) or not any(side):
            return [poly]
        below, above = [], []
        for k, i in enumerate(poly):
            j = poly[(k + 1) % len(poly)]
            (below if side[k] else above).append(i)
            if side[k] != side[(k + 1) % len(poly)]:
                m = cut(i, j, axis, c)
                below.append(m)
                above.append(m)
        return [q for q in (below, above) if len(q) >= 3]

    planes = [(ax, float(c)) for ax in range(3) for c in (lo[ax], hi[ax]) if np.isfinite(c)]
    box = [(float(lo[ax]), float(hi[ax])) for ax in range(3)]
    pieces = []
    for tri in crossing:
        polys = [list(map(int, tri))]
        corners = v0[tri]
        for ax, c in planes:
            if corners[:, ax].min() < c < corners[:, ax].max():   # only the faces the triangle straddles
                polys = [q for poly in polys for q in split(poly, ax, c)]
        for poly in polys:
            centre = [sum(point(i)[ax] for i in poly) / len(poly) for ax in range(3)]
            if not all(lo_ < x < hi_ for x, (lo_, hi_) in zip(centre, box)):
                pieces += [[poly[0], poly[k], poly[k + 1]] for k in range(1, len(poly) - 1)]
    out_t = np.concatenate([keep, np.asarray(pieces, np.int64).reshape(-1, 3)])
    out_v = np.concatenate([v0, np.asarray(extra_v, np.float64).reshape(-1, 3)])
    out_a = [np.concatenate([base, np.asarray(extra, np.float64).reshape((-1,) + base.shape[1:]).astype(base.dtype)])
             for base, extra in zip(a0, extra_a)]
    return out_v.astype(np.asarray(verts).dtype), out_t, out_a, cuts


def extend_by_cuts(values: np.ndarray, cuts) -> np.ndarray:
    """``values`` (n, ...) per vertex extended by the cut points of :func:`cut_clear_of_eyes`
    (``cuts`` [(a, b, s)], in order): (n + len(cuts), ...) — e.g. the hair asset's template
    positions for the exported, cut fringe."""
    base = np.asarray(values, np.float64)
    n = len(base)
    extra: list[np.ndarray] = []
    for a, b, s in cuts:
        a, b = int(a), int(b)
        if not (0 <= a < n + len(extra) and 0 <= b < n + len(extra)):
            raise ValueError(f"a cut refers to vertex {max(a, b)} of {n + len(extra)}")
        xa = base[a] if a < n else extra[a - n]
        xb = base[b] if b < n else extra[b - n]
        extra.append(xa + float(s) * (xb - xa))
    return np.concatenate([base, np.asarray(extra, np.float64).reshape((-1,) + base.shape[1:])])
