"""avatarbooth: one snapshot of a person becomes a rigged, game-ready VR avatar.

Implements Malleson et al., "Rapid One-Shot Acquisition of Dynamic VR Avatars". The shared
library (rig model, camera geometry, recording format) lives here; the processes of the station
live in `avatarbooth.nodes`, their message contracts in `avatarbooth.messages`.
"""
__version__ = "0.1.0"
