"""The ideal (road) frame from the travel direction and the road plane, and its Euler angles.

Paper: Y is the intersection of the plane perpendicular to X with the road plane, Z = X × Y. With
`x_in_plane` (default) X is first projected onto the road plane: the road's forward direction lies in its
surface, so any out-of-plane part of the measured X is error (vehicle heights, suspension, sampling), and
pitch then comes from the plane fit (thousands of points) rather than from vehicle trajectories. When X
lies in the plane both constructions are the same.
"""

from __future__ import annotations

import math

import numpy as np


def cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a × b of two (3,) vectors: the same products as np.cross, without its broadcasting machinery (a
    twentieth of its time; the calibrator takes several a frame)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def road_frame(x_sensor: np.ndarray, normal_sensor: np.ndarray, x_in_plane: bool = True) -> np.ndarray:
    """(3, 3) float64 R_road_sensor whose rows are X, Y, Z in sensor coordinates.

    x_sensor : (3,) travel direction; normal_sensor : (3,) road plane normal (up), both sensor frame.
    X is signed to a positive sensor-x component, Z to a positive sensor-z component (DESIGN.md).
    """
    n = normal_sensor / np.linalg.norm(normal_sensor)
    n = n if n[2] >= 0 else -n
    x = np.asarray(x_sensor, dtype=np.float64)
    if x_in_plane:
        x = x - (x @ n) * n
    x = x / np.linalg.norm(x)
    x = x if x[0] >= 0 else -x
    y = cross3(n, x)  # ⊥ X and in the road plane: the paper's intersection line
    y /= np.linalg.norm(y)
    z = cross3(x, y)
    return np.vstack([x, y, z])


def euler_rpy_deg(R: np.ndarray) -> tuple[float, float, float]:
    """(roll, pitch, yaw) in degrees of R = Rz(yaw) Ry(pitch) Rx(roll), R orthonormal (3, 3), |pitch| < 90°.
    Closed form (scipy's Rotation, same angles, cost a tenth of the calibrator's frame in the default
    scenario): R[2] = (-sin p, cos p sin r, cos p cos r), R[:, 0] = cos p (cos y, sin y, ·)."""
    roll = math.atan2(R[2, 1], R[2, 2])
    pitch = math.atan2(-R[2, 0], math.hypot(R[2, 1], R[2, 2]))
    yaw = math.atan2(R[1, 0], R[0, 0])
    return math.degrees(roll), math.degrees(pitch), math.degrees(yaw)
