"""Travel directions: one per finished vehicle from its smoothed trajectory, and their statistics → X.

The paper's (wen2023): `trajectory_direction` (the line through the smoothed positions) and
`MeanDirection` (their plain mean). The rest serves the centreline calibrator:

Per vehicle: the principal axis (total least squares line) of the smoothed positions, signed by the net
motion; its span and its RMS off-line residual (a lane change shows as metres of residual and is refused).
Statistics: a weighted mean of unit vectors folded onto one hemisphere (two-way traffic gives the same
line with opposite signs), weight = span² (a line's angular error falls with its length), after a gate
against the current estimate (a robust mean: outliers are counted, not averaged). State is bounded:
running sums and the last few vectors. Directions tracked with a coarser X are superseded by better
ones (generations, see DirectionStats).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from calib.frame import cross3


@dataclass(frozen=True)
class VehicleDirection:
    direction: np.ndarray  # (3,) unit, sensor frame, sign of travel: the line through the trajectory
    span_m: float
    rms_m: float  # RMS distance of the positions from that line, metres
    speed_mps: float
    tangent: np.ndarray | None = None  # (3,) unit: tangent of an in-plane circle at the sensor's station
    curve_rms_m: float = float("inf")  # RMS residual of that circle, metres
    curved: bool = False  # the parabola's curvature is significant (> 4 sigma) and its radius < 5 km
    bend_sign: float = 0.0  # +1: the trajectory bends towards the sensor, -1: away (direction-free)


def _line(positions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Total least squares line: (centre (3,), unit axis (3,), perpendicular offsets (m, 3))."""
    c = positions.mean(axis=0)
    _, _, vt = np.linalg.svd(positions - c, full_matrices=False)
    u = vt[0]
    rel = positions - c
    return c, u, rel - np.outer(rel @ u, u)


@dataclass(frozen=True)
class TrajectoryDirection:
    direction: np.ndarray  # (3,) unit, sensor frame, sign of travel
    span_m: float  # extent of the positions along it, metres
    speed_mps: float  # net displacement over the duration


def trajectory_direction(positions: np.ndarray, times: np.ndarray) -> TrajectoryDirection | None:
    """The paper's per-vehicle direction: the principal axis (total least squares line) of the smoothed
    positions (m, 3) float64 sensor frame, metres, signed by the net motion; times (m,) s. None below 3."""
    if positions.shape[0] < 3:
        return None
    _, u, _ = _line(positions)
    net = positions[-1] - positions[0]
    u = u if net @ u >= 0 else -u
    s = (positions - positions.mean(axis=0)) @ u
    duration = max(float(times[-1] - times[0]), 1e-9)
    return TrajectoryDirection(u, float(s.max() - s.min()), float(np.linalg.norm(net) / duration))


class MeanDirection:
    """The paper's statistic: the mean of the per-vehicle unit directions, folded onto one hemisphere (two-way
    traffic drives the same line both ways). Bounded state: a running sum and the last few vectors."""

    def __init__(self, keep_last: int = 32) -> None:
        self._sum = np.zeros(3)
        self.count = 0
        self.recent: deque = deque(maxlen=keep_last)

    def add(self, direction: np.ndarray) -> None:
        """Fold (3,) unit `direction` towards the current mean (positive sensor x at first) and add it."""
        ref = self.mean()
        ref = np.array([1.0, 0.0, 0.0]) if ref is None else ref
        d = direction if direction @ ref >= 0 else -direction
        self._sum += d
        self.count += 1
        self.recent.append(d)

    def mean(self) -> np.ndarray | None:
        """(3,) unit X in the sensor frame, positive sensor-x component; None without vehicles."""
        norm = np.linalg.norm(self._sum)
        if self.count == 0 or norm == 0:
            return None
        x = self._sum / norm
        return x if x[0] >= 0 else -x

    def spread_deg(self) -> float:
        """1-sigma angular standard error of the mean, degrees (from the mean resultant length)."""
        if self.count == 0:
            return 180.0
        rbar = min(np.linalg.norm(self._sum) / self.count, 1.0)
        return float(np.degrees(np.sqrt(2.0 * (1.0 - rbar) / self.count)))

    def recent_directions(self) -> np.ndarray:
        """(k, 3) the last few folded directions."""
        return np.array(self.recent) if self.recent else np.zeros((0, 3))


def track_direction(positions: np.ndarray, times: np.ndarray,
                    normal: np.ndarray | None = None) -> VehicleDirection | None:
    """positions : (m, 3) float64 sensor frame, metres; times : (m,) s. None with fewer than 3 positions.

    The line is refitted once without positions off it by more than 3 robust sigmas (floor 2 cm): the
    ends of a track are often a vehicle half inside the field of view, whose tracked point is off.
    With the road normal given, a circle in the road plane is fitted too, and its tangent taken where it
    passes the sensor: on a bend the road frame's X is the tangent at the mount station, which a chord
    through the whole trajectory is not. `curved` says whether a parabola's curvature term is significant.
    """
    if positions.shape[0] < 3:
        return None
    _, u, off = _line(positions)
    dist = np.linalg.norm(off, axis=1)
    keep = dist <= max(3.0 * 1.4826 * float(np.median(dist)), 0.02)
    if np.count_nonzero(keep) >= 3:
        _, u, off = _line(positions[keep])
        positions, times = positions[keep], times[keep]
    net = positions[-1] - positions[0]
    if net @ u < 0:
        u = -u
    s = (positions - positions.mean(axis=0)) @ u
    duration = max(float(times[-1] - times[0]), 1e-9)
    tangent, curve_rms = None, float("inf")
    curved = False
    if normal is not None and positions.shape[0] >= 6:
        c = positions.mean(axis=0)
        w = cross3(normal, u)
        w /= np.linalg.norm(w)
        sa, lat = (positions - c) @ u, (positions - c) @ w
        # is it curved? a parabola's curvature term against its standard error
        coef, cov = np.polyfit(sa, lat, 2, cov="unscaled")
        resid = np.polyval(coef, sa) - lat
        sigma2 = float(resid @ resid) / max(positions.shape[0] - 3, 1)
        curved = bool(abs(coef[0]) > 4.0 * np.sqrt(max(cov[0, 0] * sigma2, 0.0)) and abs(coef[0]) > 1e-4)
        # the tangent: a circle (algebraic fit, exact for an arc) at its point nearest the sensor, whose
        # station a track often ends short of (the sensor cannot see right below itself)
        A = np.column_stack([sa, lat, np.ones_like(sa)])
        D, E, F = np.linalg.lstsq(A, -(sa**2 + lat**2), rcond=None)[0]
        centre = np.array([-D / 2, -E / 2])
        radius = float(np.sqrt(max(centre @ centre - F, 0.0)))
        foot = np.array([-c @ u, -c @ w]) - centre  # the sensor's foot seen from the centre
        if radius > 0 and np.linalg.norm(foot) > 0:
            curve_rms = float(np.sqrt(np.mean((np.hypot(sa - centre[0], lat - centre[1]) - radius) ** 2)))
            radial = foot / np.linalg.norm(foot)
            t2 = np.array([-radial[1], radial[0]])
            t2 = t2 if t2[0] >= 0 else -t2  # along the travel direction u
            tangent = t2[0] * u + t2[1] * w
            tangent /= np.linalg.norm(tangent)
    return VehicleDirection(
        direction=u,
        span_m=float(s.max() - s.min()),
        rms_m=float(np.sqrt(np.mean(np.einsum("ij,ij->i", off, off)))),
        speed_mps=float(np.linalg.norm(net) / duration),
        tangent=tangent,
        curve_rms_m=curve_rms,
        curved=curved,
        bend_sign=float(np.sign(coef[0]) * np.sign(-c @ w)) if normal is not None and positions.shape[0] >= 6
        else 0.0,
    )


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle between unit vectors a and b, degrees."""
    return float(np.degrees(np.arctan2(np.linalg.norm(cross3(a, b)), a @ b)))


class DirectionStats:
    """Folded, weighted statistics of per-vehicle directions (bounded state: sums per generation).

    The near-side tracked point is taken across the current X estimate, so a vehicle tracked while the
    estimate was off by ε carries a small error of order ε·length/span. Each vehicle is tagged with a
    generation: 0 for bootstrap tracks (no X yet), else 1 + the generation of the estimate it was tracked
    with (capped at `generations`). The estimate uses the highest generation with ≥ min_vehicles vehicles
    and everything above it, so early, coarser directions are superseded as soon as better ones exist.
    """

    def __init__(self, min_vehicles: int, gate_deg: float, keep_last: int = 32, generations: int = 3) -> None:
        self.min_vehicles = min_vehicles
        self.gate_deg = gate_deg
        self.keep_last = keep_last
        self.generations = generations
        self.reset()

    def reset(self) -> None:
        g = self.generations + 1
        self._sum = np.zeros((g, 3))
        self._w = np.zeros(g)
        self._w2 = np.zeros(g)
        self._n = np.zeros(g, np.int64)
        self.recent: deque = deque(maxlen=self.keep_last)  # (direction, weight, residual_deg, gen, accepted)
        self.outliers = 0

    @property
    def generation(self) -> int:
        """Generation of the current estimate (-1 without one)."""
        enough = np.flatnonzero(self._n >= self.min_vehicles)
        if enough.size:
            return int(enough[-1])
        have = np.flatnonzero(self._n > 0)
        return int(have[-1]) if have.size else -1

    def next_generation(self) -> int:
        """Generation of a vehicle tracked with the current estimate."""
        g = self.generation
        return 0 if g < 0 else min(g + 1, self.generations)

    def _sel(self) -> slice:
        g = self.generation
        return slice(max(g, 0), None) if self._n[max(g, 0):].sum() >= self.min_vehicles else slice(0, None)

    def selected_generation(self) -> int:
        """The lowest generation in the current mean (entries of `recent` with an older one are not)."""
        return self._sel().start or 0

    @property
    def count(self) -> int:
        """Vehicles in the current mean."""
        return int(self._n[self._sel()].sum())

    @property
    def fitted(self) -> int:
        """Vehicles accepted since the last reset, all generations."""
        return int(self._n.sum())

    def mean(self) -> np.ndarray | None:
        """(3,) unit X in the sensor frame, positive sensor-x component; None without vehicles."""
        sl = self._sel()
        s = self._sum[sl].sum(axis=0)
        norm = np.linalg.norm(s)
        if self._n[sl].sum() == 0 or norm == 0:
            return None
        x = s / norm
        return x if x[0] >= 0 else -x

    def spread_deg(self) -> float:
        """1-sigma angular standard error of the mean, degrees (resultant length, effective count)."""
        sl = self._sel()
        w, w2 = self._w[sl].sum(), self._w2[sl].sum()
        if w <= 0:
            return 180.0
        rbar = min(np.linalg.norm(self._sum[sl].sum(axis=0)) / w, 1.0)
        return float(np.degrees(np.sqrt(2.0 * (1.0 - rbar) / (w * w / w2))))

    def residual_deg(self, direction: np.ndarray, normal: np.ndarray) -> float | None:
        """Signed angle (about the road normal) from the current mean to a folded direction."""
        x = self.mean()
        if x is None:
            return None
        d = direction if direction @ x >= 0 else -direction
        mag = angle_deg(x, d)
        return mag if cross3(x, d) @ normal >= 0 else -mag

    def gate(self) -> float:
        """Outlier gate, degrees: 4 robust sigmas of the recent accepted residuals, within
        [gate_deg / 20, gate_deg] (clean data gets a tight gate, noisy data a wide one)."""
        res = np.array([abs(e[2]) for e in self.recent if e[4] and e[2] is not None])
        if res.size < 5:
            return self.gate_deg
        return float(np.clip(4.0 * 1.4826 * np.median(res), self.gate_deg / 20.0, self.gate_deg))

    def _put(self, d: np.ndarray, w: float, gen: int) -> None:
        self._sum[gen] += w * d
        self._w[gen] += w
        self._w2[gen] += w * w
        self._n[gen] += 1

    def add(self, vd: VehicleDirection, gen: int, normal: np.ndarray,
            direction: np.ndarray | None = None) -> tuple[bool, float | None]:
        """Fold, gate and accumulate one vehicle (its `direction`, by default vd.direction).
        Returns (accepted, signed residual in degrees)."""
        gen = int(min(max(gen, 0), self.generations))
        ref = self.mean()
        ref = np.array([1.0, 0.0, 0.0]) if ref is None else ref
        d = vd.direction if direction is None else direction
        d = d if d @ ref >= 0 else -d
        res = self.residual_deg(d, normal)
        accepted = res is None or self.count < self.min_vehicles or abs(res) <= self.gate()
        w = vd.span_m**2
        if accepted:
            self._put(d, w, gen)
        else:
            self.outliers += 1
        self.recent.append((d, w, res, gen, accepted))
        return accepted, res

    def reseed(self, entries: list) -> None:
        """Start again from a few (direction, weight, ...) entries (after a mount change), as bootstrap."""
        self.reset()
        for d, w, *_ in entries:
            self._put(d, w, 0)
            self.recent.append((d, w, None, 0, True))

    def recent_directions(self) -> np.ndarray:
        """(k, 3) the last few folded directions."""
        if not self.recent:
            return np.zeros((0, 3))
        return np.array([e[0] for e in self.recent])
