"""Exporter: the customised avatar as game-engine-ready .glb (glTF 2.0) and .vrm (VRM 1.0).

Paper §4 (the rig), §5.3.1 (height scaling and the head-size compensation), §6.2 (avatars
enrolled in the VR application as they are exported). DESIGN.md "Outputs": per capture
OUT/<capture_id>/avatar.glb, avatar.vrm, avatar.json (sidecar), each written atomically, and
OUT/index.json listing the enrolled avatars.

Modules: :mod:`.export` (:func:`~.export.export_avatar`), :mod:`.index` (OUT/index.json), :mod:`.node`,
:mod:`.commands` (``export``, ``validate``, ``bench-export``).
"""
