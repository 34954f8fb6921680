"""The joint road model of the centreline calibrator: one smooth centreline shape through all accepted
trajectories, and its tangent at the sensor's station.

Bounded state: the last `max_tracks` accepted trajectories, each thinned to at most `points_per_track`
positions (sensor frame, on the road plane). Every fit expresses them in a frame anchored at the current
estimate (s along X, l across it, origin the sensor's foot) and solves one least-squares problem:

    l_ij = o_j + a1 s + (a2 + b2 l̄_j) s² + (c + e l̄_j) k + (a3 + b3 l̄_j) s³ + a4 s⁴
           + (u + f l̄_j) max(s - s0, 0)² + (d + g l̄_j) max(s0 - s, 0)²,     k = (s - s0)|s - s0|

o_j is trajectory j's own lateral offset (drivers keep their own line; profiled out by centring each
trajectory), l̄_j its offset nearest the station (`_lane_offset`): lanes of one road are parallel curves,
whose curvature changes across the road (1/(R - l)) while their tangents on the common normal through the
station agree. The terms in
s0 are curvatures that jump at s0, its place searched: k changes sign there (an S-curve's inflection),
max(s - s0, 0)² starts there (a straight road entering a bend, straight up to s0) and max(s0 - s, 0)² ends
there (a bend's exit). Where one side of s0 curves and nothing else does (`_one_sided_bend`), that side's
square is bent onto a circle (`_arc`): of its fitted curvature, tangent to the road's direction at s0, each
lane's its own (`_lane_arcs`), refitted until the curvatures agree; a parabola is a circle's offset only
near its tangent point, and a bend's tangent carried across the blind zone from its arc's positions 20-50 m
out turned by 0.2-0.4° on a 200 m bend. a1 is the slope of every lane at s = 0, the station. Approaching and
leaving halves of a track broken by the blind zone under the sensor each constrain the shape, so the
tangent is interpolated across that zone, not extrapolated from one side. Trajectories that do not follow the shared shape (a lane change, a turn, a
different movement at a junction) have a large residual and are left out (`fit`).
"""

from __future__ import annotations

from collections import Counter, deque
from dataclasses import dataclass

import numpy as np

from calib.frame import cross3

_NO_ARC = (0.0, 0.0, 0.0, 0.0)  # `_jump_design`'s kappa: parabolas


@dataclass(frozen=True)
class RoadFit:
    """tangent : (3,) unit, sensor frame, the centreline's direction at the station (in the road plane)
    slope_sigma_rad : 1-sigma of the tangent's angle (cluster-robust over trajectories), radians
    tracks : trajectories used; rejected : left out as not following the shape
    residual_m : RMS residual of the used positions, metres"""

    tangent: np.ndarray
    slope_sigma_rad: float
    tracks: int
    rejected: int
    residual_m: float
    x: np.ndarray | None = None  # (3,) the anchor frame's along axis (sensor frame)
    y: np.ndarray | None = None  # (3,) its across axis
    coef: np.ndarray | None = None  # (12,) the shape (`_design`)
    s0: float = 0.0
    window_m: float = 50.0
    columns: tuple[int, ...] = (0,)  # the basis columns the shape uses (`_design`)
    kappa: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0)  # the jump's arcs (`_jump_design`)

    def sigma_deg(self, noise_floor_m: float = 0.04) -> float:
        """1-sigma of the tangent's angle, degrees: the fit's own (cluster-robust) plus what a residual
        beyond the tracked points' noise says the shape misses (over half the window)."""
        excess = np.sqrt(max(self.residual_m**2 - noise_floor_m**2, 0.0))
        return float(np.degrees(np.hypot(self.slope_sigma_rad, excess / (0.5 * self.window_m))))

    @property
    def shape(self) -> tuple:
        """(coef, s0, kappa): what `_own_offset` needs."""
        return self.coef, self.s0, self.kappa

    def offset(self, points: np.ndarray) -> np.ndarray:
        """(m,) lateral offsets, metres, of points (m, 3) from the fitted shape through the station's
        normal line (the shape clamped to the fitted window)."""
        s = np.clip(points @ self.x, -self.window_m, self.window_m)
        l = points @ self.y
        return l - _design(s, _own_offset(s, l, self.shape), self.s0, self.kappa) @ self.coef

    def heading(self, points: np.ndarray) -> np.ndarray:
        """(m, 3) unit in-plane travel directions of the fitted shape at points (m, 3) sensor frame
        (along-road positions clamped to the fitted window; folded onto the tangent's sense)."""
        s = np.clip(points @ self.x, -self.window_m, self.window_m)
        D = _design_slope(s, _own_offset(s, points @ self.y, self.shape), self.s0, self.kappa)
        t = self.x[None, :] + (D @ self.coef)[:, None] * self.y[None, :]
        return t / np.linalg.norm(t, axis=1, keepdims=True)


def _join_across_station(tracks: list[tuple[np.ndarray, np.ndarray, np.ndarray]], time_tol_s: float = 0.35,
                         lateral_tol_m: float = 1.0, speed_tol_mps: float = 3.0,
                         shape: tuple | None = None) -> list[list[int]]:
    """Groups of indices into tracks [(s, l, t)], each one vehicle: a track that ends before the station
    and one that starts beyond it in the same direction, where their speeds bring the first there in
    time (within time_tol_s), at its speed (within speed_tol_mps) and on its line (within lateral_tol_m:
    across the gap the lateral position moves by the mean of the two end slopes times the gap, exact for a
    constant curvature; or, with a fitted `shape` (coef, s0, kappa), the two halves' own offsets from it
    agree); only pairs without a rival candidate."""
    ends = np.array([_end_motion(s, l, t) for s, l, t in tracks]).reshape(-1, 3)
    v, slope_in, slope_out = ends.T
    s_first = np.array([s[0] for s, _, _ in tracks])
    s_last = np.array([s[-1] for s, _, _ in tracks])
    l_first = np.array([l[0] for _, l, _ in tracks])
    l_last = np.array([l[-1] for _, l, _ in tracks])
    t_first = np.array([t[0] for _, _, t in tracks])
    t_last = np.array([t[-1] for _, _, t in tracks])
    # all pairs at once: i ends heading into the station from its own side, j starts beyond it later, the
    # same way (rows i, columns j)
    sv = np.sign(v)
    into = (np.abs(v) >= 1.0) & (np.sign(s_last) != sv)
    ok = into[:, None] & (sv[None, :] == sv[:, None]) & (np.sign(s_first)[None, :] == sv[:, None]) & (
        t_first[None, :] > t_last[:, None])
    np.fill_diagonal(ok, False)
    gap_m = s_first[None, :] - s_last[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        late = (t_first[None, :] - t_last[:, None]) - gap_m / (0.5 * (v[:, None] + v[None, :]))
    slope_m = 0.5 * (slope_out[:, None] + slope_in[None, :]) * gap_m  # the mean end slope across the gap
    lateral = np.abs(l_first[None, :] - l_last[:, None] - slope_m)
    if shape is not None:
        off = np.array([_shape_offset(s, l, shape) for s, l, _ in tracks])
        lateral = np.minimum(lateral, np.abs(off[None, :] - off[:, None]))
    ok &= (np.abs(late) <= time_tol_s) & (lateral <= lateral_tol_m) & (
        np.abs(v[None, :] - v[:, None]) <= speed_tol_mps)
    ii, jj = np.nonzero(ok)
    cand = [(float(abs(late[i, j])), int(i), int(j)) for i, j in zip(ii, jj)]
    # only unambiguous matches: a wrong partner (another vehicle, whose near side is another width off its
    # lane) would bias the shape more than a missing one costs
    rivals_i = Counter(i for _, i, _ in cand)
    rivals_j = Counter(j for _, _, j in cand)
    partner: dict[int, int] = {}
    taken: set[int] = set()
    for _, i, j in sorted(cand):
        if rivals_i[i] == 1 and rivals_j[j] == 1:
            partner[i] = j
            taken.add(j)
    return [[i, partner[i]] if i in partner else [i] for i in range(len(tracks)) if i not in taken]


def _shape_offset(s: np.ndarray, l: np.ndarray, shape: tuple) -> float:
    """A track's mean lateral offset from a fitted shape (coef, s0, kappa), the lane's terms at that
    offset."""
    coef, s0, kappa = shape
    lb = float(np.mean(l))
    for _ in range(3):
        lb = float(np.mean(l - _design(s, np.full(s.size, lb), s0, kappa) @ coef))
    return lb


def _end_motion(s: np.ndarray, l: np.ndarray, t: np.ndarray, part: float = 0.3) -> tuple[float, float, float]:
    """A track's mean speed along s (m/s, signed) and its lateral slopes dl/ds over the first and the last
    `part` of its length."""
    dur = t[-1] - t[0]
    v = (s[-1] - s[0]) / dur if dur > 0 else 0.0
    k = max(round(part * s.size), 2)

    def slope(a: np.ndarray, b: np.ndarray) -> float:
        ds = a[-1] - a[0]
        return float((b[-1] - b[0]) / ds) if ds != 0 else 0.0

    return v, slope(s[:k], l[:k]), slope(s[-k:], l[-k:])


def _merge(tracks, group: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """(s, l) of the tracks of one group, concatenated."""
    return (np.concatenate([tracks[i][0] for i in group]), np.concatenate([tracks[i][1] for i in group]))


def _merged(tracks, groups: list[list[int]], keep: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    return [_merge(tracks, g) for g, k in zip(groups, keep) if k]


def _lane_offset(s: np.ndarray, l: np.ndarray, shape: tuple | None = None) -> float:
    """A trajectory's l̄: its lateral offset where it comes nearest the station (`_own_offset` there). Its
    mean would add the bend's sagitta over the stretch seen (metres on a tight bend, of opposite sign on an
    S-curve's sides)."""
    i = int(np.argmin(np.abs(s)))
    return float(_own_offset(s[i:i + 1], l[i:i + 1], shape)[0])


def _own_offset(s: np.ndarray, l: np.ndarray, shape: tuple | None) -> np.ndarray:
    """(m,) the l̄ of positions (s, l) (m,): where `shape` (coef, s0, kappa) bends the jump onto arcs, whose
    curvature is a lane's own (`_lane_arcs`), each position's lane's offset from the shape (l less the
    shape there, for that lane: a fixed point, three steps from l; the shape moves by κ l̄ of its sagitta
    per metre of l̄); else l itself (the sagitta up to where a track comes nearest the station: 1 m 20 m
    from it on a 200 m bend, 2 % of the curvature)."""
    if shape is None or shape[2] == _NO_ARC:
        return l
    coef, s0, kappa = shape
    lb = l
    for _ in range(3):
        lb = l - _design(s, lb, s0, kappa) @ coef
    return lb


def _residuals(tracks: list[tuple[np.ndarray, np.ndarray]], coef: np.ndarray, s0: float,
               kappa: tuple = _NO_ARC) -> np.ndarray:
    """Lateral residuals of all tracks [(s, l)] from the shape, concatenated (their own offsets not
    removed)."""
    S = np.concatenate([s for s, _ in tracks])
    Lb = np.concatenate([np.full(s.size, _lane_offset(s, l, (coef, s0, kappa))) for s, l in tracks])
    return np.concatenate([l for _, l in tracks]) - _design(S, Lb, s0, kappa) @ coef


def _group_rms(tracks: list[tuple[np.ndarray, np.ndarray]], coef: np.ndarray, s0: float,
               kappa: tuple = _NO_ARC) -> np.ndarray:
    """(k,) RMS residual of each track [(s, l)] from the shape, its own offset removed."""
    sizes = np.array([s.size for s, _ in tracks])
    owner = np.repeat(np.arange(sizes.size), sizes)
    r = _residuals(tracks, coef, s0, kappa)
    r -= (np.bincount(owner, r) / sizes)[owner]
    return np.sqrt(np.bincount(owner, r * r) / sizes)


def _design(s: np.ndarray, lbar: np.ndarray, s0: float = 0.0, kappa: tuple = _NO_ARC) -> np.ndarray:
    """(n, 12) basis columns of the shape at along-road s (n,) metres for trajectories of mean offset lbar;
    s0 : where the curvature may jump (an inflection, a bend's entry or exit), metres along the road;
    kappa : the arcs beside the jump (`_jump_design`)."""
    s2 = s * s
    s3 = s2 * s
    D = np.empty((s.size, 12))
    D[:, 0], D[:, 1], D[:, 2], D[:, 5], D[:, 6], D[:, 7] = s, s2, lbar * s2, s3, lbar * s3, s2 * s2
    D[:, _KINK] = _jump_design(s, lbar, s0, kappa)
    return D


def _arc(u: np.ndarray, k: np.ndarray, tilt) -> np.ndarray:
    """≈ u²: 2 / |k| times the offset across the frame's x of a circle of curvature k from its tangent at
    u = 0, where it runs at the angle `tilt` (radians) to x, u metres along x (u² exactly at k = 0, tilt 0).
    A parabola k u² / 2 is a circle's offset only near its tangent point: 25-50 m from it on a 200 m bend
    the parabola through the arc's positions turns 0.4° from its tangent at the point (an exit's station,
    seen from one side), and a circle tangent to x there, not to the road's direction at the exit (0.03 rad
    6 m past the station), 0.07°."""
    K, a = np.maximum(np.abs(k), 1e-9), np.sign(k) * tilt  # k < 0: the mirror image of |k|'s circle
    sa, ca = np.sin(a), np.cos(a)
    p = K * u + sa
    y = u * (K * u + 2.0 * sa) / (ca + np.sqrt(1.0 - np.minimum(p * p, _ARC_MAX)))  # from the tangent point
    return 2.0 / K * (y - u * np.tan(a))


def _arc_slope(u: np.ndarray, k: np.ndarray, tilt) -> np.ndarray:
    """d/du of `_arc`."""
    K, a = np.maximum(np.abs(k), 1e-9), np.sign(k) * tilt
    p = K * u + np.sin(a)
    return 2.0 / K * (p / np.sqrt(1.0 - np.minimum(p * p, _ARC_MAX)) - np.tan(a))


def _lane_arcs(s: np.ndarray, lbar: np.ndarray, s0, kappa: tuple):
    """The arcs beside the jump as a lane of offset lbar drives them (kappa = (κ before, κ after, the slope
    at s0, l_ref): the curvatures of the lane l̄ = l_ref, `_arc_curvatures`): (before, after, their
    curvatures, their amplitudes, tilt). Lanes are parallel curves: a lane d = l̄ - l_ref to the left of
    one of curvature κ has κ / (1 - κ d) and leaves it on the normal at s0 (tilted from the frame's by the
    road's angle to x, `tilt`), l̄ sin(tilt) earlier along x than the line through the sensor's foot; its
    offset from its tangent is 1 / (1 - κ d) times as large for the same coefficient. l_ref, the lanes'
    middle, is the lane whose curvatures kappa holds (for the one-sided arcs `_one_sided_bend` allows any lane
    would do; an S-curve's two bends would be alike about it, not about the sensor's foot 10 m off, whose
    bends are of R + 10 and R - 10). Broadcast over s, lbar, s0."""
    kb, ka, slope0, l_ref = kappa
    tilt = float(np.arctan(slope0))
    v = s - (s0 - lbar * np.sin(tilt))
    fb = 1.0 / np.maximum(1.0 - kb * (lbar - l_ref), 0.2)
    fa = 1.0 / np.maximum(1.0 - ka * (lbar - l_ref), 0.2)
    return np.maximum(-v, 0.0), np.maximum(v, 0.0), kb * fb, ka * fa, fb, fa, tilt


def _jump_design(s: np.ndarray, lbar: np.ndarray, s0, kappa: tuple = _NO_ARC) -> np.ndarray:
    """(..., 6) the `_design` columns that carry s0 (`_KINK`, in its order), for s, lbar and s0 broadcast
    against each other: s (n,), s0 a float → (n, 6); s (n, 1), s0 (G,) → (n, G, 6), a column per place.
    Each side's columns are circles of that side's curvature in kappa (from the previous fit: a
    coefficient c makes a curvature 2 c; `_lane_arcs`), not parabolas."""
    before, after, kb, ka, fb, fa, tilt = _lane_arcs(s, lbar, s0, kappa)
    up = fa * _arc(after, ka, tilt)  # a curvature beyond s0 only: a straight road entering a bend
    down = fb * _arc(before, kb, -tilt)  # before s0 only (walked backwards from s0: at -tilt): an exit
    k = up - down  # the curvature changes sign at s0
    return np.stack([k, lbar * k, up, lbar * up, down, lbar * down], axis=-1)


def _design_slope(s: np.ndarray, lbar: np.ndarray, s0: float = 0.0, kappa: tuple = _NO_ARC) -> np.ndarray:
    """(n, 12) d/ds of each `_design` column."""
    before, after, kb, ka, fb, fa, tilt = _lane_arcs(s, lbar, s0, kappa)
    up = fa * _arc_slope(after, ka, tilt)
    down = -fb * _arc_slope(before, kb, -tilt)
    k = up - down
    return np.column_stack([np.ones_like(s), 2 * s, 2 * lbar * s, k, lbar * k, 3 * s * s,
                            3 * lbar * s * s, 4 * s**3, up, lbar * up, down, lbar * down])


def _slope_row(lbar: float, s0: float, kappa: tuple = _NO_ARC) -> np.ndarray:
    """(12,) d/ds of each basis column at s = 0 for a lane of offset lbar (`_design_slope` at one point)."""
    return _design_slope(np.zeros(1), np.full(1, lbar), s0, kappa)[0]


def _one_sided_bend(cols) -> bool:
    """The shape `cols` is a line on one side of the jump and a curvature on the other (a bend's entry or
    exit), and nothing else curves: the side seen beyond the blind zone only is extrapolated across it,
    on its arc. With curvature on both sides (an S-curve, s² beside the jump) the parabolas stay: their
    offsets' error is alike on both sides, and arcs there measured worse on the catalogue's S-curve
    (0.031 -> 0.144°, the jump's place 0.25 m nearer the station; not understood)."""
    return (8 in cols) != (10 in cols) and not any(c in (1, 2, 3, 4) + _GLOBAL_HIGH for c in cols)


def _arc_curvatures(coef: np.ndarray, s0: float, l_ref: float) -> tuple[float, float, float, float]:
    """The `kappa` of a fit (coef (12,), s0) whose arcs were those of the lane l_ref: the curvature before
    s0 and after it of that lane (2 c of the jump's columns acting there), the slope at s0 (a1: a shape
    `_one_sided_bend` admits has no other term that turns the road), and l_ref."""
    return 2.0 * (coef[10] - coef[3]), 2.0 * (coef[8] + coef[3]), float(coef[0]), float(l_ref)


def _ill_conditioned(M: np.ndarray):
    """A normal matrix (symmetric, positive semi-definite; (p, p) or a stack (G, p, p)) whose condition
    number exceeds 1e12: its eigenvalues are its singular values. A bool, or one per matrix."""
    w = np.linalg.eigvalsh(M)
    return ~(w[..., 0] > 0.0) | (w[..., -1] > 1e12 * w[..., 0])


_KINK = (3, 4, 8, 9, 10, 11)  # the columns that carry s0
REJECT_PASSES = 12  # `RoadModel._fit_once`: solves that judge the trajectories against the shape
ONE_BY_ONE_PASSES = 8  # the first of them leave out only the worst of several misfits
INFLUENCE_RATIO = 2.0  # `_drop_influential`: a misfit this many times the median's goes where
INFLUENCE_GAIN = 1.5  # the others' median misfit falls by this factor without it
# and the tangent's sigma grows by at most this factor (not a shape the rest cannot pin)
INFLUENCE_SIGMA_RATIO = 4.0
_ARC_MAX = 0.9  # (k u)² beyond which `_arc` stops bending (72° round a circle: no road in a window does)
ARC_ITERATIONS = 4  # refits with the jump's arcs bent to the last fit's curvatures (`RoadModel._fit_once`)
_ACROSS = (2, 4, 6, 9, 11)  # the columns that vary with a lane's offset
# s³ and s⁴ bend both sides of the station: beside a kink they carry one side's shape across the blind
# zone into the other
_GLOBAL_HIGH = (5, 6, 7)
_ACROSS_MIN_M = 0.05  # [m] what lanes' different curvatures must move positions by for an across term
_T95 = (12.71, 4.30, 3.18, 2.78, 2.57, 2.45, 2.36, 2.31, 2.26, 2.23, 2.20, 2.18, 2.16, 2.14, 2.13, 2.12, 2.11,
        2.10, 2.09, 2.09, 2.08, 2.07, 2.07, 2.06, 2.06, 2.06, 2.05, 2.05, 2.05, 2.04, 1.96)  # t(0.975, dof)


class RoadModel:
    """Accepted trajectories (bounded) and the joint fit of their shape."""

    def __init__(self, max_tracks: int = 120, points_per_track: int = 32, window_m: float = 50.0,
                 reject_m: float = 0.12, t_enter: float = 4.0, min_gen_tracks: int = 10,
                 trim_sigmas: float = 6.0, trim_floor_m: float = 0.03) -> None:
        self.t_enter = t_enter
        self.trim_sigmas = trim_sigmas  # the final fit leaves out positions this far off the shape (`_trimmed`)
        self.trim_floor_m = trim_floor_m
        self.min_gen_tracks = min_gen_tracks
        self.max_tracks = max_tracks
        self.points_per_track = points_per_track
        self.window_m = window_m
        self.reject_m = reject_m
        self.tracks: deque = deque(maxlen=max_tracks)
        self.times: deque = deque(maxlen=max_tracks)
        self.gens: deque = deque(maxlen=max_tracks)

    def reset(self) -> None:
        self.tracks.clear()
        self.times.clear()
        self.gens.clear()

    def add(self, positions: np.ndarray, times: np.ndarray, gen: int = 0) -> None:
        """Keep one trajectory: positions (m, 3) float64 sensor frame, metres, at times (m,) seconds
        (thinned evenly); gen : the generation of the estimate it was tracked with (the fit uses the
        newest with enough tracks)."""
        m = positions.shape[0]
        k = self.points_per_track
        idx = np.unique(np.linspace(0, m - 1, min(m, k)).round().astype(np.int64))
        self.tracks.append(np.ascontiguousarray(positions[idx]))
        self.times.append(np.asarray(times, dtype=np.float64)[idx].copy())
        self.gens.append(int(gen))

    def count_gen(self, gen: int) -> int:
        """Kept trajectories of generation `gen` or newer."""
        return sum(1 for g in self.gens if g >= gen)

    def _current(self, leave_out: tuple[int, int] | None = None) -> list[tuple[np.ndarray, np.ndarray]]:
        """(positions, times) of the kept trajectories of the newest generation that has min_gen_tracks
        of them (and newer); leave_out (fold, folds): without those i % folds == fold (`tangent_spread_deg`)."""
        kept = list(zip(self.tracks, self.times))
        for g in sorted(set(self.gens), reverse=True):
            if self.count_gen(g) >= self.min_gen_tracks:
                kept = [pt for pt, k in zip(kept, self.gens) if k >= g]
                break
        if leave_out is not None:
            fold, folds = leave_out
            kept = [pt for i, pt in enumerate(kept) if i % folds != fold]
        return kept

    def surface_band(self, fit: RoadFit, inward_m: float = 0.3, outward_m: float = 1.5) -> tuple[float, float] | None:
        """(lo, hi) lateral offsets from the fitted shape, metres, of the road surface under the +X lanes:
        from the nearest lane's tracked near side (the vehicles' sensor-facing side) inward_m into the
        lane, to the farthest lane's near side plus outward_m (the vehicles' width lies beyond their near
        side). The verge between the sensor and the road stays out even where the shape is a few
        decimetres off; None without a lane."""
        lanes = self._lanes(fit)
        if lanes is None:
            return None
        away = float(np.sign(np.median(lanes))) or 1.0  # lanes lie on this side of the sensor's foot
        near, far = (lanes.min(), lanes.max()) if away > 0 else (lanes.max(), lanes.min())
        a, b = near + away * inward_m, far + away * outward_m
        return float(min(a, b)), float(max(a, b))

    def _lanes(self, fit: RoadFit) -> np.ndarray | None:
        """Median offsets of the +X trajectories that share a lane with others (each from its positions
        within the fitted window: beyond it the shape is not known), or None. Three drives make a lane; two
        do among five or more that all follow the shape (sparse traffic, a low or sparse sensor: an HDL-32E
        on a 4 m pole fits six vehicles in 30 s, two per lane, and its roll stayed on the RANSAC plane's,
        0.18° off), where no turning or lane-changing drive can pair up with one by chance."""
        inside = [p[np.abs(p @ fit.x) <= fit.window_m] for p in self.tracks if (p[-1] - p[0]) @ fit.x > 0]
        offs = np.array([float(np.median(fit.offset(p))) for p in inside if p.shape[0] >= 3])
        if not offs.size:
            return None
        near = np.abs(offs[:, None] - offs[None, :]) <= 1.0
        least = 2 if not fit.rejected and offs.size >= 5 else 3
        lanes = offs[near.sum(axis=1) >= max(least, 0.05 * offs.size)]
        return lanes if lanes.size else None

    def reference_offset_m(self, fit: RoadFit, half_width_m: float = 0.9) -> float | None:
        """Lateral offset from the fitted shape, metres (+ left), of the reference lane's centre: the
        rightmost lane of the +X traffic (SUMO's lane 0, the default `road.reference_lane`). Its tracked
        near side is the side facing the sensor, about half a car's width from the centre; None without
        a lane."""
        lanes = self._lanes(fit)
        if lanes is None:
            return None
        right = float(lanes.min())
        return right + np.sign(right) * half_width_m

    def _frame_coords(self, x: np.ndarray, normal: np.ndarray, leave_out: tuple[int, int] | None = None):
        """Each kept trajectory in the frame (x, n × x, n) at the sensor's foot: lists of (s, l, t) arrays."""
        y = cross3(normal, x)
        y /= np.linalg.norm(y)
        return [(p @ x, p @ y, t) for p, t in self._current(leave_out)], y

    def fit(self, x: np.ndarray, normal: np.ndarray, iterations: int = 3, window_m: float | None = None,
            leave_out: tuple[int, int] | None = None) -> RoadFit | None:
        """The centreline's tangent at the station, starting from the in-plane direction x (3,) unit;
        normal (3,) unit: the road plane's. Each iteration re-anchors the frame at the last tangent, until
        the tangent stays within 1e-9 rad of the frame's x (a fixed point: one more would refit the same
        coordinates; most fits get there on their second iteration). None with fewer than 3 usable
        trajectories. window_m : the fit's reach along the road (default the model's); leave_out : a
        jackknife fold (`_current`)."""
        fit = None
        w = self.window_m if window_m is None else window_m
        wide = False
        for k in range(iterations):
            new = self._fit_once(x, normal, w, leave_out)
            if new is None and k == 0 and window_m is None and self._near_field_unseen(x, normal, 0.5 * w):
                # no fit within the window, and no vehicle seen within half of it (a sensor high above its
                # beams' lowest elevation: a VLP-16 8 m up sees no roof within ~25 m): twice the reach, for
                # a straight road only, a line as tight as a trajectory must be. A shape's terms over twice
                # the reach take up what the window leaves out (a junction's turning lanes, a bend's far side)
                w, wide = 2.0 * w, True
                new = self._fit_once(x, normal, w, leave_out)
            if new is not None and wide and (new.columns != (0,) or new.residual_m > self.reject_m):
                new = None
            if new is None:
                return fit
            fit = new
            if np.linalg.norm(fit.tangent - x) <= 1e-9:
                break
            x = fit.tangent
        return fit

    def _near_field_unseen(self, x: np.ndarray, normal: np.ndarray, reach_m: float) -> bool:
        """No kept trajectory has a position within reach_m of the station along the road."""
        coords, _ = self._frame_coords(x, normal)
        return all(np.min(np.abs(s)) > reach_m for s, *_ in coords if s.size)

    def tangent_spread_deg(self, fit: RoadFit, normal: np.ndarray, windows: tuple[float, ...] = (0.8, 1.4),
                           folds: int = 5) -> tuple[float, float]:
        """How far the station's tangent moves with what the model is given, degrees, in the road plane:
        (model, jackknife). model: half the range of the tangents of this fit and its refits with the window
        scaled by `windows`, as for a jump's place (a shape the basis does not hold, a bend's entry or exit,
        makes the extrapolation across the blind zone depend on how far the fit reaches); jackknife: the
        delete-a-group standard error over `folds` deterministic folds of the kept trajectories (few or
        influential trajectories). 0.0 where a refit has fewer than 3 trajectories. Each refit is one
        iteration anchored at the fit's own tangent (it has converged there: a re-anchoring would move it by
        less than the spreads measured)."""
        def turn_deg(other: RoadFit | None) -> float | None:
            if other is None:
                return None
            c = float(cross3(fit.tangent, other.tangent) @ normal)
            return float(np.degrees(np.arcsin(np.clip(c, -1.0, 1.0))))

        model = [turn_deg(self.fit(fit.tangent, normal, 1, window_m=fit.window_m * k)) for k in windows]
        jack = [turn_deg(self.fit(fit.tangent, normal, 1, window_m=fit.window_m, leave_out=(fold, folds)))
                for fold in range(folds)]
        # half the range of the tangents over the windows (this fit's among them), as for a jump's place
        model_deg = 0.5 * float(np.ptp([0.0] + [t for t in model if t is not None]))
        j = np.array([t for t in jack if t is not None])
        jack_deg = float(np.sqrt((j.size - 1) / j.size * np.sum((j - j.mean()) ** 2))) if j.size >= 2 else 0.0
        return model_deg, jack_deg

    def _fit_once(self, x: np.ndarray, normal: np.ndarray, w: float,
                  leave_out: tuple[int, int] | None, shape: tuple | None = None,
                  groups: list[list[int]] | None = None) -> RoadFit | None:
        """One fit (`fit`); shape (coef, s0, kappa, columns) and groups: a refit on the halves that shape
        joined (`_join_across_station` of the same trajectories), its columns and arcs pinned."""
        coords, y = self._frame_coords(x, normal, leave_out)
        sel = []
        for s, l, t in coords:
            m = np.abs(s) <= w
            if np.count_nonzero(m) >= 4 and np.ptp(s[m]) >= 10.0:
                sel.append((s[m], l[m], t[m]))
        if len(sel) < 3:
            return None
        # a vehicle lost in the blind zone and found again beyond it: one driver's line, one offset, which
        # ties the two sides' lateral positions together across the zone
        if groups is None:
            groups = _join_across_station(sel)
        # a refit on halves joined against a fitted shape keeps that shape's columns and arcs: joined halves
        # leave a parabola's misfit across the zone that no separate offset takes up, and terms enter on it
        # (on a synthetic 200 m exit the refit took s² and a lane term, 0.16° off)
        pinned = {} if shape is None else {"kappa": shape[2], "prior": shape[:3], "shape": shape[3]}
        keep = np.ones(len(groups), bool)
        for npass in range(REJECT_PASSES):
            res = self._solve(_merged(sel, groups, keep), w, **pinned)
            if res is None:
                return None
            coef, s0 = res[0], res[4]
            rms = _group_rms([_merge(sel, g) for g in groups], coef, s0, pinned.get("kappa", _NO_ARC))
            new = rms <= self._reject_limit(rms[keep])
            # a joined pair that misfits may be a wrong match: its halves are judged on their own
            bad = {k for k, g in enumerate(groups) if len(g) > 1 and not new[k]}
            if bad:
                kept = [k for k in range(len(groups)) if k not in bad]
                halves = [[i] for k in sorted(bad) for i in groups[k]]
                groups = [groups[k] for k in kept] + halves
                keep = np.concatenate([new[kept], np.ones(len(halves), bool)])
                continue
            going = np.flatnonzero(keep & ~new)
            if going.size > 1 and npass < ONE_BY_ONE_PASSES:
                # only the worst misfit goes: a far outlier pulls the shape until good trajectories misfit
                # it too (a bend's entry: one track turning at 87 m bent the first fit's jump 18 m before the
                # station, and the only straight approach went with it, 30 cm off)
                new[going] = True
                new[going[np.argmax(rms[going])]] = False
            if np.count_nonzero(new) < 3 or np.array_equal(new, keep):
                break
            keep = new
        else:  # out of passes: the fit of the trajectories kept last
            res = self._solve(_merged(sel, groups, keep), w, **pinned)
            if res is None:
                return None
        keep, res = self._drop_influential(sel, groups, keep, res, w, pinned)
        coef, s0 = res[0], res[4]
        # the jump's columns are parabolas until a fit says how curved its sides are; then circles of
        # those curvatures, refitted until they agree; the trimming judges positions against the last
        # (and each lane's offset from the last fit's arcs: `_own_offset`)
        tracks = _merged(sel, groups, keep)
        l_ref = float(np.median([_lane_offset(s, l) for s, l in tracks]))  # the lanes' middle
        kappa, prior = (_NO_ARC, None) if shape is None else (shape[2], shape[:3])
        for _ in range(ARC_ITERATIONS):
            bent = _arc_curvatures(coef, s0, l_ref) if _one_sided_bend(res[6]) else _NO_ARC
            if np.allclose(bent, kappa, rtol=0.02, atol=1e-5) and (kappa == _NO_ARC or prior[2] != _NO_ARC):
                break
            prior, kappa = (coef, s0, kappa), bent
            # the same shape on arcs: terms may leave, none enters (a stepwise entry on the arcs' columns
            # took a curvature ending 19 m out beside lane terms at a bend's entry, its tangent's sigma 2°)
            res = self._solve(tracks, w, kappa, prior, shape=res[6] if bent != _NO_ARC else None)
            if res is None:
                return None
            coef, s0 = res[0], res[4]
        res = self._solve(self._trimmed(tracks, coef, s0, kappa), w, kappa, (coef, s0, kappa),
                          shape=res[6] if kappa != _NO_ARC else None)
        if res is None:
            return None
        coef, slope, sigma, resid, s0, used, cols = res
        if shape is None and kappa != _NO_ARC:
            # a bend's entry or exit on its arcs: a vehicle's halves across the blind zone are judged again
            # against this shape. The mean of the end slopes misses such a lateral move by up to a metre (a
            # 200 m bend ending 6 m past the station), so few were joined, and joined halves are what pins
            # the jump's place. The refit is taken where it is no less certain: halves the shape cannot
            # join without strain (a 100 m bend's entry) leave it less so
            joined = sorted(tuple(g) for g in groups if len(g) > 1)
            rejoined = _join_across_station(sel, shape=(coef, s0, kappa))
            if sorted(tuple(g) for g in rejoined if len(g) > 1) != joined:
                again = self._fit_once(x, normal, w, leave_out, shape=(coef, s0, kappa, cols),
                                       groups=rejoined)
                if again is not None and again.slope_sigma_rad <= sigma:
                    return again
        t = x + slope * y
        t /= np.linalg.norm(t)
        return RoadFit(t, sigma, used, int(np.count_nonzero(~keep)), resid, x, y, coef, s0, w, cols, kappa)

    def _drop_influential(self, sel, groups, keep: np.ndarray, res, w: float, pinned: dict):
        """(keep, res) less the trajectories that bend the shape to themselves: the kept groups misfitting
        by more than INFLUENCE_RATIO times the median go together where the others then fit INFLUENCE_GAIN
        times better and each of them misfits that fit beyond the rejection limit (repeated while some
        go). A few tracks off the road's line pull a shape of several terms their way until their misfit
        is within four times that of the better quarter (`_reject_limit`), which the pull has inflated too
        (a 1500 m bend's fits took a curvature ending 40 m out: 0.13 m RMS, 0.14 deg; 0.015 m, 0.036 deg
        without the tracks that misfit it by 0.33 m). The fit without them may be at most
        INFLUENCE_SIGMA_RATIO times less certain: a shape the rest cannot pin is no better (one had a tangent
        sigma of 41°)."""
        merged = [_merge(sel, g) for g in groups]
        while True:
            rms = _group_rms(merged, res[0], res[4], pinned.get("kappa", _NO_ARC))
            kept = np.flatnonzero(keep)
            worst = kept[rms[kept] > INFLUENCE_RATIO * np.median(rms[kept])]
            others = np.setdiff1d(kept, worst)
            if worst.size == 0 or others.size < 3:
                return keep, res
            trial = keep.copy()
            trial[worst] = False
            alt = self._solve(_merged(sel, groups, trial), w, **pinned)
            if alt is None:
                return keep, res
            rms_alt = _group_rms(merged, alt[0], alt[4], pinned.get("kappa", _NO_ARC))
            if not (INFLUENCE_GAIN * np.median(rms_alt[others]) <= np.median(rms[others])
                    and np.all(rms_alt[worst] > self._reject_limit(rms_alt[others]))
                    and alt[2] <= INFLUENCE_SIGMA_RATIO * res[2]):
                return keep, res
            keep, res = trial, alt

    def _reject_limit(self, rms_m: np.ndarray) -> float:
        """The RMS misfit beyond which a kept trajectory is left out, metres: four times the better-fitting
        quarter's (lane changers may be many, and must not set the scale), at least reject_m."""
        return max(self.reject_m, 4.0 * float(np.percentile(rms_m, 25)))

    def _trimmed(self, tracks, coef: np.ndarray, s0: float, kappa: tuple = _NO_ARC):
        """tracks [(s, l)] without the positions off the shape by more than trim_sigmas robust sigmas (at least
        trim_floor_m): a truck's near side is its narrower cab's until its box's side is sampled, 5-9 cm off
        over the first metres of a far approach, and a few such ends tilt a straight's direction. A track
        keeps all its positions where fewer than 4 would remain."""
        res = np.split(_residuals(tracks, coef, s0, kappa), np.cumsum([s.size for s, _ in tracks])[:-1])
        res = [r - np.median(r) for r in res]
        sigma = 1.4826 * float(np.median(np.abs(np.concatenate(res))))
        limit = max(self.trim_sigmas * sigma, self.trim_floor_m)
        out = []
        for (s, l), r in zip(tracks, res):
            m = np.abs(r) <= limit
            out.append((s[m], l[m]) if np.count_nonzero(m) >= 4 else (s, l))
        return out

    def _solve(self, tracks, window_m: float, kappa: tuple = _NO_ARC, prior: tuple | None = None,
               shape: tuple[int, ...] | None = None):
        """Least squares with per-trajectory offsets profiled out, over positions within window_m of the
        station: (coef (12,), slope at s = 0, its sigma, rms residual, s0, trajectories, columns used);
        shape : the columns to fit (none enters; the refits on a fit's arcs), else chosen as below.

        The slope is always fitted; the shape terms enter one at a time, the most significant first, while
        one is significant (|t| > t_enter, cluster-robust): a straight road keeps the line's variance, and
        data seen on one side of the station only cannot support a shape that would swing the tangent.
        The first curvature jump to enter is put in its place s0 at once (it lies in the blind zone as often
        as not: the headings on both sides fix it), and terms that are no longer significant then leave.
        Last, a cubic gives way to a sign change of the curvature placed in the data's gap around the
        station where that fits better for its terms (an inflection the blind zone hides), and curvatures
        everywhere without a jump to a curvature on one side of a place (a bend's entry or exit) likewise."""
        if len(tracks) < 3:
            return None
        lbars = np.array([_lane_offset(s, l, prior) for s, l in tracks])
        owner = np.concatenate([np.full(s.size, j) for j, (s, _) in enumerate(tracks)])
        S = np.concatenate([s for s, _ in tracks])
        Lb = lbars[owner]
        L = np.concatenate([l - l.mean() for _, l in tracks])
        counts = np.bincount(owner)
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])  # each trajectory's first row (rows in order)
        n = len(tracks)

        def centre(P: np.ndarray) -> np.ndarray:  # P (N, ...): each trajectory's rows less their mean
            return P - (np.add.reduceat(P, starts, axis=0) / counts.reshape(-1, *[1] * (P.ndim - 1)))[owner]

        Phi = centre(_design(S, Lb, 0.0, kappa))

        def centred(s0: float) -> np.ndarray:
            P = Phi.copy()
            P[:, _KINK] = centre(_jump_design(S, Lb, s0, kappa))  # only these depend on s0
            return P

        scale = np.maximum(np.abs(Phi).max(axis=0), 1e-12)  # columns span s .. s⁴: scale for conditioning
        A = Phi / scale
        cols = [0]
        best = self._ls(A, L, starts, cols)
        if best is None:
            return None
        lbar_mid = float(np.median(lbars))

        def grid_fits(vs: np.ndarray, cols) -> tuple[np.ndarray, np.ndarray]:
            """The least-squares fit on `cols` at each trial place vs (G,) at once: (SSE (G,), coef (G, p)),
            inf and nan where the normal matrix is ill-conditioned (`_ill_conditioned`). Only the jump's columns change with the place, so the fixed
            columns' products are formed once."""
            kink = [j for j, c in enumerate(cols) if c in _KINK]
            fixed = [j for j, c in enumerate(cols) if c not in _KINK]
            F = Phi[:, [cols[j] for j in fixed]] / scale[[cols[j] for j in fixed]]  # (N, f)
            jump = _jump_design(S[:, None], Lb[:, None], vs, kappa)[:, :, [_KINK.index(cols[j]) for j in kink]]
            K = centre(jump) / scale[[cols[j] for j in kink]]  # (N, G, k)
            p = len(cols)
            M = np.empty((vs.size, p, p))
            b = np.empty((vs.size, p))
            fi, ki = np.array(fixed, int), np.array(kink, int)
            M[:, fi[:, None], fi[None, :]] = F.T @ F
            FK = np.einsum("nf,nGk->Gfk", F, K)
            M[:, fi[:, None], ki[None, :]] = FK
            M[:, ki[:, None], fi[None, :]] = FK.transpose(0, 2, 1)
            M[:, ki[:, None], ki[None, :]] = np.einsum("nGi,nGj->Gij", K, K)
            b[:, fi] = F.T @ L
            b[:, ki] = np.einsum("nGk,n->Gk", K, L)
            ok = ~_ill_conditioned(M)
            coef = np.full((vs.size, p), np.nan)
            coef[ok] = np.linalg.solve(M[ok], b[ok][:, :, None])[:, :, 0]
            R = L[:, None] - F @ coef[:, fi].T - np.einsum("nGk,Gk->nG", K, coef[:, ki])
            sse = np.where(ok, np.einsum("nG,nG->G", R, R), np.inf)
            return sse, coef

        def place(cols):
            """Where the curvature jumps (coarse grid, then finer): (s0, its fit, the tangent's spread over
            the places the data cannot tell from the best)."""
            def slope_of(coef: np.ndarray, v: float) -> float:
                return float((_slope_row(lbar_mid, v, kappa)[cols] / scale[cols]) @ coef)

            grid = np.arange(-0.8 * window_m, 0.8 * window_m + 1e-9, 2.0)
            vals, coefs = grid_fits(grid, cols)
            v0 = float(grid[int(np.argmin(vals))])
            fine = np.arange(v0 - 2.0, v0 + 2.0 + 1e-9, 0.25)
            sse = grid_fits(fine, cols)[0]
            k = int(np.argmin(sse))
            v0 = float(fine[k])
            if 0 < k < fine.size - 1 and np.all(np.isfinite(sse[k - 1:k + 2])):
                # the parabola's vertex through the three around it: a quarter metre of the jump's place
                # turns the tangent by 0.07° on a 100 m bend
                lo, mid, hi = sse[k - 1:k + 2]
                bend = lo - 2.0 * mid + hi
                if bend > 0.0:
                    v0 += 0.125 * (lo - hi) / bend
            res = self._ls(centred(v0) / scale, L, starts, cols)
            if res is None:
                return None
            sse_min = float(res[2] @ res[2])
            # the jump's place is often poorly fixed, and the tangent moves with it: SSE within four
            # per-trajectory variances (positions along one trajectory are not independent)
            alike = np.flatnonzero(vals <= sse_min * (1.0 + 4.0 / n))
            slopes = [slope_of(coefs[i], float(grid[i])) for i in alike] + [slope_of(res[0], v0)]
            return v0, res, 0.5 * float(np.ptp(slopes))

        # a shape term per two trajectories beyond the first two, and terms that vary across the road only
        # over several lanes' worth of trajectories: a few tracks must not carry a shape that swings the
        # tangent
        max_cols = 1 + max(0, (n - 2) // 2)
        across = n >= 8 and np.ptp(lbars) >= 2.5
        s0, s0_spread, placed = 0.0, 0.0, True

        def across_ok(c: int) -> bool:
            # beside its own term, and only where lanes' curvatures can differ measurably: parallel lanes
            # Δl apart differ by κ² Δl, which moves positions by κ² Δl w² / 2 over the window w. κ² has
            # the shape of lbar s² beside a curvature that only changes sign (an S-curve's inflection) too
            bases = [b for b in ((1, 3) if c == 2 else (c - 1,)) if b in cols]
            if not (across and bases):
                return False
            b = max(abs(best[0][cols.index(k)] / scale[k]) for k in bases)
            kappa = 6.0 * b * window_m if bases[0] == 5 else 2.0 * b
            return 0.5 * kappa**2 * np.ptp(lbars) * window_m**2 >= _ACROSS_MIN_M
        if shape is not None:  # the columns given, none entering; a jump among them placed at once
            cols, placed = list(shape), True
            if any(c in cols for c in _KINK):
                found = place(cols)
                if found is None:
                    return None
                s0, best, s0_spread = found
            else:
                best = self._ls(A, L, starts, cols)
                if best is None:
                    return None
        while shape is None and len(cols) < min(Phi.shape[1], max_cols):
            trials = []
            for c in range(Phi.shape[1]):
                # a term across the road only beside its own (a lane's curvature is the road's, changed
                # by its offset: lbar s² alone would make the curvature proportional to the offset)
                if c not in cols and (c not in _ACROSS or across_ok(c)) and not (
                        c in _GLOBAL_HIGH and any(k in cols for k in _KINK)):
                    res = self._ls(A, L, starts, cols + [c])
                    if res is not None:
                        coef, cov, _ = res
                        t = abs(coef[-1]) / np.sqrt(max(cov[-1, -1], 1e-300))
                        if t >= self.t_enter:
                            trials.append((t, c, res))
            if not trials:
                break
            # the most significant; of terms tied with it (s² is a curvature before s0 plus one after it when
            # s0 = 0) the first, the smooth one, not whichever rounding favours
            t_max = max(e[0] for e in trials)
            _, c, res = next(e for e in trials if e[0] >= t_max * (1.0 - 1e-9))
            cols, best = cols + [c], res
            placed = False
            if c in _KINK and not any(k in cols[:-1] for k in _KINK):
                # the first jump: put it in its place before judging further terms (a jump misplaced by
                # a few metres leaves a misfit that a curvature on the other side would take up)
                found = place(cols)
                if found is not None:
                    s0, best, s0_spread = found
                    A, placed = centred(s0) / scale, True
        if not placed and any(c in cols for c in _KINK):
            found = place(cols)
            if found is not None:
                s0, best, s0_spread = found
        # a term that entered while the jump was misplaced may not be needed once it is in place (a
        # curvature on both sides where the road is straight on one): the least significant goes while it
        # is below t_enter, and the jump is placed again
        while len(cols) > 2:
            coef, cov, _ = best
            t = np.abs(coef) / np.sqrt(np.maximum(np.diag(cov), 1e-300))
            k = 1 + int(np.argmin(t[1:]))
            base_of_across = cols[k] + 1 in cols and cols[k] + 1 in _ACROSS and cols[k] not in _ACROSS
            if t[k] >= self.t_enter or base_of_across:
                break
            trial = cols[:k] + cols[k + 1:]
            if any(c in trial for c in _KINK):
                found = place(trial)
                if found is None:
                    break
                s0, best, s0_spread = found
            else:
                res = self._ls(Phi / scale, L, starts, trial)
                if res is None:
                    break
                s0, best, s0_spread = 0.0, res, 0.0
            cols = trial
        # an inflection in the gap of data around the station: a cubic (curvature through zero at the
        # station, with or without a jump beside it) and a curvature that changes sign at s0 both bend the
        # two sides oppositely, and no position there tells them apart; the cubic may enter first, the
        # jump being judged at s0 = 0 before it is placed. The sign change placed in the gap replaces them
        # where its SSE is lower, four per-trajectory variances charged per parameter it adds (as the
        # place is judged; the jump's place is one)
        if shape is None and 5 in cols and 3 not in cols:
            trial = [c for c in cols if c != 5 and c not in _KINK] + [3]
            added = len(trial) + 1 - len(cols) - any(c in _KINK for c in cols)
            found = place(trial)
            if (found is not None and abs(found[0]) < np.min(np.abs(S))
                    and (found[1][2] @ found[1][2]) * (1.0 + 4.0 / n) ** added < best[2] @ best[2]):
                s0, best, s0_spread = found
                cols = trial
        # a bend's entry or exit: a curvature on one side of a place only, the station's side straight or
        # on the bend. Judged at s0 = 0 before it is placed, it looks less like a bend ending 20 m out than
        # a curvature everywhere does, and s² then entered with s³ and s⁴ beside it (a 300 m bend's exit:
        # 0.16° off, with a sigma of 0.02°). The one-sided curvature placed replaces such a shape of global
        # terms where its SSE is lower, four per-trajectory variances charged per parameter it adds (or
        # credited per parameter it saves; its place is one). Its shape is the slope and that curvature alone:
        # terms across the road go with the global ones, and the arcs' refits (`_one_sided_bend`) bend it
        # onto each lane's own circle instead
        if shape is None and not any(c in cols for c in _KINK) and any(
                c in cols for c in (1,) + _GLOBAL_HIGH):
            sides = [(f[1][2] @ f[1][2], side, f) for side in (8, 10) if (f := place([0, side])) is not None]
            if sides:
                sse, side, found = min(sides, key=lambda e: e[0])
                if sse * (1.0 + 4.0 / n) ** (3 - len(cols)) < best[2] @ best[2]:  # [0, side] and its place
                    s0, best, s0_spread = found
                    cols = [0, side]
        # a curvature on both sides of a jump (s² beside it) is the shape of one curvature before s0 and
        # another after it (the same fit); where one of those is not significant, the road is straight on
        # that side (a bend's entry or exit the stepwise entry took as s² and a sign change), and the
        # other is the one `_jump_design` bends onto an arc
        if shape is None and 1 in cols and any(c in (3, 8, 10) for c in cols) and not any(
                c in (2, 4, 9, 11) for c in cols):
            trial = [c for c in cols if c not in (1, 3, 8, 10)] + [8, 10]
            res = self._ls(centred(s0) / scale, L, starts, trial) if len(trial) == len(cols) else None
            if res is not None:
                coef, cov, _ = res
                t = np.abs(coef[-2:]) / np.sqrt(np.maximum(np.diag(cov)[-2:], 1e-300))
                if t.min() < self.t_enter:
                    side = trial[:-2] + [trial[-2 + int(np.argmax(t))]]
                    found = place(side)
                    if found is not None:
                        s0, best, s0_spread = found
                        cols = side
        coef_s, cov, r = best
        coef = np.zeros(Phi.shape[1])
        coef[cols] = coef_s / scale[cols]
        g = _slope_row(lbar_mid, s0, kappa)[cols] / scale[cols]
        slope = float(g @ coef_s)
        # few trajectories: a cluster-robust variance from n clusters is itself uncertain (Student's t of
        # n - p degrees of freedom at 95 % over the normal's 1.96)
        dof = max(n - len(cols), 1)
        small = float(_T95[min(dof, len(_T95)) - 1]) / 1.96
        sigma = float(np.hypot(small * np.sqrt(max(g @ cov @ g, 0.0)), s0_spread))
        return coef, slope, sigma, float(np.sqrt(np.mean(r * r))), s0, n, tuple(cols)

    @staticmethod
    def _ls(A, L, starts, cols):
        """(coef, cluster-robust covariance, residuals) of L on A[:, cols], or None if singular; starts : each
        trajectory's first row."""
        B = A[:, cols]
        n = starts.size
        M = B.T @ B
        if _ill_conditioned(M):
            return None
        Minv = np.linalg.inv(M)
        coef = Minv @ (B.T @ L)
        r = L - B @ coef
        # cluster-robust covariance: a driver's wander is correlated along the trajectory
        G = np.add.reduceat(B * r[:, None], starts, axis=0)
        cov = Minv @ (G.T @ G) @ Minv * (n / max(n - len(cols), 1))
        return coef, cov, r
