"""The `centreline` calibrator (roadcal's default): the shared stages (calib.frontend), then one road
model of all accepted trajectories (calib.roadmodel) instead of the paper's mean of directions.

X is the tangent, at the sensor's station, of a smooth centreline fitted jointly to the trajectories
(interpolated across the blind zone under the sensor); trajectories that do not follow it (lane changes,
turns, other movements) are left out; each vehicle's near side is measured across the model's heading at
it (on a bend a vehicle is turned against X). Until the model has three trajectories, and a fit as
certain as the directions' gate that they do not contradict (`_adopted`), X comes from per-vehicle
tangents (a circle in the road plane on a bend, the line on a straight) gated against the estimate, in
generations (directions tracked with a coarser X are superseded). Mount changes restart the
state: a ground-normal jump, or a run of per-vehicle direction residuals of one sign that agree and that
no straight drive before them showed (the sensor turned about the road normal; the directions are
reseeded from those votes). A moved static scene alone only
relearns the background and drops the live tracks (calib.frontend), keeping the road model.
"""

from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np

from calib.api import Estimate, Scan
from calib.directions import DirectionStats, angle_deg, track_direction
from calib.frame import cross3, euler_rpy_deg, road_frame
from calib.frontend import Frontend
from calib.params import CentrelineParams
from calib.roadmodel import RoadModel
from calib.roadsurface import RoadSurface

MOUNT_CHANGE = "mount change detected"
SPREAD_GROWTH = 0.25  # the tangent spread is measured again when the fit's trajectories grew by this fraction
SPREAD_EVERY_S = 10.0  # [s] or this long after it was last measured
FIT_GROWTH = 0.05  # the road model is refitted once this fraction of its trajectories (at least one) is new
MOVEMENT_DEG = 10.0  # [deg] straight drives this close in direction are one movement (bootstrap)
# a moving straight track this long shows its movement's line (`_nearest_movement`) even when too short to fit:
# a signal's red breaks the approach beside a junction's corner into 8-18 m pieces while the crossing road
# flows, 2-3 m farther out
LINE_SPAN_M = 8.0
NEARER_M = 1.0  # [m] one movement passes nearer the sensor than another by more than this
# [deg] a drive this far in direction from the nearest movement is another road's (a junction's crossing road
# runs at 60-90°); nearer in direction it may be the same road's further along a bend, whose pieces' lines
# pass the sensor wherever their chords point (16° apart at a 300 m bend's exit)
CROSSING_DEG = 30.0
PATH_POINTS = 16  # positions kept per straight drive, for the model's prediction of its line (_disagreement_deg)
STRAIGHT_MAX_CURVED = 0.2  # share of recent tracks that may curve (lane changes) on a straight road
# rain (or fog) shortens every return's reach, and with it every track: a track need span only this share of
# what the longest recent moving tracks span (their top decile) where that is less than min_track_span_m (the
# upper quartile dipped to 12 m early on an S-curve, whose first tracks are cut short by the view)
SPAN_SHARE = 0.8
SPAN_TRACKS = 8  # moving tracks seen before their spans are judged
# the vehicles' directions contradict a road fit grossly beyond this many times what both errors explain:
# such a fit is not adopted (`_adopted`), and the bound takes all of the disagreement (`_uncertainty_deg`)
GROSS_FACTOR = 3.0
GROSS_WORSE = 2.0  # a grossly contradicted refit replaces a contradicted fit only if not this much worse
HOLD_RATIO = 8.0  # a refit this many times less certain than the fit in use does not replace it (`_adopted`)
SURFACE_WINDOW_M = 30.0  # [m] along the road: the surface is a local model of the station's neighbourhood


class Centreline:
    """`make_calibrator("centreline", **params)`; see `CentrelineParams` for the keys."""

    def __init__(self, **params: Any) -> None:
        self.params = CentrelineParams.from_overrides(**params)
        self.name = "centreline-oracle" if self.params.oracle else "centreline"
        self.oracle = self.params.oracle  # the loop hands Scan.instance to oracle calibrators only
        self.reset()

    def reset(self) -> None:
        p = self.params
        self._front = Frontend(p)
        self._dirs = DirectionStats(p.min_vehicles, p.dir_gate_deg)
        # per entry of _dirs.recent: (straight, distance m, path): a straight drive's line distance from the
        # sensor's foot in the road plane, and its positions (thinned; None for a bend's circle tangent)
        self._straight: deque = deque(maxlen=self._dirs.keep_last)
        # (direction, distance m) of recent moving straight tracks, fitted or not (`_nearest_movement`)
        self._lines: deque = deque(maxlen=self._dirs.keep_last)
        self._road = RoadModel(p.road_max_tracks, window_m=p.road_window_m, reject_m=p.road_reject_m,
                               min_gen_tracks=p.road_min_gen_tracks)
        self._fit = None
        self._candidate = None  # the last refit's fit where none was adopted (None without one: `_uncertainty_deg`)
        self._lane_m: float | None = None  # lateral offset of the reference lane's centre from the fit, m
        self._band: tuple[float, float] | None = None  # the road surface's lateral band (RoadModel.surface_band)
        self._spread = (0.0, 0.0)  # the road model's tangent spread (RoadModel.tangent_spread_deg), degrees
        self._disagree = (None, 0.0)  # (key, degrees) of _disagreement_deg
        self._spread_at = (-np.inf, 0)  # (scan stamp s, fitted trajectories) when it was measured
        self._unfitted = 0  # trajectories the road model took since its last fit
        self._fitted = 0
        self._surface = RoadSurface(seed=p.seed)
        self._gen_stamps: list[float] = []  # when the road model reached generation 1, 2 (see _track_gen)
        self._was_trusted = False  # a fit has rested on road_min_gen_tracks trajectories since the restart
        self._trajectories: deque = deque(maxlen=5)
        self._bends: deque = deque(maxlen=15)  # curvature sign of recent tracks (0 = straight)
        # [m] spans of recent moving tracks (`_min_span_m`); kept through a restart: a knock leaves the reach
        self._spans: deque = deque(maxlen=30)
        self._R = np.eye(3)
        self._has_estimate = False

    @property
    def dropped_total(self) -> int:
        return self._front.dropped_total

    def _mount_changed(self) -> None:
        self._front.mount_changed(ground_too=False)
        self._restart()

    def _restart(self, keep_lines: bool = False) -> None:
        """Start the road's estimate again; the movements seen stay only where the sensor did not move."""
        if not keep_lines:
            self._lines.clear()
        self._dirs.reset()
        self._straight.clear()
        self._bends.clear()
        self._road.reset()
        self._fit = None
        self._candidate = None
        self._lane_m = None
        self._band = None
        self._spread = (0.0, 0.0)
        self._spread_at = (-np.inf, 0)
        self._unfitted = 0
        self._fitted = 0
        self._surface.reset()
        self._gen_stamps = []
        self._was_trusted = False

    def _follows_road(self, positions: np.ndarray) -> bool:
        """The trajectory (m, 3) keeps its offset from the road model's shape like the model's own
        trajectories do: then the sensor did not turn (scattered per-vehicle tangents on a bend are no bump;
        a turned sensor moves every new trajectory off the shape)."""
        if not self._trusted():
            return False
        f = self._fit
        s = positions @ f.x
        m = np.abs(s) <= f.window_m
        if np.count_nonzero(m) < 4 or np.ptp(s[m]) < 10.0:
            return True  # too short to say: a mount change needs a trajectory that shows it
        off = f.offset(positions[m])
        return bool(np.std(off) <= max(self.params.road_reject_m, 3.0 * f.residual_m))

    def _trusted(self) -> bool:
        """The road model's shape rests on enough trajectories to steer the tracked points (or did: a
        newer generation's first fits rest on fewer, and refine the shape they were tracked with)."""
        return self._fit is not None and self._was_trusted

    def _track_gen(self, born_s: float) -> int:
        """Road-model generation a track was tracked with (born at born_s, scan stamp seconds)."""
        return sum(1 for t in self._gen_stamps if t <= born_s)

    def _spread_due(self, stamp: float) -> bool:
        """The tangent spread is measured again once the fit rests on SPREAD_GROWTH more trajectories than
        when it was last measured, or SPREAD_EVERY_S later: with few vehicles on every one (where it moves
        most), in dense traffic not on each of the dozens a minute (it cost as much as the rest of the
        calibrator)."""
        t, n = self._spread_at
        return self._fit.tracks >= (1.0 + SPREAD_GROWTH) * n or stamp - t >= SPREAD_EVERY_S

    def _x(self) -> np.ndarray | None:
        """The current travel direction: the road model's tangent, else the per-vehicle statistics."""
        return self._fit.tangent if self._fit is not None else self._dirs.mean()

    def update(self, scan: Scan) -> Estimate:
        """One frame in, the current estimate out."""
        # each vehicle's near side across the road model's heading at it, from the first fit on: on a bend
        # a vehicle turned by s/R against X shows its near corner as the extreme, |s|/R times half its
        # length off its side (0.5 m at 45 m on a 200 m bend), and the lanes' shapes bend with it
        heading = self._fit.heading if self._fit is not None and self.params.own_heading else None
        # a straight-line model, and straight drives but for lane changes: every vehicle runs along X, and
        # the tracked near side's band may narrow (on a bend a vehicle turned against X shows its corner)
        straight = (self._fit is not None and self._fit.columns == (0,) and len(self._bends) >= 3
                    and np.count_nonzero(self._bends) <= STRAIGHT_MAX_CURVED * len(self._bends))
        fr = self._front.step(scan, self._x(), self._dirs.next_generation(), heading, straight)
        events = list(fr.events)
        if fr.ground_jumped:
            events.append(MOUNT_CHANGE)
            self._restart()
        for trk in fr.finished:
            self._unfitted += self._finish_vehicle(trk, events)
        ground = self._front.ground
        # refitted on every new trajectory while there are few, on every FIT_GROWTH of them in dense traffic
        # (a fit of a hundred trajectories costs tens of milliseconds, and one more moves it little)
        due = self._unfitted >= max(1.0, FIT_GROWTH * len(self._road.tracks))
        if due and ground.normal is not None and len(self._road.tracks) >= self.params.min_vehicles:
            self._unfitted = 0
            x0 = self._front.in_plane(self._x())
            new = self._road.fit(x0, ground.normal)
            self._fit = self._adopted(new, ground.normal)
            self._candidate = new if self._fit is None else None
            if self._fit is not None and self._fit.tracks >= self.params.road_min_gen_tracks:
                self._was_trusted = True
            # (only a new fit or a new trajectory moves them: not recomputed per frame)
            self._lane_m = None if self._fit is None else self._road.reference_offset_m(self._fit)
            self._band = None if self._fit is None else self._road.surface_band(self._fit)
            if self._fit is None:
                self._spread = (0.0, 0.0)
            elif self._spread_due(fr.stamp):  # seven refits: not on every vehicle once there are many
                self._spread = self._road.tangent_spread_deg(self._fit, ground.normal)
                self._spread_at = (fr.stamp, self._fit.tracks)
            # generations: 1 once a fit exists (tracked points then follow its shape), 2 once a fit rests
            # on generation-1 tracks; older tracks' points are superseded (RoadModel.fit)
            if self.params.own_heading and self._trusted() and len(self._gen_stamps) < 2 and (
                    not self._gen_stamps or self._road.count_gen(1) >= self.params.road_min_gen_tracks):
                self._gen_stamps.append(fr.stamp)
        if fr.ground_points is not None and self._fit is not None and ground.normal is not None:
            self._surface.add(fr.ground_points, self._fit, ground.normal, ground.d,
                              self._band, SURFACE_WINDOW_M)
        return self._estimate(fr, events)

    def _min_span_m(self) -> float:
        """The span a fitted track needs: min_track_span_m, or SPAN_SHARE of what the longest recent moving
        tracks span where the sensor's reach is shorter (heavy rain: returns end at ~32 m, tracks span 8-10 m)."""
        if len(self._spans) < SPAN_TRACKS:
            return self.params.min_track_span_m
        return min(self.params.min_track_span_m, SPAN_SHARE * float(np.percentile(self._spans, 90)))

    def _finish_vehicle(self, trk, events: list[str]) -> bool:
        """Per-vehicle direction and road-model input of one finished track; True when the model took it."""
        p = self.params
        normal = self._front.ground.normal
        vd = track_direction(trk.positions, trk.times, normal)
        # how far its line passes from the sensor: which road it is on (`_nearest_movement`)
        distance_m = None if vd is None or normal is None else _line_distance_m(trk.positions, vd.direction, normal)
        if vd is not None and vd.speed_mps >= p.min_speed_mps:
            self._spans.append(vd.span_m)
            if (distance_m is not None and vd.span_m >= LINE_SPAN_M and vd.rms_m <= p.straightness_max_m
                    and trk.positions.shape[0] >= p.min_track_detections):
                self._lines.append((vd.direction, distance_m))
        if (vd is None or trk.positions.shape[0] < p.min_track_detections or vd.span_m < self._min_span_m()
                or vd.speed_mps < p.min_speed_mps):
            return False  # too short or stationary
        self._trajectories.append(trk.positions)
        x = self._x()
        added = False
        # the model takes near-side tracks (the bootstrap's nearest point slides over the vehicle's front)
        # that run along the road, either way; it judges their shape itself
        smooth = min(vd.rms_m, vd.curve_rms_m) <= p.road_track_rms_m  # a lane change is neither line nor arc
        if (trk.mode == "near_side" and x is not None and smooth
                and abs(vd.direction @ x) >= np.cos(np.radians(p.road_max_angle_deg))):
            self._road.add(trk.positions, trk.times, self._track_gen(float(trk.times[0])))
            self._fitted += 1
            added = True
        # the road bends when most recent vehicles drive curved paths (an S-bend gives both signs); a
        # curved track among straight ones is a lane change, not a bend
        bend = int(np.sign(vd.bend_sign)) if vd.curved else 0
        self._bends.append(bend)
        votes = np.array(self._bends)
        bending = bool(np.count_nonzero(votes) >= max(3, 0.6 * votes.size))  # most recent vehicles curve
        road_bends = bend != 0 and bending
        if road_bends and vd.curve_rms_m <= p.straightness_max_m:
            direction = vd.tangent  # a smooth bend: its tangent at the sensor's station
        elif vd.rms_m <= p.straightness_max_m:
            direction = vd.direction  # a straight drive
        else:
            return added  # neither (a lane change): its direction is not the road's
        # (not on a bend: its pieces turn with it)
        if not (self._trusted() or bending) and self._beyond_nearest(direction, distance_m):
            return added  # another road than the one the sensor is beside
        self._dirs.add(vd, trk.gen, normal, direction)
        line = direction is vd.direction
        path = trk.positions[np.unique(np.linspace(0, len(trk.positions) - 1, PATH_POINTS).round().astype(int))
                             ] if line else None
        self._straight.append((line, distance_m, path))
        if line and not self._trusted() and self._adopt_main_movement(bending):
            return False
        # a run of same-sign residuals beyond bump_dir_deg: the sensor turned about the road normal. Only
        # straight drives vote: the chords and circle tangents of curved tracks on a bend's entry or exit
        # all miss the station's tangent the same way, like a turned sensor; and a knock turns the mount
        # by degrees, not like the crossing road's straight drives at a junction (bump_max_deg)
        if self._dirs.count >= p.min_vehicles:
            last = list(self._dirs.recent)[-p.bump_window:]
            straight = list(self._straight)[-len(last):]
            res = np.array([e[2] if e[2] is not None and ok else 0.0 for e, (ok, *_) in zip(last, straight)])
            for sign in (1.0, -1.0):
                voting = [k for k, r in enumerate(res) if p.bump_dir_deg < sign * r <= p.bump_max_deg]
                votes = [last[k] for k in voting]
                vote_res = np.array([e[2] for e in votes])
                # a turned sensor shifts every vehicle alike; scattered residuals are the road's doing
                agree = vote_res.size and np.std(vote_res) <= 0.3 * abs(np.mean(vote_res))
                if (len(votes) >= p.bump_votes and agree and not self._follows_road(trk.positions)
                        and not self._seen_before(votes, len(last), normal)):
                    events.append(MOUNT_CHANGE)
                    self._mount_changed()
                    self._dirs.reseed(votes)
                    self._straight.extend([straight[k] for k in voting])
                    return False
        return added

    def _seen_before(self, votes: list, window: int, normal: np.ndarray) -> bool:
        """With a road model: a straight drive older than the last `window` already ran the voters' way
        (its angle from the current X, like theirs now, within their agreement band): the same road seen
        again, not a turned sensor. The straight drives of a bend's exit miss the station's tangent by its
        turn (3.6 deg 19 m before the end of a 300 m bend) from the first one on; a knock turns the drives
        after it only. (Without a model the statistics are all there is, and drives that agree outvote a
        bootstrap a stray pulled off.)"""
        if self._fit is None:
            return False
        now_deg = float(np.mean([self._dirs.residual_deg(e[0], normal) for e in votes]))
        band = max(0.3 * abs(now_deg), self.params.bump_dir_deg)
        older = [e for e, st in list(zip(self._dirs.recent, self._straight))[:-window] if st[0]]
        return any(abs(self._dirs.residual_deg(e[0], normal) - now_deg) <= band for e in older)

    def _nearest_movement(self) -> tuple[np.ndarray, float] | None:
        """(direction, distance m) of the recent straight track nearest the sensor that another one runs
        alike with (directions folded: both senses of one road are one movement; a stray is none): the road
        the sensor is mounted beside. None before two tracks agree."""
        if len(self._lines) < 2:
            return None
        d = np.array([e[0] for e in self._lines])
        dist = np.array([e[1] for e in self._lines])
        movement = (np.abs(d @ d.T) >= np.cos(np.radians(MOVEMENT_DEG))).sum(axis=1) >= 2
        if not movement.any():
            return None
        k = int(np.flatnonzero(movement)[np.argmin(dist[movement])])
        return d[k], float(dist[k])

    def _beyond_nearest(self, direction: np.ndarray, distance_m: float) -> bool:
        """The drive (direction, distance of its line from the sensor) crosses the nearest movement (by more
        than CROSSING_DEG) and passes farther out: at a junction's corner the crossing road, not the approach
        beside it."""
        nearest = self._nearest_movement()
        return (nearest is not None and abs(direction @ nearest[0]) < np.cos(np.radians(CROSSING_DEG))
                and nearest[1] < distance_m - NEARER_M)

    def _adopt_main_movement(self, bending: bool) -> bool:
        """While the road model is not trusted: when the nearest movement (`_nearest_movement`: the road
        the sensor is mounted beside; at a junction the first vehicles may all be crossing traffic, farther
        out) is another one than the current X, start again from its straight drives. Not on a bend
        (`bending`: most recent vehicles curve) whose road model holds its trajectories (residual within
        road_reject_m): straight-looking drives over a bend are its chords, not another road. True if it
        did."""
        if bending and self._fit is not None and self._fit.residual_m <= self.params.road_reject_m:
            return False
        kept = [(e, st) for e, st in zip(self._dirs.recent, self._straight) if st[0]]
        nearest = self._nearest_movement()
        x = self._x()
        if len(kept) < 3 or nearest is None or x is None:
            return False
        cos = np.cos(np.radians(MOVEMENT_DEG))
        if abs(nearest[0] @ x) >= cos:
            return False
        chosen = [(e, st) for e, st in kept if abs(e[0] @ nearest[0]) >= cos]
        # a few strays agree too: the nearest movement replaces X only once it is seen as often as X's own
        # drives, but for those of a road crossing it farther out (another road's, `_beyond_nearest`)
        crossing = abs(nearest[0] @ x) < np.cos(np.radians(CROSSING_DEG))
        along_x = sum(1 for e, st in kept if abs(e[0] @ x) >= cos
                      and not (crossing and st[1] > nearest[1] + NEARER_M))
        if not chosen or along_x > len(chosen):
            return False
        if _spread_deg([e[0] for e, _ in chosen], nearest[0], self._front.ground.normal) > self.params.dir_gate_deg:
            return False  # chords of a bend (at an S-curve's inflection they scatter by 8°), not a road's drives
        self._restart(keep_lines=True)
        self._dirs.reseed([e for e, _ in chosen])
        self._straight.extend([st for _, st in chosen])
        return True

    def _adopted(self, new, normal: np.ndarray):
        """The fit X comes from after a refit (new, or None where the model had none): the new one, except
        - a first fit whose own sigma exceeds the gate the directions are held to (dir_gate_deg): a line
          through a few tracks on both sides of a tight bend misses its arcs by metres, and steering the
          tracked points by it locked a 100 m bend's entry 7° off;
        - a fit the vehicles' own directions contradict grossly (`_gross`) where they did not contradict
          the last one (or there was none), or GROSS_WORSE times more: a few tracks seen on one side of a
          tight bend fit a line turned by its curve (15-20° on a 100 m bend), with a sigma of half a degree;
          at an S-curve's inflection, where every fit is contradicted by 1.3-2° (the drives are chords), a
          last refit by 8.1° against 2.0° ended a run 5.9° off;
        - a refit HOLD_RATIO times less certain than the fit in use, which the directions do not
          contradict: it says less than that fit knew. Refits on nearly the same trajectories took a
          spurious term (a 1500 m bend's curvature ending 30-40 m out: sigma 0.25° against 0.002-0.03°,
          the tangent 0.2° off for a few vehicles) or rested on fewer of them (a newer generation's first
          tens: 0.35° against 0.024°); over 60 s runs the estimate then left the 0.1° band long after it
          had converged;
        - a refit whose own sigma exceeds dir_gate_deg, as for a first fit (where the fit in use is itself
          contradicted, a refit at a 200 m S-curve's inflection came with a sigma of 143° and 70° off)."""
        if new is None:
            return self._fit
        if self._fit is None:
            return None if new.sigma_deg() > self.params.dir_gate_deg or self._gross(new, normal) else new
        in_use_gross = self._gross(self._fit, normal)
        if self._gross(new, normal) and (not in_use_gross or self._disagreement_deg(normal, new)
                                         > GROSS_WORSE * self._disagreement_deg(normal)):
            return self._fit
        if new.sigma_deg() > HOLD_RATIO * self._fit.sigma_deg() and not in_use_gross:
            return self._fit
        if new.sigma_deg() > self.params.dir_gate_deg:
            return self._fit
        return new

    def _gross(self, fit, normal: np.ndarray) -> bool:
        """The vehicles' directions disagree with the fit beyond GROSS_FACTOR times what both errors explain
        (the test `_uncertainty_deg` bounds a grossly wrong model by)."""
        dirs_se = self._dirs.spread_deg()
        return self._disagreement_deg(normal, fit) > GROSS_FACTOR * np.hypot(fit.sigma_deg(), dirs_se)

    def _disagreement_deg(self, normal: np.ndarray, fit=None) -> float:
        """How far the vehicles' own directions are from what the road model says they should be, degrees:
        the weighted mean of the signed angles (about the road normal) between each recent direction of the
        statistics and the model's prediction of it: the line through the model's shape over that drive's
        positions for a straight drive (a drive across a bend's exit is the chord of its curve, not the
        station's tangent), the tangent at the station for a bend's circle tangent. Cached per fit and
        direction count."""
        f = self._fit if fit is None else fit
        key = (f, self._dirs.fitted, self._dirs.outliers)  # (the fit itself: an id could be reused)
        old = self._disagree[0]
        if old is not None and old[0] is key[0] and old[1:] == key[1:]:
            return self._disagree[1]
        gen = self._dirs.selected_generation()
        num = den = 0.0
        for e, (_, _, path) in zip(self._dirs.recent, self._straight):
            d, w, _, g, accepted = e
            if not accepted or g < gen:
                continue
            if path is None:
                pred = f.tangent
            else:
                s = np.clip(path @ f.x, -f.window_m, f.window_m)
                model_l = path @ f.y - f.offset(path)  # the model's lateral position at each s
                ds = s - s.mean()
                if ds @ ds <= 0.0:
                    continue
                pred = f.x + float(ds @ (model_l - model_l.mean()) / (ds @ ds)) * f.y
                pred /= np.linalg.norm(pred)
            pred = pred if pred @ d >= 0 else -pred
            num += w * float(np.arctan2(cross3(pred, d) @ normal, pred @ d))
            den += w
        out = float(np.degrees(abs(num / den))) if den > 0 else 0.0
        self._disagree = (key, out)
        return out

    def _uncertainty_deg(self, normal: np.ndarray, on_surface: bool) -> float:
        """The error bound of the estimate, degrees: the in-plane (yaw) and tilt parts added in quadrature,
        each from what the calibrator itself sees (calibrated on the shipped stress plans: the error stays
        below it in about 90 % of cells).

        X: the road model's own standard error and misfit, how far its tangent turns when the window is
        scaled or a fifth of the trajectories is left out (RoadModel.tangent_spread_deg: the blind zone on a
        bend's entry or exit, few or influential vehicles), and how far the vehicles' own directions are
        from the model's prediction of them (`_disagreement_deg`: independent evidence, since a model locked
        onto the wrong shape mispredicts the vehicles' own lines), less in quadrature what the directions'
        own standard error explains of it; where that disagreement is more than three times what both their
        errors explain, the bound is all of it plus two of the statistics' standard errors; before a road
        model, the statistics' standard error, or where the road model's last fit was not adopted, its
        disagreement with them or its tangent's difference from X plus its own sigma, whichever is more,
        plus two of the statistics' standard errors.
        Z: the surface's standard error at the reference lane; where the RANSAC plane lies within three
        standard errors of the surface either could be the road's, so their difference counts too. A plane
        alone pins its normal no better than its inlier band over the distance it is fitted to."""
        p = self.params
        g = self._front.ground.normal
        if self._fit is None:
            yaw_deg = self._dirs.spread_deg()
            cand = self._candidate
            if cand is not None:
                # a road fit that was not adopted (contradicted by the directions, or less certain than
                # their gate) may still be the right one: at an S-curve's inflection the drives are chords,
                # 3-7° off the tangent a fit got within 0.3° of, and X, from them, may be off by all of the
                # disagreement, or by the fit's tangent's difference from X and its own sigma
                turn_deg = angle_deg(self._front.in_plane(self._x()), self._front.in_plane(cand.tangent))
                yaw_deg = max(yaw_deg, max(self._disagreement_deg(normal, cand), turn_deg + cand.sigma_deg())
                              + 2.0 * yaw_deg)
        else:
            disagree_deg = self._disagreement_deg(normal)
            own_deg = float(np.sqrt(self._fit.sigma_deg() ** 2 + self._spread[0] ** 2 + self._spread[1] ** 2))
            dirs_se_deg = self._dirs.spread_deg()
            # the directions' own standard error explains that much of the disagreement; the rest is the model's
            excess_deg = float(np.sqrt(max(disagree_deg**2 - dirs_se_deg**2, 0.0)))
            yaw_deg = float(np.hypot(own_deg, excess_deg))
            if disagree_deg > GROSS_FACTOR * np.hypot(own_deg, dirs_se_deg):
                # far beyond what either's own error explains: one of them is grossly wrong (a model locked
                # onto the wrong shape), and the model may be off by the whole disagreement and more
                yaw_deg = max(yaw_deg, disagree_deg + 2.0 * dirs_se_deg)
        if on_surface:
            stat_deg = self._surface.normal_sigma_deg(self._lane_m * self._fit.y)
            plane_deg = angle_deg(normal, g) if g is not None else 0.0
            tilt_deg = float(np.hypot(stat_deg, plane_deg if plane_deg <= 3.0 * stat_deg else 0.0))
        else:
            tilt_deg = float(np.degrees(p.ransac_threshold_m / p.ground_max_range_m))
        return float(np.hypot(yaw_deg, tilt_deg))

    def _estimate(self, fr, events) -> Estimate:
        p = self.params
        x = self._x()
        ground = self._front.ground
        normal = ground.normal
        on_surface = self._lane_m is not None and self._surface.ready
        if on_surface:
            # the carriageway's own surface at the reference lane's station, not every plane the sensor sees
            normal = self._surface.normal_at(self._lane_m * self._fit.y)
        if x is not None and normal is not None:
            self._R = road_frame(x, normal, x_in_plane=True)  # the road's forward direction lies in its surface
            self._has_estimate = True
        ready = self._has_estimate and normal is not None and self._dirs.count >= p.min_vehicles
        if self._has_estimate:
            roll, pitch, yaw = euler_rpy_deg(self._R)
            unc = self._uncertainty_deg(normal, on_surface) if ready else 180.0
        else:
            roll = pitch = yaw = 0.0
            unc = 180.0
        diag = self._front.diagnostics(fr, events, self._trajectories, self._dirs.recent_directions())
        return Estimate(
            ready=bool(ready), R=self._R.copy(), roll_deg=roll, pitch_deg=pitch, yaw_deg=yaw,
            vehicles_fitted=int(max(self._fitted, self._dirs.fitted) if self._fit is not None else self._dirs.fitted), uncertainty_deg=unc, diagnostics=diag, name=self.name,
            oracle=p.oracle, stamp=fr.stamp,
        )


def _line_distance_m(positions: np.ndarray, direction: np.ndarray, normal: np.ndarray) -> float:
    """How far the line of a track's positions (m, 3) along `direction` passes from the sensor in the road
    plane (normal), metres: the median of the positions' distances across it."""
    along = positions - np.outer(positions @ normal, normal)
    return float(np.median(np.linalg.norm(along - np.outer(along @ direction, direction), axis=1)))


def _spread_deg(directions: list, reference: np.ndarray, normal: np.ndarray) -> float:
    """The range of the directions' (3,) signed angles from `reference` about `normal` (folded onto its
    sense), degrees: a road's straight drives agree within tenths of a degree (junctions' approaches:
    0.0-0.9 deg), a bend's chords do not."""
    if not directions:
        return 0.0
    d = np.array(directions)
    d *= np.sign(d @ reference)[:, None]
    return float(np.degrees(np.ptp(np.arcsin(np.clip(np.cross(reference, d) @ normal, -1.0, 1.0)))))
