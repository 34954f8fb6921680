"""The ideal frame from X and the road normal, and the Euler convention."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from calib.frame import euler_rpy_deg, road_frame


def test_rows_of_R_give_back_R_and_its_euler_angles():
    R = Rotation.from_euler("ZYX", [6.0, 10.0, 4.0], degrees=True).as_matrix()
    np.testing.assert_allclose(road_frame(R[0], R[2]), R, atol=1e-12)
    np.testing.assert_allclose(euler_rpy_deg(R), (4.0, 10.0, 6.0), atol=1e-10)
    # two-way traffic and a downward normal fold onto the convention
    np.testing.assert_allclose(road_frame(-R[0], -R[2]), R, atol=1e-12)


def test_sloped_x_projection_versus_the_papers_construction():
    R = Rotation.from_euler("ZYX", [-15.0, -8.0, 5.0], degrees=True).as_matrix()
    x_meas = R[0] + 0.01 * R[2]  # a direction 0.57° out of the road plane
    np.testing.assert_allclose(road_frame(x_meas, R[2], x_in_plane=True), R, atol=1e-12)
    paper = road_frame(x_meas, R[2], x_in_plane=False)
    np.testing.assert_allclose(paper[0], x_meas / np.linalg.norm(x_meas), atol=1e-12)  # X trusted fully
    assert abs(paper[1] @ R[2]) < 1e-12  # Y lies in the road plane, ⊥ X
    np.testing.assert_allclose(paper[2], np.cross(paper[0], paper[1]), atol=1e-12)
    np.testing.assert_allclose(paper @ paper.T, np.eye(3), atol=1e-12)
    assert abs(euler_rpy_deg(paper)[1] - (-8.0)) > 0.5  # the slope goes into pitch
