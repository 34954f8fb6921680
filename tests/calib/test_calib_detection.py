"""Clustering of foreground points and the tracked point of a cluster."""

from __future__ import annotations

import numpy as np

from calib.detection import cluster_points, describe_clusters

UP = np.array([0.0, 0.0, 1.0])
D_ROAD = 6.0  # road plane z = -6: n·p + d = 0 with n = up, d = 6


def _box_surface(rng, x0, y_near, n=400, length=4.5, width=1.8, height=1.5, side=True, roof=True, front=True):
    """Points on the visible faces of a box standing on z = -6 (near side at y = y_near)."""
    parts = []
    if side:
        parts.append(np.column_stack([rng.uniform(x0, x0 + length, n), np.full(n, y_near),
                                      rng.uniform(-6.0, -6.0 + height, n)]))
    if roof:
        parts.append(np.column_stack([rng.uniform(x0, x0 + length, n), rng.uniform(y_near, y_near + width, n),
                                      np.full(n, -6.0 + height)]))
    if front:
        parts.append(np.column_stack([np.full(n, x0), rng.uniform(y_near, y_near + width, n),
                                      rng.uniform(-6.0, -6.0 + height, n)]))
    return np.vstack(parts).astype(np.float32)


def test_two_vehicles_in_adjacent_lanes_are_two_clusters():
    rng = np.random.default_rng(0)
    a = _box_surface(rng, 10.0, 6.6)
    b = _box_surface(rng, 11.0, 6.6 + 1.8 + 1.6)  # 1.6 m gap across
    labels = cluster_points(np.vstack([a, b]), 0.6)
    assert np.unique(labels[: len(a)]).size == 1 and np.unique(labels[len(a):]).size == 1
    assert labels[0] != labels[-1]


def test_road_aligned_voxels_join_sparse_samples_along_the_road():
    # a far near side sampled every 2 m along the road: one vehicle, not five
    pts = np.column_stack([np.arange(5) * 2.0 + 40.0, np.full(5, 6.6), np.full(5, -5.0)]).astype(np.float32)
    assert np.unique(cluster_points(pts, 0.6)).size == 5
    axes = np.eye(3)  # travel along sensor x
    assert np.unique(cluster_points(pts, 0.6, axes, 2.5)).size == 1


def test_near_side_point_is_exact_whatever_faces_are_seen():
    rng = np.random.default_rng(1)
    u = np.array([1.0, 0.0, 0.0])
    for kw in ({}, {"side": False}, {"front": False, "roof": False}):
        pts = _box_surface(rng, 20.0, 6.6, **kw)
        labels = np.zeros(len(pts), np.int64)
        det = describe_clusters(pts, np.zeros(len(pts), np.float32), labels, UP, D_ROAD, u, 5, 30.0, 0.4)
        assert det.count == 1
        # the roof's near edge and the front face's near corner share the near side's lateral coordinate
        assert abs(det.near_side[0, 1] - 6.6) < 0.02
        assert abs(det.near_side[0, 2] - (-6.0)) < 1e-9  # on the road plane
        assert abs(det.near_side[0, 0] - pts[:, 0].mean()) < 1e-4


def test_small_low_and_huge_clusters_are_not_vehicles():
    rng = np.random.default_rng(2)
    car = _box_surface(rng, 20.0, 6.6)
    few = car[:3] + np.float32([0, 20, 0])
    flat = np.column_stack([rng.uniform(0, 3, 50), rng.uniform(12, 13, 50), np.full(50, -5.9)]).astype(np.float32)
    huge = np.column_stack([rng.uniform(-40, 40, 500), np.full(500, -3.0), rng.uniform(-6, -3, 500)]).astype(np.float32)
    pts = np.vstack([car, few, flat, huge])
    labels = np.repeat([0, 1, 2, 3], [len(car), len(few), len(flat), len(huge)]).astype(np.int64)
    det = describe_clusters(pts, np.zeros(len(pts), np.float32), labels, UP, D_ROAD, None, 5, 30.0, 0.4)
    assert det.count == 1 and det.near_side is None
    assert abs(det.nearest[0, 1] - 6.6) < 0.05  # bootstrap point: nearest, on the near side here


def test_clusters_touching_the_first_or_last_beam_are_truncated():
    rng = np.random.default_rng(3)
    pts = np.vstack([_box_surface(rng, 20.0, 6.6), _box_surface(rng, 40.0, 6.6)])
    labels = np.repeat([0, 1], len(pts) // 2).astype(np.int64)
    ring = np.where(labels == 0, 0, 5)
    det = describe_clusters(pts, np.zeros(len(pts), np.float32), labels, UP, D_ROAD, None, 5, 30.0, 0.4,
                            ring, 32)
    assert det.truncated.tolist() == [True, False]
