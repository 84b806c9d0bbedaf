"""The texture layout the face is warped into (§4.1): the template rig's p_ref, I_ref and I_mask."""
from __future__ import annotations

from .errors import TextureError


def load_texture_rig():
    """The template rig (``avatarbooth.rig.load_rig()``), whose face layout the texture uses;
    TextureError naming the problem when assets/rig does not load."""
    from avatarbooth.rig import RigError, load_rig

    try:
        return load_rig()
    except RigError as exc:
        raise TextureError(str(exc)) from exc
