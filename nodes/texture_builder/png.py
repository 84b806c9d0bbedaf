"""PNG encoding of the face texture, tagged sRGB (the FaceTexture message's ``png``)."""
from __future__ import annotations

import numpy as np

from .errors import TextureError

def encode_png(image_bgr: np.ndarray, compression: int = 1) -> bytes:
    """PNG bytes of a BGR uint8 image, tagged sRGB (an sRGB chunk after IHDR)."""
    import cv2
    import zlib

    ok, buf = cv2.imencode(".png", image_bgr, [cv2.IMWRITE_PNG_COMPRESSION, int(compression),
                                               cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE])
    if not ok:
        raise TextureError("could not encode the texture as PNG")
    data = buf.tobytes()
    chunk = b"sRGB" + b"\x00"
    srgb = len(b"\x00").to_bytes(4, "big") + chunk + zlib.crc32(chunk).to_bytes(4, "big")
    return data[:33] + srgb + data[33:]
