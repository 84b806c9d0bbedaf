"""Procedural textures of the template rig (paper §4.1, §4.4): the reference face I_ref, the
feathered face mask I_mask and the generic astronaut-suit body texture.

All images are numpy uint8 BGR (OpenCV); coordinates are texture pixels (x right, y down).
Deterministic: the noise uses a fixed seed.
"""
from __future__ import annotations

import numpy as np
from .raster import rasterize_attribute

SKIN = (148, 172, 214)      # BGR, a light neutral skin tone
LIP = (118, 118, 190)
LIP_DARK = (70, 60, 120)
BROW = (60, 75, 95)
SCLERA = (232, 236, 240)
IRIS = (60, 85, 110)
PUPIL = (20, 20, 25)
TEETH = (215, 232, 240)
TONGUE = (88, 80, 168)
MOUTH = (55, 45, 110)
COLLAR = (40, 120, 230)
SUIT = (226, 228, 232)      # the suit's fabric (body_suit), before its noise and seams


def _noise(size: int, scale: float, seed: int) -> np.ndarray:
    """Smooth value noise in [-1, 1] (fixed seed)."""
    import cv2
    rng = np.random.default_rng(seed)
    n = max(2, int(size / scale))
    small = rng.standard_normal((n, n)).astype(np.float32)
    big = cv2.resize(small, (size, size), interpolation=cv2.INTER_CUBIC)
    return big / (np.abs(big).max() + 1e-6)


def reference_face(uv_px: np.ndarray, tris: dict, p_ref: np.ndarray, eye_px: dict,
                   eye_r_px: dict, patches: dict, size: int = 1024,
                   collar: np.ndarray | None = None) -> np.ndarray:
    """I_ref (§4.1): a neutral, evenly lit skin-toned face in the face layout, with darker
    brows and lips, eye whites and irises, drawn from the landmark layout p_ref (68, 2).
    Teeth and tongue patches are painted in their reserved rectangles. Returns (size, size, 3)
    uint8 BGR."""
    import cv2
    img = np.zeros((size, size, 3), np.float32)
    img[:] = SKIN
    # subtle skin variation and a warmer cheek tone
    n = _noise(size, 24, 1)[..., None]
    img += n * 5.0
    sh = 8  # fixed-point shift for sub-pixel drawing

    def pts(idx):
        return np.round(p_ref[idx] * (1 << sh)).astype(np.int32)

    for k, cheek in ((0, p_ref[[1, 2, 31, 48]].mean(0)), (1, p_ref[[15, 14, 35, 54]].mean(0))):
        blob = np.zeros((size, size), np.float32)
        r = 0.45 * np.linalg.norm(p_ref[31] - p_ref[2])
        cv2.circle(blob, tuple(np.round(cheek).astype(int)), int(r), 1.0, -1)
        blob = cv2.GaussianBlur(blob, (0, 0), r * 0.6)
        img += blob[..., None] * np.array([-6.0, -8.0, 6.0])
    # brows
    bw = max(3, int(0.11 * np.linalg.norm(p_ref[21] - p_ref[17])))
    brows = np.zeros((size, size), np.float32)
    for seg in (list(range(17, 22)), list(range(22, 27))):
        cv2.polylines(brows, [pts(seg)], False, 1.0, bw, cv2.LINE_AA, sh)
    brows = cv2.GaussianBlur(brows, (0, 0), 1.5)
    img = img * (1 - 0.75 * brows[..., None]) + 0.75 * brows[..., None] * np.array(BROW, np.float32)
    # lips: outer polygon minus the inner (mouth line)
    lips = np.zeros((size, size), np.float32)
    cv2.fillPoly(lips, [pts(list(range(48, 60)))], 1.0, cv2.LINE_AA, sh)
    lips = cv2.GaussianBlur(lips, (0, 0), 1.2)
    img = img * (1 - lips[..., None]) + lips[..., None] * np.array(LIP, np.float32)
    mouth = np.zeros((size, size), np.float32)
    cv2.polylines(mouth, [pts(list(range(60, 68)))], True, 1.0, 2, cv2.LINE_AA, sh)
    img = img * (1 - 0.6 * mouth[..., None]) + 0.6 * mouth[..., None] * np.array(LIP_DARK, np.float32)
    # nostrils
    for i in (32, 34):
        c = p_ref[i] + 0.25 * (p_ref[33] - p_ref[i]) - 0.15 * (p_ref[33] - p_ref[30])
        cv2.ellipse(img, tuple(np.round(c).astype(int)), (max(2, int(0.12 * np.linalg.norm(p_ref[35] - p_ref[31]))), 3),
                    0, 0, 360, (70, 80, 120), -1, cv2.LINE_AA)
    # eyes: sclera inside the eye outline, iris + pupil at the eyeball centre
    for side, idx in (("right", list(range(36, 42))), ("left", list(range(42, 48)))):
        eye = np.zeros((size, size), np.float32)
        poly = p_ref[idx]
        c = poly.mean(0)
        grown = c + 1.04 * (poly - c)  # sclera just reaches under the lids
        cv2.fillPoly(eye, [np.round(grown * (1 << sh)).astype(np.int32)], 1.0, cv2.LINE_AA, sh)
        img = img * (1 - eye[..., None]) + eye[..., None] * np.array(SCLERA, np.float32)
        # the iris sits at the centre of the lid opening (slightly high), not at the projected
        # eyeball centre: MakeHuman's helper eyes sit a little above the opening
        h_open = poly[:, 1].max() - poly[:, 1].min()
        ec = c - np.array([0.0, 0.12 * h_open])
        r_iris = 0.40 * eye_r_px[side] * 0.82
        cv2.circle(img, (int(round(ec[0] * 16)), int(round(ec[1] * 16))), int(r_iris * 16),
                   IRIS, -1, cv2.LINE_AA, 4)
        cv2.circle(img, (int(round(ec[0] * 16)), int(round(ec[1] * 16))), int(r_iris * 0.45 * 16),
                   PUPIL, -1, cv2.LINE_AA, 4)
        lash = np.zeros((size, size), np.float32)
        cv2.polylines(lash, [pts(idx[:4])], False, 1.0, 2, cv2.LINE_AA, sh)
        img = img * (1 - 0.7 * lash[..., None]) + 0.7 * lash[..., None] * np.array(BROW, np.float32) * 0.6
    for name, colour in (("teeth", TEETH), ("tongue", TONGUE)):
        x, y, w, h = patches[name]
        img[y:y + h, x:x + w] = colour
    if collar is not None:  # (size, size) coverage of the suit collar on the lower neck
        c = collar[..., None]
        img = img * (1 - c) + c * (np.array(COLLAR, np.float32) + n * 3.0)
    img = np.clip(img, 0, 255)
    return np.round(img).astype(np.uint8)


def face_mask(head_px: np.ndarray, head_tris: np.ndarray, vmask: np.ndarray, p_ref: np.ndarray,
              size: int = 1024, feather_px: float = 10.0) -> np.ndarray:
    """I_mask (§4.1): the artist face mask (MakeHuman's mpfb_face.jpg, sampled at each head
    vertex's body UV) carried into the face layout, intersected with the covered head region
    and feathered. Returns (size, size) float32 in [0, 1]."""
    import cv2
    from scipy.ndimage import binary_fill_holes
    m, cov = rasterize_attribute(head_px, head_tris, vmask.astype(np.float32), size)
    m = np.clip((m - 0.15) / 0.7, 0, 1) * cov
    # the eye openings and the mouth line are holes of the head part: the eyeballs' and the
    # mouth's texture comes from the photo too
    filled = binary_fill_holes(cov)
    m[filled & ~cov] = 1.0
    cov = filled
    # and the whole landmark region (brows to chin, cheek to cheek) grown by 8 %
    hull = cv2.convexHull(p_ref.astype(np.float32)).reshape(-1, 2)
    c = p_ref.mean(0)
    hull_img = np.zeros((size, size), np.float32)
    cv2.fillPoly(hull_img, [np.round((c + 1.08 * (hull - c)) * 16).astype(np.int32)], 1.0, cv2.LINE_AA, 4)
    m = np.maximum(m, hull_img * cov)
    cov_e = cv2.erode(cov.astype(np.uint8), np.ones((9, 9), np.uint8)).astype(np.float32)
    m = np.minimum(m, cov_e)
    m = cv2.GaussianBlur(m, (0, 0), feather_px)
    return np.clip(m, 0, 1).astype(np.float32)


def free_patch(uv_px: np.ndarray, tris: np.ndarray, size: int, side: int = 160) -> list:
    """A square [x, y, w, h] of the body texture that no body triangle uses (for the helmet)."""
    import cv2
    occ = np.zeros((size, size), np.uint8)
    P = np.round(uv_px[tris] * 4).astype(np.int32)
    cv2.fillPoly(occ, list(P), 255, cv2.LINE_8, 2)
    occ = cv2.dilate(occ, np.ones((7, 7), np.uint8))
    free = (occ == 0).astype(np.uint8)
    free[:4] = free[-4:] = 0
    free[:, :4] = free[:, -4:] = 0
    dist = cv2.distanceTransform(free, cv2.DIST_L2, 5)
    y, x = np.unravel_index(int(np.argmax(dist)), dist.shape)
    half = int(min(side // 2, dist[y, x] / 1.5))
    return [int(x - half), int(y - half), 2 * half, 2 * half]


def body_suit(uv_px: np.ndarray, tris: np.ndarray, attrs: dict, helmet_patch: list,
              size: int = 2048) -> np.ndarray:
    """Generic 2048² body texture (§4.4): a white astronaut suit with grey gloves and boots, an
    orange collar ring, blue arm bands, skin-toned head and a dark mouth cavity, with fabric
    noise and panel seams, drawn in MakeHuman's body UV layout.

    attrs: per body-part vertex scalars interpolated per pixel (so region borders are smooth,
    not triangle-jagged): "y", "ax" (|x|) metres on the w = 0.5 B0, "hand", "foot", "head"
    skin weights, "mouth" cavity flag, and the scalars "neck_y", "shoulder_x".
    Returns (size, size, 3) uint8 BGR."""
    import cv2
    from scipy.ndimage import distance_transform_edt
    from .raster import rasterize
    tid, bary = rasterize(uv_px, np.zeros(len(uv_px)), tris, (size, size))
    cov = tid >= 0
    keys = ["y", "ax", "hand", "foot", "head", "mouth", "headbone"]
    vals = np.stack([np.asarray(attrs[k], np.float32) for k in keys], 1)
    field = np.zeros((size, size, len(keys)), np.float32)
    field[cov] = np.einsum("pk,pkc->pc", bary[cov], vals[tris[tid[cov]]])
    # bleed into the gutters between UV islands (mip-mapping and filtering read there)
    _, (iy, ix) = distance_transform_edt(~cov, return_indices=True)
    field = field[iy, ix]
    y, ax, hand, foot, head, mouth, headbone = (field[..., i] for i in range(len(keys)))
    neck_y, shoulder_x = attrs["neck_y"], attrs["shoulder_x"]
    f = np.zeros((size, size, 3), np.float32)
    f[:] = SUIT
    fabric = _noise(size, 6, 2) * 4 + _noise(size, 40, 3) * 6
    f += fabric[..., None]
    seams = np.zeros((size, size), np.float32)
    for k in range(0, size, 96):
        cv2.line(seams, (k, 0), (k, size - 1), 1.0, 2)
    f -= seams[..., None] * 18

    def paint(sel, colour, noise=1.0):
        f[sel] = np.asarray(colour, np.float32) + noise * fabric[sel][:, None]

    paint((ax > shoulder_x + 0.10) & (ax < shoulder_x + 0.14) & (hand <= 0.5), (150, 70, 30))
    # the collar ring (also painted on the face map's lower neck: one clean line)
    top = attrs["collar_top"]
    paint(hand > 0.5, (190, 192, 196))
    paint(foot > 0.5, (105, 105, 112))
    paint((y > top) & (head > 0.3), SKIN, 0.5)  # neck above the collar, back of the head, ears
    paint((y > neck_y + 0.005) & (y <= top) & (ax < 0.13), COLLAR)
    paint(mouth > 0.5, MOUTH, 0.3)
    x, yy, w, h = helmet_patch
    ramp = np.linspace(0, 1, max(h, 1))[:, None]
    f[yy:yy + h, x:x + w] = np.array([238, 240, 244], np.float32) - 16 * ramp[..., None]
    return np.round(np.clip(f, 0, 255)).astype(np.uint8)


def collar_below_the_head(body_bgr: np.ndarray, uv_px: np.ndarray, tris: np.ndarray, verts_mid: np.ndarray,
                          ring: tuple[float, float], head_low: float, gap_m: float = 0.002,
                          max_ax: float = 0.13) -> np.ndarray:
    """The body texture (S, S, 3) uint8 BGR with the suit's collar moved below the head part.

    The head and the body are two primitives bordered along triangle edges, and at the jaw's
    corners the head's triangles (all skin, on the face map) reach 1–2 cm below the collar that
    :func:`body_suit` draws at ``ring`` = (bottom, top) m: their skin drew tan saw-teeth over the
    white suit and cut the ring, in every render. Here the neck's body texels from the head part's
    lowest vertex ``head_low`` − ``gap_m`` (m, mid identity) up become skin, and the ring, of the
    same height, is drawn just below that line, on the body's triangles alone: the suit's edge
    follows the mesh's height per texel (barycentric), not a triangle border, and the ring runs
    unbroken round the neck.

    uv_px (V, 2) the body part's texture pixels, tris (T, 3) its local triangles, verts_mid
    (V, 3) m the mid identity's body vertices; the neck is where |x| < ``max_ax``, as the rig
    build draws the ring. The changed texels also spill 3 texels into the gutters beside them
    (filtering reads there). Returns a new image."""
    import cv2

    v = np.asarray(verts_mid, np.float64)
    tris = np.asarray(tris)
    lo, hi = ring
    new_hi = head_low - gap_m
    new_lo = new_hi - (hi - lo)
    y, x = v[:, 1], np.abs(v[:, 0])
    near = (y[tris].max(1) > new_lo - 0.01) & (y[tris].min(1) < hi + 0.01) & (x[tris].min(1) < max_ax + 0.02)
    out = np.array(body_bgr, np.uint8, copy=True)
    if not near.any():
        return out
    size = out.shape[0]
    yy, cov = rasterize_attribute(uv_px, tris[near], y.astype(np.float32), size)
    xx, _ = rasterize_attribute(uv_px, tris[near], x.astype(np.float32), size)
    neck = cov & (xx < max_ax)
    skin = np.abs(out.astype(np.float32) - np.asarray(SKIN, np.float32)).max(-1) <= 40
    to_skin = neck & (yy > new_hi) & (yy <= hi + 0.003) & ~skin      # the old suit and ring above the line
    to_ring = neck & (yy > new_lo) & (yy <= new_hi)
    grow = np.ones((7, 7), np.uint8)
    gutter = ~cov
    for sel, colour in ((to_skin, SKIN), (to_ring, COLLAR)):
        spill = sel | (cv2.dilate(sel.astype(np.uint8), grow).astype(bool) & gutter)
        out[spill] = colour
    return out
