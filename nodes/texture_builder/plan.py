"""The per-rig texture plan (§5.1, §4.1): everything of the texture stage that depends only on
the rig's layout (I_ref, I_mask, p_ref) and the options, built once and cached per rig."""
from __future__ import annotations

import time
import weakref
from dataclasses import dataclass

import numpy as np

from .errors import TextureError
from .control_points import augmented_control_points
from .mls import MLSOperator
from .grid import coarse_grid_positions, grid_range_for_box
from .checks import check_control_points
from .skin import hairline_band, robust_skin_tone, skin_likeness, skin_sample_mask
from .highlights import EyeROI, eye_rois
from .tone import FADE_FRACTION, edge_ramp, low_frequencies, low_resolution, mouth_region
from .delight import layout_normals, skin_fit_mask

@dataclass
class TexturePlan:
    """Everything of the texture stage that depends only on the rig (and the options), built
    once at node setup: p_ref's 178 control points, the coarse grid and its MLS operator, the
    mask and the composite's constant terms, the skin-sampling pixels, the eye ROIs."""

    size: int
    kind: str
    grid_step: int
    alpha: float
    p_ref: np.ndarray              # (68, 2)
    control_ref: np.ndarray        # (178, 2)
    grid: np.ndarray               # (ny, nx, 2): the coarse grid points that cover ``box``
    grid_range: tuple[int, int, int, int]  # their index range (kx0, ky0, kx1, ky1) in the full grid
    operator: MLSOperator
    reference: np.ndarray          # (S, S, 3) uint8 I_ref
    mask: np.ndarray               # (S, S) float32 I_mask
    mask_grid: np.ndarray          # (ny, nx) float32: I_mask at the grid points
    box: tuple[int, int, int, int]  # (x0, y0, x1, y1): bounding box of I_mask > 0, the only part warped
    mask_box: np.ndarray           # (h, w) float32 I_mask inside the box
    not_skin: np.ndarray           # (S, S) uint8 1 where I_ref is not skin (skin-likeness < 0.5): not recoloured
    skin_rows: np.ndarray          # box-relative rows / cols of the pixels where the skin tone is sampled
    skin_cols: np.ndarray
    reference_tone: np.ndarray     # (3,) BGR skin tone of I_ref at those pixels
    eyes: list[EyeROI]
    reference_skin: np.ndarray | None = None  # (S, S, 3) I_ref with its drawn face features (brows, lips) made skin
    keep: np.ndarray | None = None            # (S, S) uint8 1 on the rig's teeth and tongue: never recoloured
    made_skin: np.ndarray | None = None       # (S, S) bool I_ref's drawn features that reference_skin makes skin
    not_skin_kept: np.ndarray | None = None   # (S, S) uint8 1 where I_ref stays not skin (teeth, tongue, cavity)
    fade_box: np.ndarray | None = None        # (h/8, w/8) float32 in the box: how far the face's colour moves to the tone
    hairline_box: np.ndarray | None = None    # (h, w) float32 in the box: the upper face's edge band where hair may lie (skin.hairline_band)
    reference_low_box: np.ndarray | None = None  # (h/8, w/8, 3) float32 low frequencies of reference_skin in the box
    mouth_box: tuple[int, int, int, int] | None = None  # (x0, y0, x1, y1) round the layout's lips
    inner_mouth: np.ndarray | None = None   # (h, w) float32 weight of the inner mouth (60–67) in mouth_box
    lips: np.ndarray | None = None          # (h, w) bool the lips in mouth_box
    normals_low_box: np.ndarray | None = None  # (h/8, w/8, 3) float32 layout normals in the box (delight.py), NaN off the head
    delight_mask: np.ndarray | None = None     # (h/8, w/8) bool skin where the photo's light is fitted
    surface: object | None = None              # projection.LayoutSurface at the grid points (None: no layout camera)
    build_ms: float = 0.0


def _rig_inputs(rig) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
    size = int(rig.face_texture_size)
    ref = np.asarray(rig.reference_texture())
    mask = np.asarray(rig.face_mask(), np.float32)
    p_ref = np.asarray(rig.p_ref, np.float64)
    if ref.shape != (size, size, 3) or ref.dtype != np.uint8:
        raise TextureError(f"rig reference texture must be ({size}, {size}, 3) uint8, got {ref.shape} {ref.dtype}"
                           " — rebuild the rig (avatarbooth rig build)")
    if mask.shape != (size, size) or not np.all(np.isfinite(mask)) or mask.min() < -1e-3 or mask.max() > 1 + 1e-3:
        raise TextureError(f"rig face mask must be ({size}, {size}) float in [0, 1], got {mask.shape}"
                           " — rebuild the rig (avatarbooth rig build)")
    if p_ref.shape != (68, 2) or not np.all(np.isfinite(p_ref)) or p_ref.min() < 0 or p_ref.max() > size - 1:
        rng = f"x {p_ref[:, 0].min():.0f}…{p_ref[:, 0].max():.0f}, y {p_ref[:, 1].min():.0f}…{p_ref[:, 1].max():.0f}" \
            if p_ref.ndim == 2 and p_ref.shape[-1] == 2 else f"shape {p_ref.shape}"
        raise TextureError(f"rig p_ref must be (68, 2) finite face-texture pixels inside 0…{size - 1}, got {rng}"
                           " — rebuild the rig (avatarbooth rig build)")
    return size, ref, np.clip(mask, 0.0, 1.0), p_ref


def eye_opening_mask(p_ref: np.ndarray, size: int, grow: float = 1.25, feather_px: float = 2.0) -> np.ndarray:
    """The eye openings of the layout (the eye contours of p_ref grown by ``grow`` about their
    centres, feathered), added to I_mask: the eyeballs take their texture from the eye area of
    the face map (§4.1) and the highlights are removed there (Fig. 10), so the subject's eyes must
    be composited even where the head mesh has holes for them. Returns (size, size) float32."""
    import cv2

    m = np.zeros((size, size), np.float32)
    for first in (36, 42):
        eye = np.asarray(p_ref, np.float64)[first:first + 6]
        c = eye.mean(0)
        poly = c + grow * (eye - c)
        cv2.fillPoly(m, [np.round(poly * 16).astype(np.int32)], 1.0, cv2.LINE_AA, shift=4)
    return cv2.GaussianBlur(m, (0, 0), feather_px) if feather_px > 0 else m


def face_region_mask(p_ref: np.ndarray, size: int, margin: float = 0.0, feather_px: float = 5.0,
                     upper_jaw_pull: tuple = (0.025, 0.02, 0.01)) -> np.ndarray:
    """Where the photo shows face (a guard beyond the paper): the convex hull of the jaw contour
    0–16 and the band straight above its ends (forehead and scalp), plus a band along each brow,
    grown (or, negative, shrunk) by ``margin`` of the texture width and feathered. Beyond the jaw contour the
    photo shows hair, ears or background, which the artist mask may still let in at the temples;
    there the skin-toned I_ref is used instead. Returns (size, size) float32 in [0, 1]."""
    import cv2

    p = np.asarray(p_ref, np.float64)
    m = np.zeros((size, size), np.uint8)
    # the jaw's upper points sit on the silhouette, where the photo turns to hair, ears or
    # background: pull them in (in proportion to the jaw width) so that edge is not taken
    jaw = p[0:17].copy()
    width = float(np.linalg.norm(p[16] - p[0]))
    centre_x = (p[0, 0] + p[16, 0]) / 2
    for k, pull in enumerate(upper_jaw_pull):
        for i in (k, 16 - k):
            jaw[i, 0] += np.sign(centre_x - jaw[i, 0]) * pull * width
    cap = np.array([[jaw[16, 0], -size], [jaw[0, 0], -size]])  # straight up from the jaw's ends
    hull = cv2.convexHull(np.round(np.concatenate([jaw, cap]) * 16).astype(np.int32))
    cv2.fillPoly(m, [hull], 1, cv2.LINE_8, shift=4)
    # the brows may reach beyond the jaw's ends in the layout: keep them (a band along each brow)
    thick = max(3, int(round(0.35 * np.linalg.norm(p[19] - p[37]))))
    for first in (17, 22):
        cv2.polylines(m, [np.round(p[first:first + 5] * 16).astype(np.int32)], False, 1, thick, cv2.LINE_8, shift=4)
    r = int(round(abs(margin) * size))
    if r:
        se = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
        m = cv2.dilate(m, se) if margin > 0 else cv2.erode(m, se)
    return cv2.GaussianBlur(m.astype(np.float32), (0, 0), feather_px)


def non_skin_parts_mask(rig, size: int, parts=("teeth", "tongue"), grow_px: int = 4) -> np.ndarray:
    """Where the rig's teeth and tongue take their texture (their UV triangles, grown): never
    recoloured toward the skin tone. Zero when the rig has no such parts. Returns (size, size)
    float32 in {0, 1}."""
    import cv2

    m = np.zeros((size, size), np.uint8)
    rig_parts = getattr(rig, "parts", None) or {}
    uv = getattr(rig, "uv", None)
    for name in parts:
        part = rig_parts.get(name)
        if part is None or uv is None or getattr(part, "material", "face") != "face":
            continue
        px = np.asarray(uv, np.float64)[np.asarray(part.triangles)] * size - 0.5   # (T, 3, 2)
        cv2.fillPoly(m, list(np.round(px * 16).astype(np.int32)), 1, cv2.LINE_8, shift=4)
    if grow_px and m.any():
        m = cv2.dilate(m, np.ones((2 * grow_px + 1,) * 2, np.uint8))
    return m.astype(np.float32)


def build_texture_plan(rig, kind: str = "affine", grid_step: int = 8, alpha: float = 1.0,
                       contour_guard: bool = True, fade: float = FADE_FRACTION, delight: bool = True) -> TexturePlan:
    """Precompute the rig-dependent part of the texture stage (see :class:`TexturePlan`);
    ``fade``: the band (fraction of the texture side) inside the mask over which the face's
    colour fades into the skin tone (0: none); ``delight``: prepare the photo's de-lighting
    (:mod:`.delight`; needs the rig's layout camera)."""
    import cv2

    t0 = time.perf_counter()
    size, ref, mask, p_ref = _rig_inputs(rig)
    mask = np.maximum(mask, eye_opening_mask(p_ref, size))
    if contour_guard:
        mask = mask * face_region_mask(p_ref, size)
    control_ref = augmented_control_points(p_ref)
    check_control_points(control_ref, "the rig's p_ref")
    ys, xs = np.nonzero(mask > 1e-3)
    if len(ys) == 0:
        raise TextureError("the rig's face mask is empty — rebuild the rig (avatarbooth rig build)")
    box = (int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1)
    krange = grid_range_for_box(box, size, grid_step)
    kx0, ky0, kx1, ky1 = krange
    grid = coarse_grid_positions(size, grid_step)[ky0:ky1, kx0:kx1]  # only what the mask's box needs
    operator = MLSOperator.build(grid.reshape(-1, 2), control_ref, kind, alpha)
    mask_grid = cv2.remap(mask, grid[..., 0].astype(np.float32), grid[..., 1].astype(np.float32),
                          cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    skin = skin_sample_mask(p_ref, size) & (mask > 0.9)
    if skin.sum() < 100:
        skin = skin_sample_mask(p_ref, size)
    rows, cols = np.nonzero(skin)
    rows, cols = rows[::3], cols[::3]  # every third pixel is plenty for a median
    reference_tone = robust_skin_tone(ref[rows, cols])
    parts = non_skin_parts_mask(rig, size)
    likeness = (skin_likeness(ref, reference_tone) * (1.0 - parts)).astype(np.float32)
    # I_ref's own drawn features (the template's brows, lips) must not show where the subject's
    # face fades into it: they become skin of the reference tone (the rig's teeth and tongue stay)
    # (in the face's own part of the layout only: the mouth cavity's islands below keep theirs)
    features = (likeness < 0.5) & (parts < 0.5) & (face_region_mask(p_ref, size, margin=0.02) > 0.5)
    reference_skin = ref.copy()
    reference_skin[features] = np.clip(np.round(reference_tone), 0, 255).astype(np.uint8)
    x0, y0, x1, y1 = box
    # the face's colour fades into the skin tone over a band inside the mask (Fig. 16)
    ramp = edge_ramp(mask, fade * size) if fade > 0 else None
    mouth = mouth_region(p_ref, size)
    plan = TexturePlan(
        size=size, kind=kind, grid_step=grid_step, alpha=alpha, p_ref=p_ref, control_ref=control_ref,
        grid=grid, grid_range=krange, operator=operator, reference=ref, mask=mask, mask_grid=mask_grid, box=box,
        mask_box=np.ascontiguousarray(mask[y0:y1, x0:x1]), not_skin=(likeness < 0.5).astype(np.uint8),
        skin_rows=rows - y0, skin_cols=cols - x0, reference_tone=reference_tone, eyes=eye_rois(p_ref, size),
        mouth_box=mouth[0], inner_mouth=mouth[1], lips=mouth[2], reference_skin=reference_skin,
        keep=(parts > 0.5).astype(np.uint8), made_skin=features,
        not_skin_kept=((likeness < 0.5) & ~features).astype(np.uint8),
        fade_box=None if ramp is None else low_resolution(ramp[y0:y1, x0:x1]),
        reference_low_box=low_frequencies(np.ascontiguousarray(reference_skin[y0:y1, x0:x1])),
        hairline_box=np.ascontiguousarray(hairline_band(mask, p_ref, size)[y0:y1, x0:x1]))
    # the head behind each grid point, for the texture by projection (projection.py)
    from .projection import layout_surface

    plan.surface = layout_surface(rig, grid)
    if delight:
        plan.normals_low_box = layout_normals(rig, box)
        if plan.normals_low_box is not None:
            plan.delight_mask = skin_fit_mask(p_ref, low_resolution(plan.mask_box), box)
    plan.build_ms = (time.perf_counter() - t0) * 1e3
    return plan


_PLANS: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def texture_plan(rig, kind: str = "affine", grid_step: int = 8, alpha: float = 1.0) -> TexturePlan:
    """:func:`build_texture_plan`, cached per rig object and options."""
    key = (kind, int(grid_step), float(alpha))
    try:
        per_rig = _PLANS.setdefault(rig, {})
    except TypeError:  # rig not weak-referenceable: no caching
        return build_texture_plan(rig, kind, grid_step, alpha)
    if key not in per_rig:
        per_rig[key] = build_texture_plan(rig, kind, grid_step, alpha)
    return per_rig[key]
