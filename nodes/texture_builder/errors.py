"""The texture stage's error (paper §5.1): bad input, named with what to do."""
from __future__ import annotations

class TextureError(ValueError):
    """The texture cannot be built from this input; the message says why and what to do."""
