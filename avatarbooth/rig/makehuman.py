"""MakeHuman's data inside the anny wheel: the hm08 base mesh, its targets and macro model
(paper §4: the slim male B0 of 2.00 m is a macro mesh solved for its height), and the artist
texture masks, all read from the wheel as a zip.
"""
from __future__ import annotations

import gzip
import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
import numpy as np
from .spec import BODY, DM, FACEUNITS, MPFB

# ----------------------------------------------------------------------------------------
# reading the wheel
# ----------------------------------------------------------------------------------------

class Wheel:
    """Read-only access to the MakeHuman data inside the anny wheel (a zip)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(
                f"{self.path}: anny wheel not found — download it with "
                "`pip download --no-deps anny==0.6.2 -d DIR` and pass --wheel DIR/anny-0.6.2-py3-none-any.whl")
        self.zip = zipfile.ZipFile(self.path)
        self._cache: dict[str, object] = {}

    def read(self, name: str) -> bytes:
        try:
            return self.zip.read(name)
        except KeyError:
            raise KeyError(f"{name} missing from {self.path} (expected anny==0.6.2)") from None

    def json(self, name: str):
        return json.loads(self.read(name))

    def target(self, name: str, n_vertices: int = 19158) -> np.ndarray:
        """Dense (19158, 3) float64 delta of MakeHuman target `name` (path under targets/, no
        suffix), in decimetres."""
        key = "t:" + name
        if key not in self._cache:
            txt = gzip.decompress(self.read(MPFB + "targets/" + name + ".target.gz")).decode()
            self._cache[key] = _dense_target(txt, n_vertices)
        return self._cache[key]  # type: ignore[return-value]

    def faceunit(self, name: str, n_vertices: int = 19158) -> np.ndarray:
        """Dense (19158, 3) float64 delta of a Face Units ARKit target, decimetres."""
        txt = self.read(FACEUNITS + name + ".target").decode()
        return _dense_target(txt, n_vertices)


def _dense_target(txt: str, n: int) -> np.ndarray:
    rows = [ln.split() for ln in txt.splitlines() if ln.strip() and not ln.startswith("#")]
    out = np.zeros((n, 3))
    if rows:
        a = np.array(rows, dtype=float)
        out[a[:, 0].astype(int)] = a[:, 1:4]
    return out


@dataclass
class BaseMesh:
    verts: np.ndarray           # (19158, 3) decimetres
    uvs: np.ndarray             # (21334, 2) obj UVs (v up)
    faces: np.ndarray           # (18486, 4) vertex indices
    face_uvs: np.ndarray        # (18486, 4) uv indices
    groups: dict = field(default_factory=dict)   # vertex group -> index array
    mirror: np.ndarray = None   # (19158,) mirror vertex


def read_base_mesh(wheel: Wheel) -> BaseMesh:
    """Parse hm08 base.obj (quads, per-corner UVs) and the vertex groups / mirror table."""
    v, vt, f = [], [], []
    for line in wheel.read(MPFB + "3dobjs/base.obj").decode().splitlines():
        if line.startswith("v "):
            v.append(line.split()[1:4])
        elif line.startswith("vt "):
            vt.append(line.split()[1:3])
        elif line.startswith("f "):
            f.append([c.split("/")[:2] for c in line.split()[1:]])
    fa = np.array(f, dtype=np.int64) - 1
    groups = {}
    for name, ranges in wheel.json(MPFB + "mesh_metadata/basemesh_vertex_groups.json").items():
        groups[name] = np.concatenate([np.arange(a, b + 1) for a, b in ranges])
    mirror = np.arange(len(v))
    for line in wheel.read(MPFB + "mesh_metadata/hm08.mirror").decode().splitlines():
        parts = line.split()
        if len(parts) >= 2:
            mirror[int(parts[0])] = int(parts[1])
    return BaseMesh(np.array(v, float), np.array(vt, float), fa[:, :, 0], fa[:, :, 1], groups, mirror)


# ----------------------------------------------------------------------------------------
# macro targets (MakeHuman's macro modifier weighting)
# ----------------------------------------------------------------------------------------

def macro_target_weights(gender: float, age: float, muscle: float, weight: float,
                         height: float) -> dict[str, float]:
    """Weights of MakeHuman's macro targets (targets/macrodetails) for macro values in [0, 1].

    MakeHuman 1.x `human.py` / `humanmodifier.MacroModifier`: gender female = 1 − g, male = g;
    age baby/child/young/old piecewise linear with knots 0, 0.1875, 0.5, 1; muscle and weight
    min/average/max with knot 0.5; height min/max (no average target); race 1/3 each;
    proportions at their default (no target). Products over the combinations racegenderage,
    genderagemuscleweight and genderagemuscleweightheight. Returns {target path: weight > 0}.
    """
    g = {"female": 1.0 - gender, "male": gender}
    if age < 0.5:
        young = max(0.0, (age - 0.1875) / 0.3125)
        a = {"baby": max(0.0, 1.0 - age / 0.1875), "child": max(0.0, min(1.0, age / 0.1875) - young),
             "young": young, "old": 0.0}
    else:
        old = max(0.0, age * 2.0 - 1.0)
        a = {"baby": 0.0, "child": 0.0, "young": 1.0 - old, "old": old}

    def three(x, lo, av, hi):
        return {lo: max(0.0, 1.0 - 2.0 * x), av: 1.0 - abs(x - 0.5) * 2.0, hi: max(0.0, 2.0 * x - 1.0)}

    mu = three(muscle, "minmuscle", "averagemuscle", "maxmuscle")
    we = three(weight, "minweight", "averageweight", "maxweight")
    he = {"minheight": max(0.0, 1.0 - 2.0 * height), "maxheight": max(0.0, 2.0 * height - 1.0)}
    out: dict[str, float] = {}
    for race in ("african", "asian", "caucasian"):
        for gn, gw in g.items():
            for an, aw in a.items():
                if gw * aw > 0:
                    out[f"macrodetails/{race}-{gn}-{an}"] = gw * aw / 3.0
    for gn, gw in g.items():
        for an, aw in a.items():
            for mn, mw in mu.items():
                for wn, ww in we.items():
                    x = gw * aw * mw * ww
                    if x <= 0:
                        continue
                    out[f"macrodetails/universal-{gn}-{an}-{mn}-{wn}"] = x
                    for hn, hw in he.items():
                        if hw > 0:
                            out[f"macrodetails/height/{gn}-{an}-{mn}-{wn}-{hn}"] = x * hw
    return out


def macro_mesh(wheel: Wheel, base: BaseMesh, **macro) -> np.ndarray:
    """(19158, 3) decimetres: base mesh plus the weighted macro targets."""
    m = base.verts.copy()
    for name, w in sorted(macro_target_weights(**macro).items()):
        m += w * wheel.target(name)
    return m


def body_height(verts_dm: np.ndarray) -> float:
    """Standing height in metres: vertical extent of the body vertices (0–13379)."""
    b = verts_dm[BODY[0]:BODY[1] + 1, 1]
    return float(b.max() - b.min()) * DM


def _read_gray(wheel: Wheel, name: str) -> np.ndarray:
    import cv2
    img = cv2.imdecode(np.frombuffer(wheel.read(name), np.uint8), cv2.IMREAD_GRAYSCALE)
    return img.astype(np.float32) / 255.0
