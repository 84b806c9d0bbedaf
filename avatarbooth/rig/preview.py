"""Preview renders of the template rig (`avatarbooth rig preview --out DIR`).

A small z-buffered software rasteriser (orthographic, per-pixel UV and normal interpolation)
so the rig can be checked by eye without a GPU: landmark overlay on the textured face, the
visemes and ARKit units, the face identity extremes, the body shapes, skeleton and helmet, and
the face texture with p_ref and I_mask.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from .raster import rasterize


def render(verts: np.ndarray, tris: np.ndarray, normals: np.ndarray, *, center, scale: float,
           size=(512, 512), view: str = "front", uv=None, textures=None, tri_texture=None,
           tri_colour=None, light=(0.3, 0.4, 1.0)) -> np.ndarray:
    """Orthographic render. verts (V, 3) metres; `center` (3,) maps to the image centre;
    `scale` pixels per metre; view "front" (looking −Z) or "side" (from the subject's right, looking +X).
    Textured when uv (V, 2 glTF) and textures [(H, W, 3) BGR ...] with tri_texture (T,) index
    are given, else tri_colour (T, 3) BGR or grey. Returns (h, w, 3) uint8 BGR."""
    h, w = size
    q = np.asarray(verts, np.float64) - np.asarray(center)
    n = np.asarray(normals, np.float64)
    if view == "side":
        q = q[:, [2, 1, 0]] * np.array([1, 1, -1.0])
        n = n[:, [2, 1, 0]] * np.array([1, 1, -1.0])
    px = np.stack([w / 2 + scale * q[:, 0], h / 2 - scale * q[:, 1]], 1)
    tid, bary = rasterize(px, q[:, 2], tris, (h, w))
    img = np.full((h, w, 3), 245, np.float32)
    m = tid >= 0
    tt = tid[m]
    b = bary[m]
    nn = np.einsum("pk,pkc->pc", b, n[tris[tt]])
    nn /= np.maximum(np.linalg.norm(nn, axis=1, keepdims=True), 1e-9)
    L = np.asarray(light, float)
    L /= np.linalg.norm(L)
    shade = 0.35 + 0.65 * np.clip(np.abs(nn @ L), 0, 1)
    if uv is not None and textures is not None:
        uvp = np.einsum("pk,pkc->pc", b, uv[tris[tt]])
        col = np.zeros((len(tt), 3))
        for k, tex in enumerate(textures):
            sel = tri_texture[tt] == k
            th, tw = tex.shape[:2]
            x = np.clip(np.round(uvp[sel, 0] * tw - 0.5).astype(int), 0, tw - 1)
            y = np.clip(np.round(uvp[sel, 1] * th - 0.5).astype(int), 0, th - 1)
            col[sel] = tex[y, x]
        shade = 0.55 + 0.45 * shade
    elif tri_colour is not None:
        col = tri_colour[tt]
    else:
        col = np.full((len(tt), 3), 200.0)
    img[m] = col * shade[:, None]
    return np.clip(img, 0, 255).astype(np.uint8)


def _project(points, center, scale, size, view="front"):
    q = np.asarray(points, np.float64) - np.asarray(center)
    if view == "side":
        q = q[:, [2, 1, 0]] * np.array([1, 1, -1.0])
    h, w = size
    return np.stack([w / 2 + scale * q[:, 0], h / 2 - scale * q[:, 1]], 1)


def _label(img, text, org=(8, 22), scale=0.55, colour=(20, 20, 20)):
    import cv2
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 3, cv2.LINE_AA)
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, colour, 1, cv2.LINE_AA)
    return img


def _grid(images, cols):
    rows = [images[i:i + cols] for i in range(0, len(images), cols)]
    h, w = images[0].shape[:2]
    out = np.full((h * len(rows), w * cols, 3), 255, np.uint8)
    for r, row in enumerate(rows):
        for c, im in enumerate(row):
            out[r * h:(r + 1) * h, c * w:(c + 1) * w] = im
    return out


class _Scene:
    """Triangles and textures of the rig, by part."""

    def __init__(self, rig, parts=None, helmet=False):
        names = parts or [n for n in rig.parts if helmet or n != "helmet"]
        self.rig = rig
        self.tris = np.concatenate([rig.parts[n].triangles for n in names])
        mats = {"body": 0, "face": 1, "eye": 1, "helmet": 0}
        self.tri_texture = np.concatenate([np.full(len(rig.parts[n].triangles), mats[rig.parts[n].material])
                                           for n in names])
        import cv2
        body = cv2.imdecode(np.frombuffer(rig.body_texture_png(), np.uint8), cv2.IMREAD_COLOR)
        self.textures = [body, rig.reference_texture()]

    def normals(self, verts):
        from .shapes import vertex_normals
        return vertex_normals(np.asarray(verts, np.float64), self.tris)

    def draw(self, verts, **kw):
        return render(verts, self.tris, self.normals(verts), uv=self.rig.uv, textures=self.textures,
                      tri_texture=self.tri_texture, **kw)

    def grey(self, verts, **kw):
        return render(verts, self.tris, self.normals(verts), **kw)


def write_previews(rig, out: Path, only: set | None = None) -> list[Path]:
    """Write the preview PNGs into `out` (all, or the groups in `only`: landmarks, texture,
    below, visemes, arkit, identity, body); returns their paths."""
    want = lambda g: only is None or g in only
    import cv2
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files = []
    nf = len(rig.face_names)
    w_mid = np.full(nf, 0.5)
    face = rig.face_mesh(w_mid)
    lm = rig.face_landmarks(w_mid)
    head_c = lm.mean(0) + np.array([0, 0.01, 0])
    scene = _Scene(rig)

    # 1. landmark overlay on the textured face (w = 0.5)
    if want("landmarks"):
        size = (900, 900)
        sc = 3600.0
        img = scene.draw(face, center=head_c, scale=sc, size=size)
        p = _project(lm, head_c, sc, size)
        for i, (x, y) in enumerate(p):
            col = (0, 140, 255) if i < 17 else (0, 200, 0)
            cv2.circle(img, (int(round(x)), int(round(y))), 4, col, -1, cv2.LINE_AA)
            cv2.putText(img, str(i), (int(x) + 5, int(y) - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (0, 0, 160), 1, cv2.LINE_AA)
        _label(img, "landmarks (w=0.5, I_ref): orange = jaw/outer, green = inner")
        files.append(out / "landmarks_front.png")
        cv2.imwrite(str(files[-1]), img)
        # side view with landmarks
        img = scene.draw(face, center=head_c, scale=sc, size=size, view="side")
        p = _project(lm, head_c, sc, size, view="side")
        for i, (x, y) in enumerate(p):
            cv2.circle(img, (int(round(x)), int(round(y))), 3, (0, 140, 255) if i < 17 else (0, 200, 0), -1)
        _label(img, "landmarks, side view (subject's right)")
        files.append(out / "landmarks_side.png")
        cv2.imwrite(str(files[-1]), img)

    # 2. face texture with p_ref, mask contour and the head UV wireframe
    if want("texture"):
        tex = rig.reference_texture().copy()
        mask = rig.face_mask()
        uvp = rig.uv * rig.face_texture_size - 0.5
        for pn in ("head", "eye_left", "eye_right", "teeth", "tongue"):
            t = rig.parts[pn].triangles
            pts = np.round(uvp[t] * 4).astype(np.int32)
            cv2.polylines(tex, list(pts), True, (170, 170, 170), 1, cv2.LINE_AA, 2)
        cs, _ = cv2.findContours((mask > 0.5).astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(tex, cs, -1, (255, 0, 255), 2)
        for i, (x, y) in enumerate(rig.p_ref):
            cv2.circle(tex, (int(round(x)), int(round(y))), 4, (0, 200, 0), -1, cv2.LINE_AA)
            cv2.putText(tex, str(i), (int(x) + 5, int(y) - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 160), 1)
        _label(tex, "I_ref + p_ref + I_mask>0.5 (magenta) + UV wireframe")
        files.append(out / "face_texture_layout.png")
        cv2.imwrite(str(files[-1]), tex)
        m8 = np.round(mask * 255).astype(np.uint8)
        files.append(out / "face_mask.png")
        cv2.imwrite(str(files[-1]), np.concatenate([cv2.cvtColor(m8, cv2.COLOR_GRAY2BGR), rig.reference_texture()], 1))

    # 2b. the head from below without helmet: the under-chin and jaw sides (the folded part of
    # the frontal layout); top: I_ref, bottom: where the subject's photo goes (I_mask, green)
    if want("below"):
        mask = rig.face_mask()
        V = face - lm[8]
        tint = np.clip(rig.reference_texture() * (1 - 0.5 * mask[..., None])
                       + 0.5 * mask[..., None] * np.array([60.0, 200.0, 60.0]), 0, 255).astype(np.uint8)
        tiles = []
        for tex_face, what in ((scene.textures[1], "I_ref"), (tint, "I_mask")):
            for deg in (0, -45, -75):
                a = np.radians(deg)
                R = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
                im = render(V @ R.T, scene.tris, scene.normals(V @ R.T), uv=rig.uv,
                            textures=[scene.textures[0], tex_face], tri_texture=scene.tri_texture,
                            center=np.zeros(3), scale=2500.0, size=(360, 360))
                tiles.append(_label(im, f"{what}, from below {-deg} deg", scale=0.5))
        files.append(out / "head_below.png")
        cv2.imwrite(str(files[-1]), _grid(tiles, 3))

    # 3. visemes and ARKit units (mouth/face crops)
    if want("visemes"):
        def anim_tiles(names, crop_c, sc_, size_):
            tiles = []
            for n in names:
                k = rig.anim_names.index(n)
                v = face + rig.anim_deltas[k]
                im = scene.draw(v, center=crop_c, scale=sc_, size=size_)
                tiles.append(_label(im, n, scale=0.5))
            return tiles

        mouth_c = lm[48:68].mean(0) + np.array([0, 0.005, 0])
        vis = [n for n in rig.anim_names if n.startswith("viseme_")]
        files.append(out / "visemes.png")
        cv2.imwrite(str(files[-1]), _grid(anim_tiles(vis, mouth_c, 4200.0, (260, 340)), 5))
        # visemes from the side (jaw and lip protrusion)
        tiles = []
        for n in vis:
            v = face + rig.anim_deltas[rig.anim_names.index(n)]
            tiles.append(_label(scene.draw(v, center=mouth_c, scale=3000.0, size=(260, 300), view="side"), n, scale=0.5))
        files.append(out / "visemes_side.png")
        cv2.imwrite(str(files[-1]), _grid(tiles, 5))
        arkit = [n for n in rig.anim_names if not n.startswith("viseme_")]
        files.append(out / "arkit_units.png")
        cv2.imwrite(str(files[-1]), _grid(anim_tiles(arkit, head_c, 1500.0, (260, 220)), 10))
        eye_c = rig.eye_centers(face).mean(0)
        gaze = [n for n in arkit if n.startswith("eye")]
        files.append(out / "eyes.png")
        cv2.imwrite(str(files[-1]), _grid(anim_tiles(gaze, eye_c, 4000.0, (200, 420)), 4))

    # 4. face identity extremes (grey, front + side)
    if want("identity"):
        tiles = []
        for k, n in enumerate(rig.face_names):
            for val in (0.0, 1.0):
                w = w_mid.copy()
                w[k] = val
                v = rig.face_mesh(w)
                a = scene.grey(v, center=head_c, scale=1700.0, size=(300, 260))
                b = scene.grey(v, center=head_c, scale=1700.0, size=(300, 200), view="side")
                tile = np.concatenate([a, b], 1)
                pl = _project(rig.face_landmarks(w), head_c, 1700.0, (300, 260))
                for x, y in pl:
                    cv2.circle(tile, (int(x), int(y)), 2, (0, 160, 0), -1)
                tiles.append(_label(tile, f"{n}={val:.0f}", scale=0.45))
        files.append(out / "face_identity.png")
        cv2.imwrite(str(files[-1]), _grid(tiles, 4))

    # 5. body: T-pose front/side with skeleton, helmet, body shapes
    if want("body"):
        full = _Scene(rig, helmet=True)
        body_c = np.array([0, 1.0, 0])
        tiles = []
        j = rig.joint_positions(face)
        for view in ("front", "side"):
            im = full.draw(face, center=body_c, scale=230.0, size=(500, 520), view=view)
            pj = _project(j, body_c, 230.0, (500, 520), view)
            for a, pa in enumerate(rig.joint_parents):
                if pa >= 0:
                    cv2.line(im, tuple(np.round(pj[a]).astype(int)), tuple(np.round(pj[pa]).astype(int)), (0, 0, 255), 1, cv2.LINE_AA)
                cv2.circle(im, tuple(np.round(pj[a]).astype(int)), 3, (255, 0, 0), -1)
            cv2.line(im, (0, int(500 / 2 + 230.0 * 1.0)), (520, int(500 / 2 + 230.0 * 1.0)), (0, 160, 0), 1)
            cv2.line(im, (0, int(500 / 2 - 230.0 * 1.0)), (520, int(500 / 2 - 230.0 * 1.0)), (0, 160, 0), 1)
            tiles.append(_label(im, f"B0 T-pose {view} (green: y=0, y=2.00 m)", scale=0.45))
        for m, n in enumerate(rig.body_names):
            v = np.zeros(len(rig.body_names))
            v[m] = 1.0
            im = full.grey(rig.body_mesh(w_mid, v), center=body_c, scale=230.0, size=(500, 520))
            tiles.append(_label(im, f"{n}=1", scale=0.5))
        im = full.grey(rig.body_mesh(w_mid, np.zeros(4), height_m=1.5), center=body_c, scale=230.0, size=(500, 520))
        tiles.append(_label(im, "scaled to 1.50 m", scale=0.5))
        im = full.draw(face, center=body_c, scale=230.0, size=(500, 520), view="side")
        files.append(out / "body.png")
        cv2.imwrite(str(files[-1]), _grid(tiles[:8], 4))
        # helmet close-up
        hs = []
        for view in ("front", "side"):
            hs.append(_label(full.draw(face, center=head_c + np.array([0, 0.03, 0]), scale=1700.0, size=(420, 420), view=view), f"helmet {view}", scale=0.5))
        back = face.copy()
        back[:, [0, 2]] *= -1  # rotate 180° about y to see the back
        hs.append(_label(full.draw(back, center=head_c * np.array([-1, 1, -1]) + np.array([0, 0.03, 0]), scale=1700.0, size=(420, 420)), "helmet back", scale=0.5))
        files.append(out / "helmet.png")
        cv2.imwrite(str(files[-1]), _grid(hs, 3))
    return files
