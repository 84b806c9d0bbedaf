"""The iris model's pupil does not follow eye corners placed off the lid margin."""
import numpy as np


def test_pupil_stays_on_the_iris_when_the_corners_sit_low(shared_data):
    import cv2

    from avatarbooth.nodes.landmark_detector.backends import get_backend
    from avatarbooth.nodes.landmark_detector.iris import get_iris_model

    detector, iris = get_backend("dlib"), get_iris_model()
    moved = {0: [], 3: []}
    for key in ("001", "002", "003", "004"):
        img = cv2.imread(str(shared_data / "faces_london" / f"{key}_03.jpg"))
        p = max(detector.detect(img), key=lambda f: f.area).points.astype(np.float64)
        for outer, inner, flip in ((p[36], p[39], False), (p[45], p[42], True)):
            ref = iris.iris(img, outer, inner, flip)[0]
            # corners on the lower lid's crease: a third of the eye's width below the margin
            low = np.array([0.0, np.hypot(*(inner - outer)) / 3.0])
            for n in moved:
                moved[n].append(float(np.linalg.norm(iris.iris(img, outer + low, inner + low, flip, recentre=n)[0] - ref)))
    width = float(np.hypot(*(p[39] - p[36])))
    print({n: np.round(v, 2).tolist() for n, v in moved.items()}, "eye width px", round(width, 1))
    assert max(moved[3]) < 0.03 * width  # recentred: on the iris again
    assert np.mean(moved[0]) > 2 * np.mean(moved[3])  # the single crop the corners place drifts


def test_an_iris_near_its_first_crops_centre_takes_one_model_run():
    """MediaPipe's own crop is kept when the iris it finds lies within ``centred_enough`` of its
    centre (one model run per eye); corners on the lower lid's crease put the iris far off it, and
    the crop is re-centred as before. Runs on the project's own astronaut photos (no shared data)."""
    from avatarbooth.nodes.landmark_detector.backends import decode_image
    from avatarbooth.nodes.landmark_detector.bench import station_calibration
    from avatarbooth.nodes.landmark_detector.iris import get_iris_model
    from avatarbooth.nodes.landmark_detector.stereo import detect_stereo_landmarks
    from avatarbooth.nodes.landmark_detector.synthetic import planar_face_photos, scaled_calibration

    cal = scaled_calibration(station_calibration(), 2)
    photos = planar_face_photos(cal)
    r = detect_stereo_landmarks(photos[0], photos[1], cal, pupils=False)
    img, p = decode_image(photos[0]), r.points_2d[0]
    iris = get_iris_model()
    seen = set()
    for outer, inner, flip in ((p[36], p[39], False), (p[45], p[42], True)):
        side = iris.roi_scale * float(np.hypot(*(inner - outer)))
        for low in (0.0, np.hypot(*(inner - outer)) / 3.0):   # as found; on the lower lid's crease
            o, i = outer + [0.0, low], inner + [0.0, low]
            first = iris.iris(img, o, i, flip, recentre=0)[0]
            offset = float(np.hypot(*(first - 0.5 * (o + i)))) / side
            stats: dict = {}
            found = iris.iris(img, o, i, flip, stats=stats)[0]
            if offset < iris.centred_enough:
                assert stats["runs"] == 1 and np.array_equal(found, first), (offset, stats)
                seen.add("kept")
            else:
                assert stats["runs"] >= 2, (offset, stats)
                seen.add("re-centred")
    assert seen == {"kept", "re-centred"}   # both ways taken: the crease corners put the iris off centre
