"""Compositing the warped face over the reference texture (paper §5.1, Eq. 1), with the
Fig. 16 skin-tone recolouring of I_ref."""
from __future__ import annotations

import numpy as np

from .plan import TexturePlan

def composite_face_texture(warped_box: np.ndarray, plan: TexturePlan, gain: np.ndarray,
                           mask_box: np.ndarray | None = None) -> np.ndarray:
    """Eq. 1, I_tex = I_mask · I_warped + (1 − I_mask) · I_ref, where I_ref (its drawn face
    features made skin, the rig's teeth and tongue kept) is first recoloured by the per-channel
    ``gain`` (subject tone / reference tone), a lookup table (the Fig. 16 extension; gain = 1
    gives the paper's Eq. 1 exactly). I_mask is the plan's feathered mask. The warped
    image is only needed inside the mask's bounding box ``plan.box``.

    warped_box: (h, w, 3) uint8, the warped crop inside plan.box; gain: (3,); mask_box: the mask
    inside the box if not plan.mask_box. Returns (S, S, 3) uint8."""
    import cv2

    g = np.asarray(gain, np.float64)
    if np.all(np.abs(g - 1.0) < 1e-3):
        out = plan.reference.copy()
    else:
        lut = np.clip(np.round(np.arange(256.0)[:, None] * g[None, :]), 0, 255).astype(np.uint8).reshape(1, 256, 3)
        if plan.reference_skin is not None:  # I_ref's drawn features made skin, then toned
            out = cv2.LUT(plan.reference_skin, lut)
            cv2.copyTo(plan.reference, plan.not_skin_kept, out)  # teeth, tongue, mouth cavity keep their colour
        else:
            out = cv2.LUT(plan.reference, lut)
            cv2.copyTo(plan.reference, plan.not_skin, out)  # teeth, tongue, eye whites keep their colour
    x0, y0, x1, y1 = plan.box
    m = plan.mask_box if mask_box is None else mask_box
    out[y0:y1, x0:x1] = cv2.blendLinear(warped_box, np.ascontiguousarray(out[y0:y1, x0:x1]), m, 1.0 - m)
    return out
