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
