"""The astronaut helmet (an accessory of the avatar, paper §4): fitted around F0's head, moved by
every shape as the head surface under it moves, textured from a plain patch of the body texture."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .shapes import helmet_mesh, knn_transport


def fit_helmet(f0_m_all: np.ndarray, head_bone_w: np.ndarray, body_idx: np.ndarray, eyes
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The helmet around F0's head (``f0_m_all`` (N, 3) m; ``head_bone_w`` (N,) the Head bone's
    skin weight): centred 2 cm above the eyes. Returns (centre (3,) m, vertices (H, 3) m, triangles)."""
    head_body = body_idx[head_bone_w[body_idx] > 0.6]
    hp = f0_m_all[head_body]
    centre = np.array([0.0, f0_m_all[eyes.helper["left"], 1].mean() + 0.02, hp[:, 2].mean() - 0.005])
    verts, tris = helmet_mesh(hp, centre, float(hp[:, 2].max()))
    return centre, verts, tris


@dataclass
class HelmetTransport:
    """Helmet rows of a delta from nearby head-surface rows: rows (H, k) table rows and
    weights (H, k) of each helmet vertex's k nearest head-surface vertices."""
    helmet: slice
    rows: np.ndarray
    weights: np.ndarray

    def __call__(self, d: np.ndarray) -> np.ndarray:
        """Fill the helmet rows of a delta d (..., V, 3) in place; returns d."""
        d[..., self.helmet, :] = np.einsum("hk,...hkc->...hc", self.weights, d[..., self.rows, :])
        return d


def helmet_transport(table, head_bone_w: np.ndarray, helmet_v: np.ndarray) -> HelmetTransport:
    """The transport to the helmet (``helmet_v`` (H, 3) m) from the head-surface rows of the
    vertex table bound to the Head bone (weight > 0.3 of the hm08 vertex, ``head_bone_w`` (N,)),
    k = 12 nearest on F0."""
    sl = table.sl
    head_surf = np.arange(sl["body"].start, sl["head"].stop)
    head_surf = head_surf[head_bone_w[table.source[head_surf]] > 0.3]
    ti, tw = knn_transport(table.neutral[head_surf], helmet_v, k=12)
    return HelmetTransport(sl["helmet"], head_surf[ti], tw)


def helmet_uvs(uv_px: np.ndarray, table, mid: np.ndarray, centre: np.ndarray) -> list:
    """The helmet's texel positions (in place in ``uv_px`` (V, 2) px): a cylindrical map of the
    w = 0.5 helmet (``mid`` (V, 3) m) about ``centre`` into a plain patch of the body texture that
    no body triangle uses, 6 px inside it so filtering stays in the patch. Returns the patch
    [x, y, w, h] px."""
    from .spec import BODY_TEX
    from .textures import free_patch

    sl = table.sl
    patch = free_patch(uv_px[sl["body"]], table.tris["body"] - table.starts[0], BODY_TEX)
    hv = mid[sl["helmet"]] - centre
    ang = np.arctan2(hv[:, 0], hv[:, 2])
    inset = 6
    uv_px[sl["helmet"]] = np.stack([
        patch[0] + inset + (ang / (2 * np.pi) + 0.5) * (patch[2] - 2 * inset),
        patch[1] + inset + np.clip(1 - (hv[:, 1] + 0.15) / 0.3, 0, 1) * (patch[3] - 2 * inset)], 1)
    return patch


def helmet_on(setting, overrides: dict | None = None) -> bool:
    """Whether one capture's avatar wears the helmet: the node's ``helmet`` launch parameter
    (``setting``: bool, or a string such as "false"/"off"/"0"), unless the capture's overrides
    carry their own ``helmet`` (the operator's ``--no-helmet``/``--hair``). The texture stage and
    the exporter ask the same question (one answer: hair is measured only for a bare head)."""
    overrides = overrides or {}
    if "helmet" in overrides:
        setting = overrides["helmet"]
    if isinstance(setting, str):
        return setting.strip().lower() not in ("0", "false", "no", "off", "")
    return bool(setting)
