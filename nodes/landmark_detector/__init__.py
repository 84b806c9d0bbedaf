"""The landmark_detector process: 68 points in both photos, 3-D landmarks, best camera, QA (paper §5.1).

Stage function :func:`detect_stereo_landmarks` (what ``avatarbooth process`` and the node call):

1. decode both JPEGs and detect the 68 iBUG points in each, in two threads (dlib and OpenCV
   release the GIL) — :mod:`avatarbooth.nodes.landmark_detector.backends`;
2. triangulate q_i from p_1,i and p_2,i with P_1, P_2 of the calibration, with each point's
   reprojection error (§5.1 first paragraph);
3. choose the best camera C_b from the head pose given by the outer eye corners and the nose base:
   the camera whose viewpoint is closest to the face direction (§5.1, Fig. 8);
4. capture QA {check, ok, value, limit, advice}; only no face or a second face of at least half the
   largest's area fails the capture (DESIGN QA);
5. cut the best camera's full-resolution face crop, so no later stage decodes an 18 MP JPEG again;
6. find both pupils in both photos (MediaPipe iris model on the 68-point eye corners) and
   triangulate them — the direct IPD measurement the face fitter reports (FaceLandmarks carries
   them in ``faces["pupils"]``).

Modules: :mod:`.stereo` (the stage, :func:`~.stereo.detect_stereo_landmarks`), :mod:`.backends` (dlib and
MediaPipe detectors, the iris model), :mod:`.geometry` (head pose, best camera, QA), :mod:`.error_model`
(the detectors' measured errors), :mod:`.preview` (the console's preview), :mod:`.node`, :mod:`.commands`
(``landmarks``, ``landmarks-eval``, ``licences``, ``bench-face``), :mod:`.evaluate`, :mod:`.bench`, :mod:`.synthetic`.
"""
