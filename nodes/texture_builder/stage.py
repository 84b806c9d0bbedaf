"""The texture stage function (paper §5.1): warp (MLS), composite (Eq. 1), inpaint the eye
highlights (Fig. 10). docs/CONTRACTS.md: ``build_face_texture(crop, crop_points, rig, **opts)``."""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from .errors import TextureError
from .mls import mls_deform_points
from .grid import upsample_grid_box
from .checks import MIN_CROP_PX, check_texture_inputs
from .skin import hair_in_band, robust_skin_tone
from .highlights import remove_eye_highlights
from .plan import TexturePlan, texture_plan
from .warp import check_fold_over, crop_texture_scale, warp_map
from .composite import composite_face_texture
from .tone import fade_to_tone, fill_inner_mouth, low_frequencies, mouth_needs_fill
from .delight import apply_gain, delight_gain

@dataclass
class FaceTextureResult:
    """What :func:`build_face_texture` returns.

    image: (S, S, 3) uint8 BGR, the face texture I_tex (Eq. 1, highlights removed).
    skin_tone: (3,) float BGR, the subject's skin tone sampled from cheeks and forehead.
    timings_ms: warp, composite, inpaint (and their total, ``texture``).
    coverage: fraction of the mask's weight that the crop covered (1.0 = all of the face).
    highlight_pixels: number of texture pixels inpainted in the eyes.
    debug: intermediate images when ``debug=True`` (warped, mask, highlight_mask, ...).
    """

    image: np.ndarray
    skin_tone: np.ndarray
    timings_ms: dict
    coverage: float = 1.0
    highlight_pixels: int = 0
    control_points: np.ndarray | None = None       # (178, 2) in crop pixels
    control_points_ref: np.ndarray | None = None   # (178, 2) in texture pixels
    pyramid_levels: int = 0                        # times the crop was halved before the warp
    mouth_filled: bool = False                     # the inner mouth was painted with lip colour
    delight: dict = field(default_factory=dict)        # the de-lighting: applied, r2, light (delight.py)
    projection: dict | None = None                     # the texture by projection: scale, rms_mm, residual_px, weight_mean (projection.py)
    hair_removed: float = 0.0                      # share of the face mask the photo's hair at its edge took (skin.hair_in_band)
    debug: dict = field(default_factory=dict)


def build_face_texture(crop: np.ndarray, crop_points: np.ndarray, rig, *, kind: str = "affine",
                       grid_step: int = 8, alpha: float = 1.0, exact: bool = False,
                       remove_highlights: bool = True, skin_blend: float = 1.0,
                       highlight_min_value: float = 175.0, highlight_min_contrast: float = 40.0,
                       prefilter: bool = True, mouth_fill: bool = True, delight: bool = True,
                       debug: bool = False, plan: TexturePlan | None = None,
                       projection: dict | None = None) -> FaceTextureResult:
    """The face texture of one capture (§5.1): MLS-warp the crop onto the rig's layout, composite
    by Eq. 1 over I_ref, inpaint the eye highlights.

    crop: (h, w, 3) uint8 BGR face crop of the best camera; crop_points: (68, 2) its landmarks in
    crop pixels; ``delight`` takes the photo's shading out (:mod:`.delight`, when the plan has the
    layout's normals); rig: anything with ``face_texture_size``, ``reference_texture()``,
    ``face_mask()``, ``p_ref``. Options: ``kind`` affine | similarity | rigid; ``grid_step``
    coarse grid spacing in texture px; ``exact`` per-pixel MLS (slow, for tests);
    ``skin_blend`` in [0, 1], how far I_ref's skin outside the mask moves to the subject's tone
    (0 = the paper's Eq. 1); ``prefilter`` halves the crop (``cv2.pyrDown``) while it has ≥ 2
    crop px per texture px, so the bilinear remap does not alias. Raises :class:`TextureError` on
    bad input. ``projection`` ({"camera", "landmarks_3d", "photo_to_crop"[, "weights",
    "landmark_offsets"]}: the best camera, the triangulated landmarks (68, 3), the photo px ->
    crop px map of the crop, the fitted face weights (15,) and frontal landmark offsets (68, 2)
    metres, None for the mid head): the texels the
    camera sees take the photo by projection onto the registered head (:mod:`.projection`), the
    rest keep the MLS warp; None (or ``exact``) is the warp alone.
    """
    import cv2

    if plan is None:
        plan = texture_plan(rig, kind, grid_step, alpha)
    S, step = plan.size, plan.grid_step
    timings = {}
    t0 = time.perf_counter()
    q = check_texture_inputs(crop, crop_points, plan.control_ref)
    levels = 0
    if prefilter:  # an 18 MP crop is 2–3 crop px per texture px: halve it first (anti-aliasing)
        while crop_texture_scale(q, plan.control_ref) >= 2.0 and min(crop.shape[:2]) >= 2 * MIN_CROP_PX:
            crop = cv2.pyrDown(crop)
            q = q / 2.0
            levels += 1
    h, w = crop.shape[:2]

    # --- warp: backward map texture → crop, inside the mask's bounding box only
    grid_map, fmap = warp_map(plan, q)
    check_fold_over(grid_map, plan.mask_grid)   # the landmarks' own warp: crossed landmarks fail here
    projected = None
    if projection is not None and plan.surface is not None and not exact:
        from .projection import projection_grid_map

        to_crop, shrink = projection["photo_to_crop"], 2.0 ** levels
        pg, pw, projected = projection_grid_map(
            plan.surface, np.asarray(projection["landmarks_3d"], np.float64), projection["camera"],
            lambda x: np.asarray(to_crop(x), np.float64) / shrink, q[:68], projection.get("weights"),
            projection.get("landmark_offsets"))
        grid_map = (pw[..., None] * pg + (1.0 - pw[..., None]) * grid_map).astype(np.float32)
        fmap = upsample_grid_box(grid_map, plan.grid_range, plan.box, step)
        projected["weight_mean"] = round(float((pw * plan.mask_grid).sum() / max(float(plan.mask_grid.sum()), 1e-9)), 3)
    inside = ((grid_map[..., 0] >= -0.5) & (grid_map[..., 0] <= w - 0.5)
              & (grid_map[..., 1] >= -0.5) & (grid_map[..., 1] <= h - 0.5))
    x0, y0, x1, y1 = plan.box
    if exact:
        gy, gx = np.mgrid[y0:y1, x0:x1]
        v = np.stack([gx.ravel(), gy.ravel()], 1).astype(np.float64)
        fmap = mls_deform_points(v, plan.control_ref, q, plan.kind, plan.alpha).reshape(y1 - y0, x1 - x0, 2)
        fmap = fmap.astype(np.float32)
        warped = cv2.remap(crop, fmap, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    else:
        m1, m2 = cv2.convertMaps(fmap, None, cv2.CV_16SC2)
        warped = cv2.remap(crop, m1, m2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    t1 = time.perf_counter()

    # --- composite (Eq. 1), restricted to where the crop has data, with the Fig. 16 skin tone
    mask_box = None
    coverage = 1.0
    if not inside.all():
        valid = cv2.GaussianBlur(inside.astype(np.float32), (3, 3), 0)
        valid = np.where(inside, valid, 0.0).astype(np.float32)
        total = float(plan.mask_grid.sum())
        coverage = float((plan.mask_grid * valid).sum() / total) if total > 0 else 1.0
        if coverage < 0.5:
            raise TextureError(f"the face crop covers only {coverage:.0%} of the texture's face region — the crop "
                               "is cut too tight or the landmarks are wrong; check the landmark detector's crop")
        mask_box = plan.mask_box * upsample_grid_box(valid, plan.grid_range, plan.box, step)
    delight_info = {"applied": False, "reason": "off" if not delight else "no layout normals"}
    if delight and plan.normals_low_box is not None:  # the photo's shading out before the tone is measured
        gain_small, delight_info = delight_gain(low_frequencies(warped), plan.normals_low_box, plan.delight_mask)
        if gain_small is not None:
            warped = apply_gain(warped, gain_small)
    samples = warped[plan.skin_rows, plan.skin_cols]
    if mask_box is not None:
        samples = samples[mask_box[plan.skin_rows, plan.skin_cols] > 0.5]
    skin_tone = robust_skin_tone(samples) if len(samples) >= 8 else plan.reference_tone.copy()
    gain = np.clip(skin_tone / np.maximum(plan.reference_tone, 1.0), 0.25, 4.0)
    gain = 1.0 + float(skin_blend) * (gain - 1.0)
    hair_removed = 0.0
    if plan.hairline_box is not None and skin_blend > 0:  # the photo's hair at the face's edge becomes skin
        hair = hair_in_band(warped, plan.hairline_box, skin_tone)
        base = plan.mask_box if mask_box is None else mask_box
        mask_box = (base * (1.0 - hair)).astype(np.float32)
        hair_removed = float((hair * base).sum() / max(float(base.sum()), 1.0))
    if plan.fade_box is not None and skin_blend > 0:  # the face fades into the tone at its edge (Fig. 16)
        warped = fade_to_tone(warped, plan.fade_box * float(skin_blend),
                              plan.reference_low_box * gain.astype(np.float32))
    image = composite_face_texture(warped, plan, gain, mask_box)
    mouth_filled = bool(mouth_fill and plan.inner_mouth is not None and mouth_needs_fill(crop_points))
    if mouth_filled:  # the avatar's neutral mouth is closed: no painted teeth or smile gap
        image = fill_inner_mouth(image, plan.mouth_box, plan.inner_mouth, plan.lips)
    t2 = time.perf_counter()

    # --- specular highlights in the eyes (Fig. 10)
    hl_mask = None
    if remove_highlights:
        before = image.copy() if debug else None
        image, hl_mask = remove_eye_highlights(image, plan.eyes, min_value=highlight_min_value,
                                               min_contrast=highlight_min_contrast)
    t3 = time.perf_counter()

    timings = {"warp": (t1 - t0) * 1e3, "composite": (t2 - t1) * 1e3, "inpaint": (t3 - t2) * 1e3}
    timings["texture"] = timings["warp"] + timings["composite"] + timings["inpaint"]
    result = FaceTextureResult(image=image, skin_tone=skin_tone, timings_ms=timings, coverage=coverage,
                               highlight_pixels=int((hl_mask > 0).sum()) if hl_mask is not None else 0,
                               control_points=q * 2.0 ** levels, control_points_ref=plan.control_ref,
                               pyramid_levels=levels, mouth_filled=mouth_filled, delight=delight_info, projection=projected,
                               hair_removed=hair_removed)
    if debug:
        warped_full = np.zeros((S, S, 3), np.uint8)
        warped_full[y0:y1, x0:x1] = warped
        mask_full = plan.mask.copy()
        if mask_box is not None:
            mask_full[y0:y1, x0:x1] = mask_box
        result.debug = {"warped": warped_full, "map_box": fmap, "grid_map": grid_map, "mask": mask_full,
                        "highlight_mask": hl_mask if hl_mask is not None else np.zeros((S, S), np.uint8),
                        "before_inpaint": before if remove_highlights else image.copy()}
    return result
