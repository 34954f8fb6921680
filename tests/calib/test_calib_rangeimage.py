"""Range-image geometry: azimuth, beams from elevation, columns with per-beam phase."""

from __future__ import annotations

import numpy as np

from calib.rangeimage import BeamTable, ColumnModel, azimuth_rad, column_spacing_rad
from tools.bench_calib import SyntheticRoad


def test_azimuth_matches_arctan2():
    rng = np.random.default_rng(0)
    p = rng.normal(size=(100000, 2)).astype(np.float32) * 30
    p[:8] = [[1, 0], [0, 1], [-1, 0], [0, -1], [1, 1], [-1, -1], [-1, 1], [1, -1]]
    ref = np.mod(np.arctan2(p[:, 1].astype(np.float64), p[:, 0]), 2 * np.pi)
    got = azimuth_rad(p[:, 0], p[:, 1]).astype(np.float64)
    diff = np.abs((got - ref + np.pi) % (2 * np.pi) - np.pi)
    assert diff.max() < 1e-6  # float32 rounding near 2π (one ulp there is 4.8e-7 rad)
    assert got.min() >= 0.0 and got.max() <= np.float32(2 * np.pi)
    assert got[2] == np.float32(np.pi) and got[3] == np.float32(1.5 * np.pi)  # -x axis, -y axis


def test_beams_from_elevation_match_the_ring_index():
    road = SyntheticRoad((4.0, 10.0, 6.0), beams=48, columns=512, range_noise_m=0.03)
    s = road.frame(0.0, [])
    sin_el = s.points[:, 2] / np.linalg.norm(s.points, axis=1)
    table = BeamTable(sin_el)
    seen = np.unique(s.ring)
    assert table.n_beams == seen.size
    # beams sorted by elevation: the table's index is the rank of the true ring among those seen
    np.testing.assert_array_equal(table.ring(sin_el), np.searchsorted(seen, s.ring))


def test_columns_recovered_with_per_beam_azimuth_offsets_and_dropouts():
    rng = np.random.default_rng(1)
    columns, rings = 1024, 16
    offset = rng.uniform(-0.05, 0.05, rings)  # rad, like Ouster's beam azimuth angles
    ring = np.repeat(np.arange(rings), columns)
    col = np.tile(np.arange(columns), rings)
    keep = rng.random(ring.size) > 0.3  # 30 % no-returns
    ring, col = ring[keep], col[keep]
    az = np.mod(2 * np.pi * col / columns + offset[ring], 2 * np.pi).astype(np.float32)
    assert round(2 * np.pi / column_spacing_rad(az, ring)) == columns
    cm = ColumnModel(columns, rings)
    cm.learn(az, ring)
    got = cm.column(az, ring)
    shift = (got - col) % columns  # a ring's phase may absorb whole columns: a constant shift per ring
    for r in range(rings):
        assert np.unique(shift[ring == r]).size == 1


def test_pixel_kernel_matches_the_numpy_steps():
    """pixel_index is BeamTable.ring, azimuth_rad and ColumnModel.column fused, bit for bit, with and
    without a ring index (rings outside the image get pixel -1)."""
    from calib.rangeimage import pixel_index

    road = SyntheticRoad((4.0, 10.0, 6.0), beams=48, columns=512, range_noise_m=0.03)
    s = road.frame(0.0, [])
    pts = s.points
    rng_m = np.sqrt(np.einsum("ij,ij->i", pts, pts))
    sin_el = pts[:, 2] / rng_m
    az = azimuth_rad(pts[:, 0], pts[:, 1])
    beams = BeamTable(sin_el)
    cm = ColumnModel(512, 48)
    cm.learn(az, s.ring.astype(np.int64))
    for ring in (None, s.ring, np.where(s.ring == 7, 48, s.ring).astype(np.int16)):
        rr = beams.ring(sin_el).astype(np.int64) if ring is None else ring.astype(np.int64)
        valid = rr < 48
        rr = np.where(valid, rr, 0)
        want = np.where(valid, rr * 512 + cm.column(az, rr), -1)
        pixel, rings = pixel_index(pts, rng_m, ring, beams, cm, 48)
        np.testing.assert_array_equal(pixel, want)
        np.testing.assert_array_equal(rings, rr)
