"""The floor plane from the background plate (nodes/body_fitter/floor.py)."""
import dataclasses

import numpy as np

from avatarbooth.nodes.body_fitter.floor import fit_floor_plane, height_over_floor
from avatarbooth.nodes.body_fitter.render import default_depth_camera, station_plate, to_depth_mm
from avatarbooth.synth.station import rotation_about


def test_a_tilted_view_of_the_floor_is_recovered():
    cam = default_depth_camera()
    pitch, roll = np.radians(1.5), np.radians(-1.0)
    Rt = rotation_about(np.array([1.0, 0, 0]), pitch) @ rotation_about(np.array([0, 0, 1.0]), roll)
    seen = dataclasses.replace(cam, R=np.asarray(cam.R) @ Rt)   # the station turned about the mark
    plate = to_depth_mm(station_plate(seen, wall_z=-1.6))
    floor = fit_floor_plane(plate, cam)                           # read with the nominal calibration
    assert floor is not None and floor.n_points > 1000
    assert abs(floor.tilt_deg - np.degrees(np.arccos((Rt.T @ [0, 1.0, 0])[1]))) < 0.15
    # a point 1.8 m up the turned station's vertical over the mark is 1.8 m over the fitted floor
    top = Rt.T @ np.array([0.0, 1.8, 0.0])
    assert abs(height_over_floor(top, floor) - 1.8) < 0.005


def test_no_floor_in_view_gives_none():
    cam = default_depth_camera()
    assert fit_floor_plane(np.zeros(cam.image_size[::-1], np.uint16), cam) is None
