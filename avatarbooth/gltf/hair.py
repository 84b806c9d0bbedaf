"""Hair, eyebrow and eyelash meshes of an exported avatar (the bare head, without the helmet).

Each proxy (avatarbooth.rig.hair_fit) becomes one mesh node skinned wholly to the Head bone,
with an alpha-tested (MASK), double-sided material whose grey texture is tinted by the colour
measured in the photo (baseColorFactor, linear). The eyebrows and eyelashes carry the 67
animation morphs (brows rise, lashes close with eyeBlink*), so VRM expressions drive them with
the face; the hair carries none. In the .vrm every proxy node is firstPerson thirdPersonOnly.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from . import glb as G

#: node names and material names of the proxies by kind
NODE_NAMES = {"hair": "Hair", "eyebrows": "Eyebrows", "eyelashes": "Eyelashes"}
#: PBR of the proxies: hair a little glossy, brows and lashes matte; the alpha cut-out of the
#: down-scaled strands (MakeHuman draws them with alpha-to-coverage)
ROUGHNESS = {"hair": 0.8, "eyebrows": 0.9, "eyelashes": 0.9}
ALPHA_CUTOFF = {"hair": 0.4, "eyebrows": 0.3, "eyelashes": 0.4}
#: default colours (sRGB 0–255) when the photo gave none: dark brown hair, near-black lashes
DEFAULT_RGB = {"hair": (70, 50, 38), "eyebrows": (60, 45, 35), "eyelashes": (25, 20, 18)}


def srgb_to_linear(c) -> np.ndarray:
    """sRGB components in [0, 1] → linear (IEC 61966-2-1)."""
    c = np.clip(np.asarray(c, np.float64), 0.0, 1.0)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def tint_factor(rgb255, texture_mean_linear: float) -> list[float]:
    """baseColorFactor (linear RGBA) that gives the grey texture (mean linear value
    `texture_mean_linear` under its cut-out) the measured sRGB colour `rgb255` (3,) on average;
    a factor above 1 is scaled down with the hue kept (very light hair then renders a little
    darker than measured, never yellower)."""
    lin = srgb_to_linear(np.asarray(rgb255, np.float64) / 255.0) / max(float(texture_mean_linear), 1e-3)
    lin = lin / max(1.0, float(lin.max()))
    return [round(float(x), 5) for x in lin] + [1.0]


#: a lifted hair texture's contrast is rounded to this step (one PNG per style and step)
LIFT_STEP = 1.0 / 64


def linear_to_srgb(c) -> np.ndarray:
    """Linear components in [0, 1] → sRGB (IEC 61966-2-1)."""
    c = np.clip(np.asarray(c, np.float64), 0.0, 1.0)
    return np.where(c <= 0.0031308, c * 12.92, 1.055 * c ** (1 / 2.4) - 0.055)


@functools.lru_cache(maxsize=16)
def _grey_cutout(png: bytes) -> tuple[np.ndarray, np.ndarray]:
    """A grey cut-out texture's (H, W) linear grey and (H, W) uint8 alpha, decoded once."""
    import cv2

    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None or img.ndim != 3 or img.shape[2] != 4:
        raise ValueError("a hair texture is not an RGBA PNG: rebuild the hair assets (`avatarbooth rig hair`)")
    return srgb_to_linear(img[..., 0].astype(np.float64) / 255.0), img[..., 3].copy()


def bleed_into_transparent(rgb: np.ndarray, alpha: np.ndarray, rims: bool = False) -> np.ndarray:
    """(H, W, C) colours with every fully transparent texel (``alpha`` (H, W) == 0) — with
    ``rims`` every texel not fully opaque (< 255) — given the colour of the nearest cut-out
    texels (alpha-weighted; with ``rims`` the opaque ones), a push-pull over an area pyramid; the
    others keep theirs. MakeHuman's cut-outs are black where transparent, and a renderer's
    bilinear and mipmap filtering mixed that into the strands; its hair also darkens toward black
    over the strands' anti-aliased rims (bob01: grey 114–127 at alpha 128–254 against 182
    inside), which alpha-tested at 0.5 stayed as dark lines along the cards, near black in
    MToon's shade. (The eyebrows' rims are their soft edge: filled, the brows grew heavier and
    the likeness distance rose 0.556 -> 0.564, so they keep theirs.)"""
    import cv2

    w = (alpha == 255).astype(np.float32) if rims else alpha.astype(np.float32) / 255.0
    c = rgb.astype(np.float32) * w[..., None]
    levels = [(c, w)]
    while min(levels[-1][1].shape) > 1:
        c, w = levels[-1]
        size = (max(1, w.shape[1] // 2), max(1, w.shape[0] // 2))
        levels.append((cv2.resize(c, size, interpolation=cv2.INTER_AREA).reshape(size[1], size[0], -1),
                       cv2.resize(w, size, interpolation=cv2.INTER_AREA)))
    c, w = levels[-1]
    fill = c / np.maximum(w, 1e-6)[..., None]
    for c, w in reversed(levels[:-1]):
        up = cv2.resize(fill, (w.shape[1], w.shape[0]), interpolation=cv2.INTER_LINEAR).reshape(c.shape)
        fill = np.where((w > 1e-6)[..., None], c / np.maximum(w, 1e-6)[..., None], up)
    out = rgb.copy()
    hole = alpha < 255 if rims else alpha == 0
    out[hole] = np.clip(fill[hole] + 0.5, 0, 255).astype(rgb.dtype)
    return out


@functools.lru_cache(maxsize=32)
def bled_cutout(png: bytes, rims: bool = False) -> bytes:
    """A cut-out texture (RGBA PNG bytes) with :func:`bleed_into_transparent` applied (alpha and
    every opaque texel unchanged); once per texture, option and process."""
    import cv2

    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None or img.ndim != 3 or img.shape[2] != 4 or not (img[..., 3] == 0).any() or not (img[..., 3] == 255).any():
        return png
    img[..., :3] = bleed_into_transparent(img[..., :3], img[..., 3], rims)
    return cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 3])[1].tobytes()


@functools.lru_cache(maxsize=32)
def lifted_texture(png: bytes, contrast: float) -> tuple[bytes, float]:
    """A grey cut-out texture (PNG bytes, grey in RGB, alpha) lifted toward white in linear
    light, g → 1 − (1 − g)·contrast (0 < contrast ≤ 1: lighter, every strand's difference
    from white scaled alike, nothing clipped) → (PNG bytes, its mean linear grey under the
    cut-out)."""
    import cv2

    lin, alpha = _grey_cutout(png)
    lifted = 1.0 - (1.0 - lin) * contrast
    grey = np.clip(linear_to_srgb(lifted) * 255.0 + 0.5, 0, 255).astype(np.uint8)
    out = cv2.imencode(".png", np.dstack([grey, grey, grey, alpha]), [cv2.IMWRITE_PNG_COMPRESSION, 3])[1]
    on = alpha > 127
    return out.tobytes(), float(lifted[on].mean()) if on.any() else 1.0


def tinted_proxy_texture(png: bytes, rgb255, texture_mean_linear: float) -> tuple[bytes, list[float]]:
    """The texture and baseColorFactor that give a grey cut-out texture the measured sRGB
    colour ``rgb255`` on average. A colour lighter than the texture allows (a factor above 1:
    blonde or white hair on a darker texture) lifts the texture toward white
    (:func:`lifted_texture`) just enough that its mean equals the colour's largest linear
    component, so the factor is at most 1; else the texture is kept as it is. The contrast is
    rounded down to :data:`LIFT_STEP` (cached per texture and step: one encode per process)."""
    target = float(np.max(srgb_to_linear(np.asarray(rgb255, np.float64) / 255.0)))
    mean = float(texture_mean_linear)
    if target <= mean * (1.0 + 1e-6) or mean >= 1.0:
        return png, tint_factor(rgb255, mean)
    contrast = max(LIFT_STEP, np.floor((1.0 - target) / (1.0 - mean) / LIFT_STEP) * LIFT_STEP)
    out, lifted_mean = lifted_texture(png, float(contrast))
    return out, tint_factor(rgb255, lifted_mean)


@dataclass
class ProxyMesh:
    """One fitted proxy ready to write: kind, positions (n, 3) float32, uv (n, 2) float32,
    tris (T, 3), texture PNG bytes, baseColorFactor, anim deltas (67, n, 3) or None."""
    kind: str
    name: str
    positions: np.ndarray
    uv: np.ndarray
    tris: np.ndarray
    png: bytes
    color_factor: list
    anim: np.ndarray | None = None


def proxy_normals(verts: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """(n, 3) float32 area-weighted unit vertex normals of a card mesh."""
    fn = np.cross(verts[tris[:, 1]] - verts[tris[:, 0]], verts[tris[:, 2]] - verts[tris[:, 0]])
    idx = np.asarray(tris).reshape(-1)
    n = np.stack([np.bincount(idx, np.repeat(fn[:, c], 3), minlength=len(verts)) for c in range(3)], 1)
    ln = np.linalg.norm(n, axis=1, keepdims=True)
    n = np.where(ln > 1e-20, n / np.where(ln > 1e-20, ln, 1.0), (0.0, 1.0, 0.0))
    return n.astype(np.float32)


def add_proxy_meshes(proxies: list[ProxyMesh], *, head_joint: int, anim_names: list[str], anim_scale: float,
                     buf, accessors: list, meshes: list, nodes: list, materials: list, textures: list,
                     images: list, samplers: list) -> list[tuple[int, str, list]]:
    """Append the proxies' meshes, materials, textures and images to a glTF document being built.

    Returns [(node index, VRM firstPerson type, morph target names or [])] of the new mesh nodes
    (skin 0, every vertex bound to `head_joint` with weight 1)."""
    out = []
    sampler = len(samplers)
    samplers.append({"magFilter": 9729, "minFilter": 9987, "wrapS": 10497, "wrapT": 10497})
    for p in proxies:
        n = len(p.positions)
        pos = np.ascontiguousarray(p.positions, np.float32)
        images.append({"name": p.name, "mimeType": "image/png", "bufferView": buf.add(p.png)})
        textures.append({"sampler": sampler, "source": len(images) - 1, "name": p.name})
        materials.append({"name": p.kind,
                          "pbrMetallicRoughness": {"baseColorTexture": {"index": len(textures) - 1},
                                                   "baseColorFactor": list(p.color_factor),
                                                   "metallicFactor": 0.0, "roughnessFactor": ROUGHNESS[p.kind]},
                          "alphaMode": "MASK", "alphaCutoff": ALPHA_CUTOFF[p.kind], "doubleSided": True})
        attrs = {}
        accessors.append(G.accessor(buf.add(pos.tobytes(), G.ARRAY_BUFFER), G.FLOAT, n, "VEC3",
                                    vmin=pos.min(0), vmax=pos.max(0)))
        attrs["POSITION"] = len(accessors) - 1
        accessors.append(G.accessor(buf.add(proxy_normals(pos, p.tris).tobytes(), G.ARRAY_BUFFER), G.FLOAT, n, "VEC3"))
        attrs["NORMAL"] = len(accessors) - 1
        accessors.append(G.accessor(buf.add(np.ascontiguousarray(p.uv, np.float32).tobytes(), G.ARRAY_BUFFER),
                                    G.FLOAT, n, "VEC2"))
        attrs["TEXCOORD_0"] = len(accessors) - 1
        joints = np.zeros((n, 4), np.uint8)
        joints[:, 0] = head_joint
        weights = np.zeros((n, 4), np.float32)
        weights[:, 0] = 1.0
        accessors.append(G.accessor(buf.add(joints.tobytes(), G.ARRAY_BUFFER), G.UBYTE, n, "VEC4"))
        attrs["JOINTS_0"] = len(accessors) - 1
        accessors.append(G.accessor(buf.add(weights.tobytes(), G.ARRAY_BUFFER), G.FLOAT, n, "VEC4"))
        attrs["WEIGHTS_0"] = len(accessors) - 1
        itype, dtype = (G.USHORT, np.uint16) if n < 65535 else (G.UINT, np.uint32)
        idx = np.ascontiguousarray(p.tris, dtype).reshape(-1)
        accessors.append(G.accessor(buf.add(idx.tobytes(), G.ELEMENT_ARRAY_BUFFER), itype, len(idx), "SCALAR"))
        prim = {"attributes": attrs, "indices": len(accessors) - 1, "material": len(materials) - 1, "mode": 4}
        mesh = {"name": NODE_NAMES[p.kind], "primitives": [prim]}
        morph_names = []
        if p.anim is not None:
            prim["targets"] = _morph_targets(np.asarray(p.anim, np.float32) * np.float32(anim_scale), buf, accessors)
            morph_names = list(anim_names)
            mesh["extras"] = {"targetNames": morph_names}
        meshes.append(mesh)
        nodes.append({"name": NODE_NAMES[p.kind], "mesh": len(meshes) - 1, "skin": 0})
        out.append((len(nodes) - 1, "thirdPersonOnly", morph_names))
    return out


def _morph_targets(anim: np.ndarray, buf, accessors: list) -> list:
    """POSITION morph targets (67) of a small mesh: the moving ones dense, the others zeros (an
    accessor without a bufferView)."""
    n = anim.shape[1]
    zero = None
    targets = []
    for d in anim:
        if np.abs(d).max() > 1e-9:
            accessors.append(G.accessor(buf.add(np.ascontiguousarray(d).tobytes(), G.ARRAY_BUFFER), G.FLOAT, n, "VEC3",
                                        vmin=d.min(0), vmax=d.max(0)))
            targets.append({"POSITION": len(accessors) - 1})
        else:
            if zero is None:
                accessors.append(G.accessor(None, G.FLOAT, n, "VEC3", vmin=[0, 0, 0], vmax=[0, 0, 0]))
                zero = len(accessors) - 1
            targets.append({"POSITION": zero})
    return targets
