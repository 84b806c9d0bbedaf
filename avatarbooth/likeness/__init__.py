"""Likeness of the exported avatars (paper §1: an avatar "recognizable as the subject").

Each avatar is rendered as a consumer shows it (three.js + three-vrm in headless Chromium, the
viewer's lighting, the c1 camera's pose and field of view: :mod:`.render`) and compared with the
subject's own photo and with the capture's c1 photo (:mod:`.metrics`): dlib's 128-D face
descriptor distance, verification and rank, 68-landmark shape error, and the colour seam across
the face mask's boundary. ``avatarbooth eval likeness DIR`` (:mod:`.commands`).
"""
