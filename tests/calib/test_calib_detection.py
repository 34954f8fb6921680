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


def test_far_near_side_on_a_straight_road_is_not_pulled_in_by_the_rear_face():
    """A car 70 m down a straight road, 8 m across, 3 cm range noise: 6 returns on its grazed side and 60
    on its rear face. Across the road that noise is 3 cm x |w . ray| = 3.7 mm, so the side points lie
    within ~1 cm of the side; a 15 cm band also takes in the rear face's points, spread evenly across it,
    and its median moves inwards. Narrowed by |w . ray| on a straight road, the band holds the side only."""
    u = np.array([1.0, 0.0, 0.0])
    err = {False: [], True: []}
    for trial in range(200):
        rng = np.random.default_rng(trial)
        side = _box_surface(rng, 70.0, 8.0, n=6, roof=False, front=False)
        rear = _box_surface(rng, 70.0, 8.0, n=60, side=False, roof=False)
        pts = np.vstack([side, rear]).astype(np.float64)
        pts += rng.normal(0.0, 0.03, (len(pts), 1)) * pts / np.linalg.norm(pts, axis=1, keepdims=True)
        pts = pts.astype(np.float32)
        for straight in (False, True):
            det = describe_clusters(pts, np.zeros(len(pts), np.float32), np.zeros(len(pts), np.int64), UP, D_ROAD,
                                    u, 5, 30.0, 0.4, side_band_m=0.15, straight=straight)
            err[straight].append(det.near_side[0, 1] - 8.0)
    # 200 trials of a median of ~6 side points (1.25 x 3.7 mm / sqrt 6 each): a mean within 0.5 mm is 4
    # standard errors; the full band's is metres of rear face times a share, 7.7 mm measured
    assert abs(np.mean(err[True])) < 0.0005
    assert np.mean(err[False]) > 0.005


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


def _components_reference(points, voxel_m, axes=None, along_voxel_m=None):
    """The numpy + scipy clustering the kernels replaced: voxel keys, 13 forward neighbours by
    searchsorted, scipy's connected_components."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    from calib.detection import _OFFSETS

    if axes is not None:
        size = np.array([along_voxel_m or voxel_m, voxel_m, voxel_m])
        vox = np.floor((points @ axes.T.astype(np.float32)) / size).astype(np.int64)
    else:
        vox = np.floor(points / voxel_m).astype(np.int64)
    vox -= vox.min(axis=0) - 1
    dims = vox.max(axis=0) + 2
    key = (vox[:, 0] * dims[1] + vox[:, 1]) * dims[2] + vox[:, 2]
    ukey, inverse = np.unique(key, return_inverse=True)
    m = ukey.size
    rows, cols = [np.arange(m)], [np.arange(m)]
    for dx, dy, dz in _OFFSETS:
        cand = ukey + (dx * dims[1] + dy) * dims[2] + dz
        pos = np.minimum(np.searchsorted(ukey, cand), m - 1)
        hit = ukey[pos] == cand
        rows.append(np.flatnonzero(hit))
        cols.append(pos[hit])
    r, c = np.concatenate(rows), np.concatenate(cols)
    graph = coo_matrix((np.ones(r.size, np.int8), (r, c)), shape=(m, m)).tocsr()
    return connected_components(graph, directed=False)[1][inverse.reshape(-1)]


def test_clustering_kernel_gives_scipys_labels():
    """Same labels, same numbering, as numpy + scipy on blobs, chains and scattered points (road-aligned
    voxels and cubes; a voxel edge that float32 division rounds differently from float64)."""
    rng = np.random.default_rng(4)
    u = np.array([np.cos(0.3), np.sin(0.3), 0.0])
    axes = np.vstack([u, np.cross(UP, u), UP])
    for trial in range(20):
        blobs = [rng.normal(rng.uniform(-60, 60, 3), rng.uniform(0.2, 2.0), (int(rng.integers(1, 300)), 3))
                 for _ in range(int(rng.integers(1, 12)))]
        pts = np.vstack(blobs + [rng.uniform(-80, 80, (int(rng.integers(0, 200)), 3))]).astype(np.float32)
        pts = pts[rng.permutation(len(pts))]
        for args in ((0.6,), (0.7,), (0.6, axes, 2.5)):
            np.testing.assert_array_equal(cluster_points(pts, *args), _components_reference(pts, *args))


def test_label_order_and_band_middle_match_numpy():
    from calib.detection import _band_middle, _by_label

    rng = np.random.default_rng(5)
    for top in (3, 50, 10**7):  # dense labels (counting sort) and sparse ones (an oracle's instance ids)
        labels = rng.integers(-1, top, 5000)
        keep = np.flatnonzero(labels >= 0)
        np.testing.assert_array_equal(_by_label(labels), keep[np.argsort(labels[keep], kind="stable")])
    counts = rng.integers(1, 60, 40)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    seg = np.repeat(np.arange(counts.size), counts)
    q = np.round(rng.normal(0, 0.2, seg.size), 2)  # ties at 1 cm
    for band in (np.full(counts.size, 0.0), np.full(counts.size, 0.15), rng.uniform(0.0, 0.5, counts.size)):
        q_sorted = q[np.lexsort((q, seg))]
        in_band = np.add.reduceat((q_sorted <= q_sorted[starts][seg] + band[seg]).astype(np.int64), starts)
        along = rng.uniform(-3.0, 3.0, q.size)
        lo, hi, band_along = _band_middle(q, along, starts, band)
        np.testing.assert_array_equal(lo, q_sorted[starts + (in_band - 1) // 2])
        np.testing.assert_array_equal(hi, q_sorted[starts + in_band // 2])
        # the band's mean along-coordinate: over the points within the band of their segment's minimum
        inside = q <= np.minimum.reduceat(q, starts)[seg] + band[seg]
        np.testing.assert_allclose(band_along, np.bincount(seg, along * inside) / np.bincount(seg, inside),
                                   rtol=0, atol=1e-12)


def test_tracked_point_kernels_match_the_numpy_expressions_they_replaced():
    """_horizontally_nearest and _along_and_q give, to the bit, what numpy's outer/einsum expressions
    gave (the pinned estimates rest on them)."""
    from calib.detection import _along_and_q, _horizontally_nearest

    rng = np.random.default_rng(6)
    counts = rng.integers(1, 80, 60)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    seg = np.repeat(np.arange(counts.size), counts)
    p = rng.normal(0, 30, (seg.size, 3))
    p[5] = p[4]  # a tie: the first point wins
    normal = np.array([0.02, -0.05, 1.0]) / np.linalg.norm([0.02, -0.05, 1.0])
    p_n = p @ normal
    horiz = p - np.outer(p_n, normal)
    rho = np.einsum("ij,ij->i", horiz, horiz)
    want = [int(starts[k] + np.argmin(rho[seg == k])) for k in range(counts.size)]
    assert _horizontally_nearest(p, p_n, normal, starts).tolist() == want
    uc = rng.normal(size=(counts.size, 3))
    wc = np.cross(normal, uc)
    sign = np.where(rng.random(counts.size) < 0.5, 1.0, -1.0)
    along, q = _along_and_q(p, uc, wc, sign, seg)
    np.testing.assert_array_equal(along, np.einsum("ij,ij->i", p, uc[seg]))
    np.testing.assert_array_equal(q, np.einsum("ij,ij->i", p, wc[seg]) * sign[seg])

def _box(rng, lo, hi, n=3000):
    """Points on the faces of the axis-aligned box lo..hi (3,) that face the sensor at the origin."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    faces = []
    for axis in range(3):
        side = lo[axis] if lo[axis] > 0 else hi[axis]  # the face nearer the origin on this axis
        if lo[axis] <= 0 <= hi[axis]:
            continue
        q = rng.uniform(lo, hi, (n, 3))
        q[:, axis] = side
        faces.append(q)
    return np.vstack(faces)


def _hidden_by(points, lo, hi):
    """(n,) bool: the segment from the origin to each point crosses the box lo..hi (slab test)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = lo / points, hi / points
    t_in = np.nanmax(np.minimum(t1, t2), axis=1)
    t_out = np.nanmin(np.maximum(t1, t2), axis=1)
    return (t_in <= t_out) & (t_out > 0) & (t_in < 1.0 - 1e-9)


def _scene(y_far):
    """A truck 20-28 m up the road (x), its near side 6.6 m across, and a car 40-44.5 m up with its near side
    y_far across, as a sensor 6 m above the road sees them: the car's points the truck hides are gone."""
    rng = np.random.default_rng(5)
    truck = ([20.0, 6.6, -6.0], [28.0, 9.0, -2.0])
    car = ([40.0, y_far, -6.0], [44.5, y_far + 1.8, -4.5])
    a = _box(rng, *truck)
    b = _box(rng, *car)
    b = b[~_hidden_by(b, *truck)]
    pts = np.vstack([a, b]).astype(np.float32)
    labels = np.repeat([0, 1], [len(a), len(b)]).astype(np.int64)
    return pts, labels


def _describe(pts, labels, occlusion):
    u = np.array([1.0, 0.0, 0.0])
    return describe_clusters(pts, np.zeros(len(pts), np.float32), labels, UP, D_ROAD, u, 5, 30.0, 0.4,
                             occlusion=occlusion)


def test_a_car_whose_near_side_a_nearer_truck_hides_is_truncated():
    # seen past the truck's far top corner (azimuth atan(9 / 20) = 24.2 deg) the car's visible part begins
    # at y = 0.45 x: its near side would be the shadow's edge, ~1 m inside the car at 40 m
    pts, labels = _scene(17.0)
    plain = _describe(pts, labels, False)
    assert plain.near_side[1, 1] > 17.5 and not plain.truncated.any()
    det = _describe(pts, labels, True)
    assert det.truncated.tolist() == [False, True]


def test_a_car_beside_a_nearer_truck_with_background_between_is_not_truncated():
    # near side at atan(22 / 44.5) = 26.3 deg, 2 deg beyond the truck's edge: nothing hides it
    pts, labels = _scene(22.0)
    det = _describe(pts, labels, True)
    assert det.truncated.tolist() == [False, False]
    assert abs(det.near_side[1, 1] - 22.0) < 0.02


def test_a_pole_just_beyond_a_clusters_end_hides_its_tracked_point_within_two_columns():
    """A 100-column image, one ring: a pole 9.8 m out in column 50, the ground 60 m out elsewhere; a car
    45 m out fills columns 40-47 or 40-48, its tracked point at its end; a car 112 m out beside ground that
    is 12 % nearer in one column than in the next is not hidden."""
    from calib.detection import _hidden_by_background

    bg = np.full((1, 100), 60.0, np.float32)
    bg[0, 50] = 9.8
    bg[0, 20] = 103.8
    bg[0, 21:30] = 118.0
    cars = [np.arange(40, 48), np.arange(40, 49), np.arange(40, 49), np.arange(22, 26)]
    ext = [47, 48, 44, 22]  # the tracked point's column: at the end, at the end, inside, at the end
    pixel = np.concatenate(cars).astype(np.int64)
    starts = np.cumsum([0] + [c.size for c in cars[:-1]])
    at = np.array([int(np.flatnonzero(c == e)[0]) for c, e in zip(cars, ext)]) + starts
    rng_m = np.array([45.0, 45.0, 45.0, 112.0])
    out = _hidden_by_background(pixel, starts, at, bg, 2, 0.5, 0.1, rng_m)
    # columns 48-49 beyond the first car's end hold ground; 49-50 beyond the second's the pole; the third's
    # point is inside its outline
    assert out.tolist() == [False, True, False, False]


def test_a_pole_beside_a_cars_end_truncates_it_through_describe_clusters():
    """The background test is handed each point's pixel in the input order; describe_clusters sorts the
    points by label. Two cars (labels given in reverse, interleaved order), one ring of 100 columns: the
    first fills columns 40-47 with its tracked (nearest) point in column 47 and a pole 9.8 m out in column
    49; the second fills columns 10-17 beside ground 60 m out."""
    x = np.array([45.0] * 8 + [44.0] * 8)
    y = np.arange(16.0) * 0.1
    pts = np.column_stack([x, y, np.full(16, -5.0)]).astype(np.float32)
    pts[7, 0] = 43.0  # the first car's nearest point, at its end (column 47)
    pts[15, 0] = 43.5  # the second car's nearest point, inside its outline (column 17 is its end; see below)
    cols = np.r_[np.arange(40, 48), np.arange(10, 18)]
    cols[15] = 13  # the second car's nearest point sits in column 13, 4 columns inside its end
    labels = np.r_[np.full(8, 1), np.full(8, 0)].astype(np.int64)
    perm = np.random.default_rng(2).permutation(16)
    bg = np.full((1, 100), 60.0, np.float32)
    bg[0, 49] = 9.8
    bg[0, 19] = 9.8  # a pole beside the second car's end, which its tracked point is not at
    det = describe_clusters(pts[perm], np.zeros(16, np.float32), labels[perm], UP, D_ROAD, None, 5, 30.0, 0.4,
                            occlusion=True, background=(bg, cols[perm].astype(np.int64)))
    # clusters come out by label: label 0 (the second car) first
    assert det.truncated.tolist() == [False, True]
