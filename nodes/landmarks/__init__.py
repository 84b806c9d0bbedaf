"""68-point facial landmarks for the landmark detector node (paper §5.1).

- :mod:`.backends` — the detectors: dlib (HOG + the 68-point shape predictor) and MediaPipe
  face mesh (BlazeFace + face_landmark.tflite through OpenCV's TFLite importer) mapped to the
  iBUG 68-point layout.
- :mod:`.geometry` — head pose from 3-D landmarks, best camera (Fig. 8), capture QA checks.
- :mod:`.evaluate` — NME on annotated photos (``avatarbooth landmarks-eval``).
- :mod:`.bench` — the 18 MP benchmark (``avatarbooth bench-face``).
"""
