"""The avatar's face thumbnail: a square crop of the face texture around the face.

The rig's face texture is a frontal projection of the head (paper §4.1: I_ref and p_ref are laid
out as a virtual frontal camera sees the w = 0.5 face), so the region around the 68 reference
landmarks p_ref *is* a frontal picture of the avatar's face, as the avatar will show it (the
texture the exporter embeds, bare-head skin tone included). VRM 1.0 shows it as
meta.thumbnailImage; the exporter also writes it beside the avatar (face.jpg) for people to
compare with the photo.
"""
from __future__ import annotations

import numpy as np

THUMBNAIL_PX = 256


def face_crop_box(p_ref: np.ndarray, size: int, *, margin: float = 1.5,
                  lift: float = 0.07) -> tuple[int, int, int]:
    """(x0, y0, side) of a square around the landmarks p_ref (68, 2) px, inside a size² texture.

    side = margin × the landmarks' larger extent; the centre is lifted by `lift` × side so the
    forehead (above the brow landmarks) is in the picture.
    """
    p = np.asarray(p_ref, np.float64)
    lo, hi = p.min(0), p.max(0)
    side = float(margin * (hi - lo).max())
    side = min(side, float(size))
    cx, cy = (lo + hi) / 2
    cy -= lift * side
    x0 = int(round(np.clip(cx - side / 2, 0, size - side)))
    y0 = int(round(np.clip(cy - side / 2, 0, size - side)))
    return x0, y0, int(round(side))


def face_thumbnail(face_texture: np.ndarray, p_ref: np.ndarray, px: int = THUMBNAIL_PX,
                   jpeg_quality: int = 88) -> bytes:
    """JPEG bytes of the px × px face crop of `face_texture` (S, S, 3) uint8 BGR."""
    import cv2

    tex = np.asarray(face_texture)
    x0, y0, side = face_crop_box(p_ref, tex.shape[0])
    crop = tex[y0:y0 + side, x0:x0 + side]
    small = cv2.resize(crop, (px, px), interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".jpg", small, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
    if not ok:
        raise ValueError("could not encode the face thumbnail")
    return buf.tobytes()
