"""glTF 2.0 / VRM 1.0 output of the exporter (paper §4, §5.3.1, §6.2).

- `glb`: GLB container, buffer layout, accessors; a small reader for checks and tests.
- `identity`: bake face/body weights into the bind pose, scale to height with the head kept
  metric (§5.3.1), measurements, the bare-head texture.
- `template`: `ExportTemplate(rig)` — the static parts prepared once per rig, and `build()`.
- `vrm`: the `VRMC_vrm` extension (humanoid, expressions, lookAt, firstPerson, meta).
- `names`: morph target names consumers expect, the CMU → VRM bone map, expression presets.
- `validate`: Khronos glTF Validator (Node.js, tools/js) + our own avatar checks.
- `browser`: three.js + @pixiv/three-vrm in headless Chromium as a real consumer.

The stage function, node and commands live in `avatarbooth.nodes.exporter`.
"""
