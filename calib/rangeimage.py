"""Range-image geometry of a spinning LiDAR: azimuth, beam (ring) and column of every point.

A roadside sensor fires the same pattern every revolution, so each point maps to one pixel (ring, column)
of a fixed image. The column count and each ring's azimuth phase (beams may carry azimuth offsets) are
learned from the data; without a ring index the beams are found from the elevations, which range noise
does not change (noise acts along the ray).
"""

from __future__ import annotations

import numpy as np
from numba import njit

_TWO_PI = 2.0 * np.pi


def azimuth_rad(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """(n,) float32 azimuth in [0, 2π] of sensor-frame (x, y) (2π only where float32 rounds a tiny
    negative angle up); x, y : (n,) float32, metres."""
    az = np.arctan2(y, x).astype(np.float32, copy=False)
    az += (az < 0) * np.float32(_TWO_PI)  # a multiply-add: boolean-indexed += is ~4x slower here
    return az


class BeamTable:
    """Beams from elevations: sorted distinct sin(elevation) values of one frame, nearest-beam lookup."""

    def __init__(self, sin_elev: np.ndarray, gap: float = 3e-4):
        """sin_elev : (n,) float, z / range of one frame's points; `gap` separates two beams."""
        s = np.sort(sin_elev.astype(np.float64))
        if s.size == 0:
            self.centres = np.zeros(1)
        else:
            starts = np.flatnonzero(np.concatenate([[True], np.diff(s) > gap]))
            self.centres = np.add.reduceat(s, starts) / np.diff(np.append(starts, s.size))
        mids = (self.centres[1:] + self.centres[:-1]) / 2.0
        grid = (np.arange(1 << 16) + 0.5) * (2.0 / (1 << 16)) - 1.0
        self._lut = np.searchsorted(mids, grid).astype(np.int32)

    @property
    def n_beams(self) -> int:
        return int(self.centres.size)

    def ring(self, sin_elev: np.ndarray) -> np.ndarray:
        """(n,) int32 beam index of each point."""
        idx = ((sin_elev + 1.0) * ((1 << 16) / 2.0)).astype(np.int32)
        np.clip(idx, 0, (1 << 16) - 1, out=idx)
        return self._lut[idx]


def column_spacing_rad(az: np.ndarray, ring: np.ndarray) -> float:
    """Azimuth step between adjacent columns: the median gap between azimuth-sorted returns of one ring
    (most neighbours are adjacent columns; dropouts give multiples and do not move the median)."""
    order = np.lexsort((az, ring))
    a, r = az[order], ring[order]
    gaps = np.diff(a)
    gaps = gaps[(np.diff(r) == 0) & (gaps > 1e-5)]
    if gaps.size == 0:
        return _TWO_PI / 1024.0
    return float(np.median(gaps))


class ColumnModel:
    """Column of a point: round((az - phase[ring]) / step) mod columns, with each ring's phase learned as
    the circular mean of its azimuths modulo the step."""

    def __init__(self, columns: int, n_rings: int):
        self.columns = int(columns)
        self.step = _TWO_PI / self.columns
        self._cs = np.zeros((n_rings, 2))
        self.phase = np.zeros(n_rings, np.float32)

    def learn(self, az: np.ndarray, ring: np.ndarray) -> None:
        """Accumulate phase evidence from one frame's azimuths (float32 rad) and rings (int)."""
        ang = az.astype(np.float64) * self.columns  # = 2π (az / step): the phase as an angle
        n = self._cs.shape[0]
        self._cs[:, 0] += np.bincount(ring, np.cos(ang), minlength=n)[:n]
        self._cs[:, 1] += np.bincount(ring, np.sin(ang), minlength=n)[:n]
        self.phase = (np.arctan2(self._cs[:, 1], self._cs[:, 0]) / self.columns).astype(np.float32)

    def column(self, az: np.ndarray, ring: np.ndarray) -> np.ndarray:
        """(n,) int32 column index (the frontend computes it with pixel_index, the same in one pass)."""
        c = np.rint((az - self.phase[ring]) * (1.0 / self.step)).astype(np.int32)
        c %= self.columns
        return c


def pixel_index(points: np.ndarray, range_m: np.ndarray, ring: np.ndarray | None, beams: BeamTable | None,
                columns: ColumnModel, n_rings: int) -> tuple[np.ndarray, np.ndarray]:
    """The range-image pixel of every point, in one pass (a numba kernel) after numpy's arctan2.

    points : (n, 3) float32 sensor frame, metres; range_m : (n,) float32 their norms; ring : (n,) int beam
    index, or None to find the beams from the elevations with `beams`.
    Returns (pixel (n,) int64 flat index ring * columns + column, -1 for a beam outside [0, n_rings);
    ring (n,) int64, 0 where outside). Bit-identical to BeamTable.ring, azimuth_rad and ColumnModel.column.
    """
    # numpy's float32 arctan2 (SIMD, not libm's): the kernel keeps its values, so columns do not move
    az_raw = np.arctan2(points[:, 1], points[:, 0])
    lut = beams._lut if ring is None else np.zeros(0, np.int32)
    given = np.zeros(0, np.int64) if ring is None else ring
    return _pixel_kernel(points, range_m, az_raw, given, lut, columns.phase, np.float32(1.0 / columns.step),
                         columns.columns, n_rings)


@njit(cache=True, nogil=True)
def _pixel_kernel(points, range_m, az_raw, ring, lut, phase, inv_step, columns, n_rings):
    n = points.shape[0]
    pixel = np.empty(n, np.int64)
    rings = np.empty(n, np.int64)
    two_pi = np.float32(_TWO_PI)
    for i in range(n):
        if ring.size:
            rr = np.int64(ring[i])
        else:  # BeamTable.ring: ((sin_el + 1) * 2^15).astype(int32), clipped to the table
            v = (points[i, 2] / range_m[i] + np.float32(1.0)) * np.float32(32768.0)
            # NaN, inf and negatives: numpy's cast gives 0 or INT_MIN, clipped to 0
            k = min(np.int64(v), 65535) if v >= 0.0 and v < 2147483648.0 else 0
            rr = np.int64(lut[k])
        if rr < 0 or rr >= n_rings:
            pixel[i] = -1
            rings[i] = 0
            continue
        a = az_raw[i]
        a = a + (two_pi if a < 0 else np.float32(0.0))  # azimuth_rad: [0, 2π]
        c = np.int64(np.int32(np.rint((a - phase[rr]) * inv_step)))
        while c < 0:  # c % columns without an integer division: c is within a column of [0, columns)
            c += columns
        while c >= columns:
            c -= columns
        pixel[i] = rr * columns + c
        rings[i] = rr
    return pixel, rings
