"""Mesh sanity of an exported avatar against the template rig: no spike, saw-tooth or flip.

A customised avatar is the template deformed by identity shapes (paper §4.2, §4.4) and scaled
uniformly to the subject's height. Such a deformation keeps every triangle roughly where and how
the template has it; a triangle whose normal turns far from the template's (a fold or flip), or
an edge that stretches far beyond its template length (a spike), is a visible flaw.

  flip:    angle(n_t(avatar), n_t(template)) > `max_normal_deg` (60°)
  stretch: |e(avatar)| / (s · |e(template)|) > `max_edge_ratio` (3), s the avatar's scale

Triangles degenerate in the template (area ≈ 0) have no meaningful normal and are skipped.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

MAX_NORMAL_DEG = 60.0
MAX_EDGE_RATIO = 3.0
#: the head-size weight above which the rig's head-size shape alone folds nothing
HEAD_SIZE_FOLD_FREE = 0.25


@dataclass
class GeometryReport:
    triangles: int             # triangles checked
    flipped: np.ndarray        # (k,) indices of triangles whose normal turned > max_normal_deg
    stretched: np.ndarray      # (m,) indices of triangles with an edge > max_edge_ratio × template
    worst_normal_deg: float
    worst_edge_ratio: float

    @property
    def ok(self) -> bool:
        return len(self.flipped) == 0 and len(self.stretched) == 0

    def summary(self) -> str:
        return (f"{len(self.flipped)} of {self.triangles} triangles turned > {MAX_NORMAL_DEG:.0f}° "
                f"(worst {self.worst_normal_deg:.1f}°), {len(self.stretched)} with an edge > "
                f"{MAX_EDGE_RATIO:.0f}× its template length (worst {self.worst_edge_ratio:.2f}×)")


def triangle_normals(verts: np.ndarray, tris: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(T, 3) unit normals and (T,) areas (m²) of triangles `tris` (T, 3) over `verts` (V, 3)."""
    v = np.asarray(verts, np.float64)
    t = np.asarray(tris, np.int64)
    n = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
    ln = np.linalg.norm(n, axis=1)
    return n / np.where(ln > 0, ln, 1.0)[:, None], 0.5 * ln


def edge_lengths(verts: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """(T, 3) lengths of the edges (0→1, 1→2, 2→0) of each triangle, in the units of `verts`."""
    v = np.asarray(verts, np.float64)
    t = np.asarray(tris, np.int64)
    return np.linalg.norm(v[t] - v[t[:, [1, 2, 0]]], axis=2)


def mesh_flaws(verts: np.ndarray, template: np.ndarray, tris: np.ndarray, scale: float = 1.0, *,
               max_normal_deg: float = MAX_NORMAL_DEG, max_edge_ratio: float = MAX_EDGE_RATIO,
               min_area_m2: float = 1e-10) -> GeometryReport:
    """Triangles of `verts` (V, 3) that flipped or stretched relative to `template` (V, 3).

    tris (T, 3) indices into both; scale: the avatar's uniform scale relative to the template
    (edges are compared after dividing it out).
    """
    tris = np.asarray(tris, np.int64)
    n_a, _ = triangle_normals(verts, tris)
    n_t, area_t = triangle_normals(template, tris)
    ok_t = area_t > min_area_m2
    cos = np.clip((n_a * n_t).sum(1), -1.0, 1.0)
    ang = np.degrees(np.arccos(cos))
    ang[~ok_t] = 0.0
    e_a = edge_lengths(verts, tris) / float(scale)
    e_t = edge_lengths(template, tris)
    ratio = (e_a / np.maximum(e_t, 1e-9)).max(1)
    ratio[~ok_t] = 1.0
    flipped = np.flatnonzero(ang > max_normal_deg)
    stretched = np.flatnonzero(ratio > max_edge_ratio)
    return GeometryReport(len(tris), flipped, stretched, float(ang.max(initial=0.0)), float(ratio.max(initial=0.0)))


def template_mesh(rig) -> np.ndarray:
    """(V, 3) float64: the template the avatars are compared with — the mid identity (all face
    weights 0.5, where the rig's layout is designed), no body shape, at the rig's scale."""
    w = np.full(len(rig.face_names), 0.5)
    return np.asarray(rig.neutral, np.float64) + np.tensordot(w, np.asarray(rig.face_deltas, np.float64), 1)


def part_flaws(rig, verts: np.ndarray, scale: float, parts=None) -> dict[str, GeometryReport]:
    """{part name: GeometryReport} of a baked avatar `verts` (V, 3) in the rig's vertex order."""
    ref = template_mesh(rig)
    out = {}
    for name, part in rig.parts.items():
        if parts is not None and name not in parts:
            continue
        out[name] = mesh_flaws(verts, ref, part.triangles, scale)
    return out


class FoldCheck:
    """:func:`mesh_flaws` of a fixed set of triangles, the template's side computed once.

    template (V, 3) m the reference mesh; tris (T, 3) the triangles checked (:meth:`for_rig`: a
    rig's triangles that a face shape moves). ``failing(verts, scale)`` → (k,) indices into
    ``tris`` past ``normal_deg`` / ``edge_ratio``; ``failing(verts, scale, rows=r)`` the same
    tests on the triangles ``tris[r]`` only (indices into ``tris`` again)."""

    def __init__(self, template: np.ndarray, tris: np.ndarray, normal_deg: float = MAX_NORMAL_DEG,
                 edge_ratio: float = MAX_EDGE_RATIO, min_area_m2: float = 1e-10):
        self.template = np.asarray(template, np.float64)
        self.tris = np.asarray(tris, np.int64)
        n_t, area_t = triangle_normals(self.template, self.tris)
        self.ok_t = area_t > min_area_m2
        self.n_t = n_t
        self.e_t = np.maximum(edge_lengths(self.template, self.tris), 1e-9)
        self._next = self.tris[:, [1, 2, 0]]      # each edge's far end, for the squared lengths
        self.cos_min = float(np.cos(np.radians(normal_deg)))
        self.edge_ratio = float(edge_ratio)
        _, group = np.unique(np.round(self.template * 1e6).astype(np.int64), axis=0, return_inverse=True)
        self.group = group.reshape(-1)          # vertices at one template position share a group
        self.n_groups = int(self.group.max()) + 1

    @classmethod
    def for_rig(cls, rig) -> "FoldCheck":
        """The rig's triangles (every part) that a face shape but ``head_size`` moves: a few
        thousand of the ~30 000, the only ones a face displacement can fold."""
        deltas = np.asarray(rig.face_deltas)
        moved = np.zeros(deltas.shape[1], bool)
        for k, n in enumerate(rig.face_names):
            if n != "head_size":
                moved |= (np.abs(deltas[k]) > 1e-9).any(1)
        tris = np.concatenate([np.asarray(p.triangles, np.int64) for p in rig.parts.values()])
        return cls(template_mesh(rig), tris[moved[tris].any(1)])

    def failing(self, verts: np.ndarray, scale: float = 1.0, *, normal_deg: float | None = None,
                edge_ratio: float | None = None, rows: np.ndarray | None = None) -> np.ndarray:
        cos_min = self.cos_min if normal_deg is None else float(np.cos(np.radians(normal_deg)))
        ratio_max = self.edge_ratio if edge_ratio is None else float(edge_ratio)
        tris, nxt, n_t, e_t, ok_t = self.tris, self._next, self.n_t, self.e_t, self.ok_t
        if rows is not None:
            rows = np.asarray(rows, np.int64)
            tris, nxt, n_t, e_t, ok_t = tris[rows], nxt[rows], n_t[rows], e_t[rows], ok_t[rows]
        # the unfolding calls this every round: the same tests as mesh_flaws without a square
        # root per edge or a division per normal (n·n_t < cos_min |n|; a degenerate triangle,
        # |n| = 0, counts as turned as its zero unit normal would); row by row, so a triangle's
        # verdict does not depend on which others are tested with it
        v = np.asarray(verts, np.float64)
        e = v[nxt] - v[tris]                                # (T, 3 edges, 3)
        n = np.cross(e[:, 0], -e[:, 2])
        ln = np.sqrt(np.einsum("ij,ij->i", n, n))
        dot = np.einsum("ij,ij->i", n, n_t)
        turned = np.where(ln > 0, dot < cos_min * ln, 0.0 < cos_min)
        e2 = np.einsum("tej,tej->te", e, e)
        stretched = (e2 / (float(scale) * e_t) ** 2).max(1) > ratio_max ** 2
        bad = np.flatnonzero((turned | stretched) & ok_t)
        return bad if rows is None else rows[bad]


_FOLD_CHECKS: dict = {}


def fold_check(rig) -> FoldCheck:
    """The :class:`FoldCheck` of a rig, built once per rig object."""
    hit = _FOLD_CHECKS.get(id(rig))
    if hit is None or hit[0] is not rig:
        hit = _FOLD_CHECKS[id(rig)] = (rig, FoldCheck.for_rig(rig))
    return hit[1]


@dataclass
class Unfolded:
    """What :func:`unfold_identity` did: the vertices (V, 3), the triangles failing the check's
    margins before and after, the vertices damped and the smallest factor; ``left`` and
    ``detail`` are the exporter's (triangles still past the check's limits, and a message)."""
    vertices: np.ndarray
    failing_before: int
    failing_after: int
    damped: int
    min_factor: float
    rounds: int
    left: int = 0
    detail: str = ""
    #: (m,) indices into the check's triangles of those with a damped vertex (the only ones that
    #: moved); ``settled``: every other triangle passed margins within the check's limits, so a
    #: test against those limits needs only ``moved`` (:meth:`FoldCheck.failing` ``rows``)
    moved: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    settled: bool = False


def unfold_identity(verts: np.ndarray, displacement, check: FoldCheck, scale: float = 1.0, *,
                    normal_deg: float = 55.0, edge_ratio: float = 2.8, step: float = 0.7,
                    smooth_iters: int = 3, max_rounds: int = 100, floor: float = 1e-4,
                    tie: np.ndarray | None = None) -> Unfolded:
    """Damp an avatar's identity displacement where it folds the mesh (paper §4.2: M(w) = F0 +
    Σ w_k (F_k − F0), each shape authored alone; at combined extremes small triangles of the
    lips, nostrils and jaw turn over).

    verts (V, 3) m the baked avatar; displacement (V, 3) m the part of it that may be damped
    (:func:`identity_displacement`; or a function returning it, called only if something fails), so that ``verts − displacement`` is a fold-free mesh (the
    mid face with the subject's head size and body); check: the rig's :class:`FoldCheck`;
    scale the avatar's uniform scale. Per vertex, x' = x − (1 − f) d: the factor f of the
    vertices of every triangle past the tighter margins (``normal_deg``, ``edge_ratio``, under
    the 60° / 3× limits) shrinks by ``step``, spread to its neighbours as a ramp
    (``smooth_iters`` rings, the minimum), round after round until none fails. Vertices at one
    template position (UV seams, the head–body junction) share one factor, so no crack opens.
    Returns :class:`Unfolded` (``failing_after`` > 0 when ``max_rounds`` did not suffice, or
    when every vertex of the triangles still failing is damped to ``floor`` or less: they fold
    without the displacement too, e.g. a head size at the end of its range, and further rounds
    could move them by at most ``floor`` × d, a micrometre; such a capture stopped after 28
    rounds instead of running all 100, 160 -> 40 ms of its export). The
    face shapes kept at their metric size (:mod:`avatarbooth.rig.metric_head`) give a larger
    displacement to damp: all weights at 1 take 37 rounds, a small head (head size 0) 50.

    ``tie`` (k,) vertex rows that take one factor, the smallest among them (the closed lips'
    seam, :mod:`avatarbooth.rig.lip_seam`: damped apart, the upper lip's shapes kept and the
    lower lip's taken away, the lips parted by up to 5 mm and the teeth showed between them;
    moved by one factor, the seam stays as shut as in the undamped and in the mid face).

    Each round tests only the triangles with a damped vertex: every other vertex is where it was
    (x = v − 0·d = v exactly), so every other triangle keeps its first verdict — passed, as a
    failing one has all its vertices damped (f ≤ its raw factor < 1). The same triangles fail
    as when all are tested.
    """
    from avatarbooth.rig.foldfree import vertex_adjacency

    v = np.asarray(verts, np.float64)
    tris, group = check.tris, check.group

    def failing(x, rows=None):
        return check.failing(x, scale, normal_deg=normal_deg, edge_ratio=edge_ratio, rows=rows)

    # margins at least as tight as the check's limits: a triangle that passes them passes those
    settled = (np.cos(np.radians(normal_deg)) >= check.cos_min) and edge_ratio <= check.edge_ratio
    bad = failing(v)
    before = len(bad)
    if not before:
        return Unfolded(np.asarray(verts), 0, 0, 0, 1.0, 0, settled=settled)
    d = np.asarray(displacement() if callable(displacement) else displacement, np.float64)
    n_g = check.n_groups
    avg = vertex_adjacency(group[tris], n_g)
    linked = np.asarray((avg != 0).sum(1)).ravel() > 0     # groups with a neighbour among the tris
    raw = np.ones(n_g)            # the factors of the failing vertices themselves
    f, rounds, x = raw, 0, v
    tri_groups = group[tris]      # (T, 3)
    damped = bad                  # no round yet: what may be past the limits is what failed
    tied = np.unique(group[np.asarray(tie, np.int64)]) if tie is not None and len(tie) else None
    while len(bad) and rounds < max_rounds:
        if rounds and raw[tri_groups[bad]].max() <= floor:
            break             # damped all the way (to the fold-free mesh within floor × d) and still failing
        hit = np.zeros(n_g, bool)
        hit[tri_groups[bad].ravel()] = True
        raw = np.where(hit, raw * step, raw)
        # a ramp over a few rings, so the damping folds nothing itself: f = min(f, A f), A the
        # neighbour average, taken on the damping u = 1 − f (u = max(u, A u), the same as A's rows
        # sum to 1): an undamped ring keeps u = 0 exactly, where A f would give 1 ± a few ulps
        u = 1.0 - raw
        if tied is not None:
            u[tied] = u[tied].max()
        for _ in range(smooth_iters):
            u = np.where(linked, np.maximum(u, avg @ u), u)
            if tied is not None:
                u[tied] = u[tied].max()
        f = 1.0 - u
        x = v - u[group][:, None] * d
        damped = np.flatnonzero((u > 0.0)[tri_groups].any(1))   # the only triangles that moved
        bad = failing(x, damped)
        rounds += 1
    fv = f[group]
    return Unfolded(x.astype(np.asarray(verts).dtype), before, len(bad), int((fv < 1 - 1e-9).sum()),
                    float(fv.min()), rounds, moved=damped, settled=settled)


def identity_displacement(rig, face_weights: np.ndarray, scale: float, offsets: np.ndarray | None = None) -> np.ndarray:
    """(V, 3) m: the face shapes' departure from the mid identity in a baked avatar,
    s · Σ_k (w_k − ½) (F_k − F0) over every face shape but the uniform ``head_size`` (a scale of
    the whole head about its pivot: damped locally it would tear the head), plus the landmark
    ``offsets`` (V, 3) m if any — what :func:`unfold_identity` may damp."""
    w = np.asarray(face_weights, np.float64) - 0.5
    names = list(rig.face_names)
    if "head_size" in names:
        k = names.index("head_size")
        # the head-size shape is no pure scale at the jaw (the lips follow the jaw bone): below
        # HEAD_SIZE_FOLD_FREE it folds the lips, so the part below that may be damped too
        w[k] = min(0.0, w[k] + 0.5 - HEAD_SIZE_FOLD_FREE)
    d = float(scale) * np.tensordot(w, np.asarray(rig.face_deltas, np.float64), 1)
    return d if offsets is None else d + np.asarray(offsets, np.float64)


def exported_geometry_check(doc: dict, binary: bytes, rig, *, template=None) -> dict:
    """{"ok", "detail", "per_mesh", "folded", "problems"}: `mesh_flaws` of every mesh primitive
    of an exported avatar ("folded": the meshes with a flaw; "problems": what could not be checked).

    The primitives of an avatarbooth file hold the rig's parts in the exporter's order
    (`ExportTemplate.groups`), so the template's position of each exported vertex is known;
    the avatar's scale is asset.extras.avatarbooth.scale. A file whose primitives do not match
    the rig (another rig version) is reported as not checkable.
    """
    from . import glb as G
    from .template import ExportTemplate

    tpl = template or ExportTemplate(rig, with_normal_targets=False)
    ref = template_mesh(rig)
    extras = ((doc.get("asset") or {}).get("extras") or {}).get("avatarbooth") or {}
    scale = float(extras.get("scale") or 1.0)
    by_name = {g.name: g for g in tpl.groups}
    mats = [m.get("name") for m in doc.get("materials", [])]
    per_mesh, problems, checked = {}, [], 0
    for mesh in doc.get("meshes", []):
        group = by_name.get(mesh.get("name"))
        proxy_ref = _proxy_reference(rig, extras, mesh.get("name"))
        if proxy_ref is not None:      # hair, eyebrows, eyelashes: against their own template
            prim = mesh["primitives"][0]
            pos = G.read_accessor(doc, binary, prim["attributes"]["POSITION"]).astype(np.float64)
            idx = G.read_accessor(doc, binary, prim["indices"]).astype(np.int64).reshape(-1, 3)
            if len(pos) != len(proxy_ref):
                problems.append(f"mesh {mesh.get('name')}: {len(pos)} vertices do not match its hair asset")
                continue
            rep = mesh_flaws(pos, proxy_ref, idx, scale)
            checked += rep.triangles
            per_mesh[str(mesh.get("name"))] = rep
            continue
        if group is None:
            problems.append(f"mesh {mesh.get('name')!r} is not one of the rig's")
            continue
        prims = {p.material: p for p in group.primitives}
        for prim in mesh.get("primitives", []):
            mat = mats[prim["material"]] if prim.get("material") is not None else None
            tp = prims.get(mat)
            pos = G.read_accessor(doc, binary, prim["attributes"]["POSITION"]).astype(np.float64)
            if tp is None or len(pos) != len(tp.vidx):
                problems.append(f"mesh {mesh.get('name')} material {mat}: {len(pos)} vertices do not match the rig")
                continue
            idx = G.read_accessor(doc, binary, prim["indices"]).astype(np.int64).reshape(-1, 3)
            rep = mesh_flaws(pos, ref[tp.vidx], idx, scale)
            checked += rep.triangles
            per_mesh[f"{mesh.get('name')}/{mat}"] = rep
    bad = {k: r for k, r in per_mesh.items() if not r.ok}
    detail = "; ".join(f"{k}: {r.summary()}" for k, r in bad.items()) or f"{checked} triangles within limits"
    if problems:
        detail = "; ".join(problems) + ("; " + detail if detail else "")
    return {"ok": not bad and not problems, "detail": detail, "per_mesh": per_mesh,
            "folded": sorted(bad), "problems": problems}


def _proxy_reference(rig, extras: dict, mesh_name) -> np.ndarray | None:
    """(n, 3) template positions of a hair/eyebrow/eyelash mesh of an exported file (its proxy on
    the mid identity, from the rig's hair assets), None for any other mesh."""
    from .hair import NODE_NAMES

    kind = {v: k for k, v in NODE_NAMES.items()}.get(mesh_name)
    record = extras.get("hair") or {}
    if kind is None or not record.get("drawn"):
        return None
    from avatarbooth.rig.hair_fit import HairAssetError, load_hair

    name = {"hair": record.get("style"), "eyebrows": record.get("eyebrows"),
            "eyelashes": record.get("eyelashes")}[kind]
    try:
        proxy = load_hair(rig).proxies.get(name)
    except HairAssetError:
        return None
    if proxy is None:
        return None
    w = np.full(len(rig.face_names), 0.5)      # the mid identity, as template_mesh
    ref = np.asarray(proxy.neutral, np.float64) + np.tensordot(w, np.asarray(proxy.face, np.float64), 1)
    if kind == "hair" and record.get("fringe_cut"):   # the fringe's cut points follow the style's vertices
        from avatarbooth.rig.hair_fit import extend_by_cuts

        try:
            ref = extend_by_cuts(ref, record["fringe_cut"])
        except (ValueError, TypeError):
            return None
    return ref
