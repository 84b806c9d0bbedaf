"""Specular highlights of the lighting rig in the eyes (paper §5.1, Fig. 10): the eye ROIs,
the intensity-threshold + dilation mask, and Navier–Stokes inpainting (the paper's [10])."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

@dataclass
class EyeROI:
    """One eye in the texture: ROI (x0, y0, x1, y1) and the eye-opening mask inside it."""

    box: tuple[int, int, int, int]
    opening: np.ndarray        # (h, w) uint8 {0, 1}
    kernel: int                # top-hat structuring element size (px)
    dilate: int                # dilation radius of the highlight mask (px)


def eye_rois(p_ref: np.ndarray, size: int) -> list[EyeROI]:
    """The two eye ROIs of the texture from the eye landmarks of p_ref (§5.1, Fig. 10): the eye
    contour's bounding box grown by half the eye width (context for the inpainting), and the
    eye opening (the contour polygon grown by 2 px) where highlights are searched."""
    import cv2

    rois = []
    for first in (36, 42):
        eye = np.asarray(p_ref, np.float64)[first:first + 6]
        width = float(np.linalg.norm(eye[3] - eye[0]))
        lo = np.floor(eye.min(0) - 0.5 * width).astype(int)
        hi = np.ceil(eye.max(0) + 0.5 * width).astype(int)
        x0, y0 = np.maximum(lo, 0)
        x1, y1 = np.minimum(hi, size)
        opening = np.zeros((y1 - y0, x1 - x0), np.uint8)
        cv2.fillPoly(opening, [np.round((eye - [x0, y0]) * 16).astype(np.int32)], 1, shift=4)
        opening = cv2.dilate(opening, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5)))
        kernel = int(max(5, round(0.2 * width)) | 1)
        dilate = int(max(2, round(0.03 * width)))
        rois.append(EyeROI((int(x0), int(y0), int(x1), int(y1)), opening, kernel, dilate))
    return rois


def specular_highlight_mask(roi_bgr: np.ndarray, eye: EyeROI, min_value: float = 175.0,
                            min_contrast: float = 40.0, above_sclera: float = 20.0,
                            max_blob_fraction: float = 0.05) -> np.ndarray:
    """The specularity mask of one eye ROI (§5.1, Fig. 10): intensity thresholding then
    morphological dilation. Brightness is max(B, G, R); inside the eye opening a pixel is a
    highlight when it is at least ``min_value``, at least ``above_sclera`` brighter than the
    95th percentile of the opening (the sclera's level: a highlight outshines the eye white),
    and at least ``min_contrast`` above the morphological opening of the brightness (a white
    top-hat with a disc of ~1/5 eye width: small bright spots only). Bright blobs larger than
    ``max_blob_fraction`` of the opening are dropped (an over-exposed eye white, not a glint).
    Returns (h, w) uint8 {0, 255}."""
    import cv2

    value = roi_bgr.max(axis=2)
    inside = eye.opening > 0
    if not inside.any():
        return np.zeros(value.shape, np.uint8)
    threshold = max(float(min_value), float(np.percentile(value[inside], 95)) + float(above_sclera))
    se = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (eye.kernel, eye.kernel))
    tophat = cv2.morphologyEx(value, cv2.MORPH_TOPHAT, se)
    mask = ((value >= threshold) & (tophat >= min_contrast) & inside).astype(np.uint8)
    if not mask.any():
        return mask
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    too_big = np.flatnonzero(stats[:, cv2.CC_STAT_AREA] > max_blob_fraction * inside.sum())
    too_big = too_big[too_big > 0]
    if len(too_big):
        mask[np.isin(labels, too_big)] = 0
    mask *= 255
    if mask.any():
        d = 2 * eye.dilate + 1
        mask = cv2.dilate(mask, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (d, d)))
    return mask


def remove_eye_highlights(texture: np.ndarray, rois: list[EyeROI], radius: float = 3.0,
                          **threshold_opts) -> tuple[np.ndarray, np.ndarray]:
    """Inpaint the lighting rig's specular highlights out of both eyes (§5.1, Fig. 10; Navier–
    Stokes inpainting, the paper's [10], ``cv2.INPAINT_NS``), ROI by ROI. Pixels outside the
    highlight mask are left bit-for-bit unchanged.

    texture: (S, S, 3) uint8 BGR, modified in place and returned. Returns (texture, mask (S, S)
    uint8 {0, 255}).
    """
    import cv2

    full_mask = np.zeros(texture.shape[:2], np.uint8)
    for eye in rois:
        x0, y0, x1, y1 = eye.box
        roi = texture[y0:y1, x0:x1]
        mask = specular_highlight_mask(roi, eye, **threshold_opts)
        if not mask.any():
            continue
        filled = cv2.inpaint(np.ascontiguousarray(roi), mask, radius, cv2.INPAINT_NS)
        sel = mask > 0
        roi[sel] = filled[sel]
        full_mask[y0:y1, x0:x1] = mask
    return texture, full_mask
