"""Synthetic captures with ground truth: the station of paper §3 rendered around subjects made
from the template rig, in the recording format of DESIGN.md.

Modules: :mod:`.station` (the jittered station), :mod:`.subject` (rig-made subjects), :mod:`.faces`
(real face photos on the head), :mod:`.hair` (the subject's hair), :mod:`.gaze` (the eyes' turn
and eye model), :mod:`.textures`, :mod:`.dslr` and :mod:`.depth` (the renders),
:mod:`.depth_noise` (a Kinect-class sensor), :mod:`.options`, :mod:`.capture` (one capture folder
with truth.json), :mod:`.commands` (``avatarbooth synth --out DIR --count N --seed S [--faces DIR]
[--hair auto|none|STYLE]``).
"""
