"""Parameters of the calibrators: defaults in code, each with its allowed range, and strict validation of
user overrides (unknown key, wrong type or out-of-range value → `CalibConfigError`).

`Wen2023Params` holds the keys of the stages both calibrators share (background, detection, tracking,
RANSAC ground) and of the paper's direction statistics; `CentrelineParams` adds the road model's keys."""

from __future__ import annotations

import difflib
import math
from dataclasses import dataclass, field, fields, replace
from typing import Any

from calib.api import CalibConfigError


def _p(default: Any, lo: float | None = None, hi: float | None = None) -> Any:
    return field(default=default, metadata={"lo": lo, "hi": hi})


@dataclass(frozen=True)
class Wen2023Params:
    oracle: bool = _p(False)  # ablation: detections from Scan.instance instead of the background model
    seed: int = _p(0, 0, 2**63 - 1)  # RANSAC's numpy Generator seed
    # background / foreground
    background_frames: int = _p(20, 1, 10000)  # [frames] learned before detection starts
    background_margin_m: float = _p(0.3, 0.01, 10.0)  # [m] closer than the background by this → moving
    background_change_fraction: float = _p(0.05, 0.001, 1.0)  # share of points farther than the background → relearn
    azimuth_bins: int = _p(0, 0, 65536)  # columns of the range image; 0 = learned from the first frame
    min_range_m: float = _p(0.5, 0.0, 100.0)  # [m] nearer points (housing, pole) are ignored
    max_range_m: float = _p(150.0, 1.0, 2000.0)  # [m] farther points are ignored
    # detection
    cluster_voxel_m: float = _p(0.6, 0.05, 5.0)  # [m] voxel edge of the 26-connected clustering
    cluster_along_voxel_m: float = _p(2.5, 0.05, 20.0)  # [m] voxel length along the road once X is known
    cluster_min_points: int = _p(8, 1, 1000000)
    cluster_max_extent_m: float = _p(30.0, 0.5, 500.0)  # [m] larger clusters are not vehicles
    side_band_m: float = _p(0.0, 0.0, 2.0)  # [m] near side: median of the points this close to the extreme
    # tracking
    gate_chi2: float = _p(16.27, 0.1, 1000.0)  # Mahalanobis² gate (3 dof, 99.9 %)
    meas_sigma_m: float = _p(0.15, 0.001, 10.0)  # [m] tracked-point measurement noise
    accel_sigma_mps2: float = _p(4.0, 0.01, 100.0)  # [m/s²] white-noise acceleration of the CV model
    init_speed_sigma_mps: float = _p(25.0, 0.1, 300.0)  # [m/s] velocity prior of a new track
    max_misses: int = _p(3, 0, 1000)  # frames without a detection before a track ends
    min_hits: int = _p(3, 1, 100000)  # detections before a track is confirmed
    max_track_steps: int = _p(1500, 10, 1000000)  # history bound of one track (oldest dropped)
    near_side_curved: bool = _p(False)  # off-side measurements judged against a quadratic, not the track's line
    occlusion_cut: bool = _p(False)  # a tracked point at the edge of a nearer object's shadow is dropped
    # (calib.detection)
    near_side_turn: bool = _p(False)  # near side moved onto the vehicle's own heading (calib.tracking)
    # direction statistics
    min_track_span_m: float = _p(20.0, 0.1, 10000.0)  # [m] shorter (or stationary) tracks are not fitted
    min_track_detections: int = _p(5, 3, 100000)  # measurements a fitted track must have
    min_speed_mps: float = _p(2.0, 0.0, 200.0)  # [m/s]
    min_vehicles: int = _p(3, 1, 100000)  # fitted vehicles before `ready`
    # ground
    ransac_iterations: int = _p(100, 1, 100000)  # K
    ransac_threshold_m: float = _p(0.05, 0.001, 10.0)  # [m] inlier distance (tight: a kerb or shoulder 8 cm
    # below the road, within 0.1 m, tilted the plane by ~0.015 deg)
    ransac_points: int = _p(4000, 10, 10000000)  # background subsample per fit
    ground_every_n_frames: int = _p(5, 1, 100000)
    # [m] the ground fit's background points are nearer (or the nearest frontend.GROUND_MIN_POINTS)
    ground_max_range_m: float = _p(60.0, 1.0, 2000.0)
    max_tilt_deg: float = _p(45.0, 0.0, 89.0)  # [deg] steeper planes are never the road
    ground_jump_deg: float = _p(0.3, 0.01, 45.0)  # [deg] normal change that signals a mount change
    max_diag_points: int = _p(5000, 0, 10000000)

    @classmethod
    def from_overrides(cls, **overrides: Any):
        """Defaults with `overrides` applied; raises CalibConfigError on an unknown key or bad value."""
        spec = {f.name: f for f in fields(cls)}
        for key, value in overrides.items():
            if key not in spec:
                close = difflib.get_close_matches(key, list(spec), n=1)
                hint = f"did you mean 'calibrator.{close[0]}'?" if close else f"allowed: {', '.join(sorted(spec))}"
                raise CalibConfigError(f"calibrator.{key}: unknown parameter; {hint}")
            f = spec[key]
            lo, hi = f.metadata["lo"], f.metadata["hi"]
            kind = type(f.default)
            if kind is bool:
                ok = isinstance(value, bool)
                allowed = "true or false"
            elif kind is int:
                ok = isinstance(value, int) and not isinstance(value, bool) and lo <= value <= hi
                allowed = f"an integer in [{lo}, {hi}]"
            else:
                ok = (
                    isinstance(value, (int, float))
                    and not isinstance(value, bool)
                    and math.isfinite(value)
                    and lo <= value <= hi
                )
                allowed = f"a number in [{lo}, {hi}]"
            if not ok:
                raise CalibConfigError(f"calibrator.{key} = {value!r} is not allowed; expected {allowed}")
        params = replace(cls(), **{k: (float(v) if type(spec[k].default) is float else v)
                                   for k, v in overrides.items()})
        params._check()
        return params

    def _check(self) -> None:
        """Constraints between keys (one-line CalibConfigError)."""
        if self.min_range_m >= self.max_range_m:
            raise CalibConfigError(
                f"calibrator.min_range_m = {self.min_range_m} is not allowed; expected < max_range_m "
                f"({self.max_range_m})"
            )


@dataclass(frozen=True)
class CentrelineParams(Wen2023Params):
    """The shared stages' keys plus those of the road model (calib.centreline)."""

    side_band_m: float = _p(0.15, 0.0, 2.0)  # [m] (the paper's tracked point: the extreme, 0)
    near_side_curved: bool = _p(True)  # (bends: a line drops an arc's ends or middle)
    occlusion_cut: bool = _p(True)  # (a vehicle far up its lane shows what sticks out beside what is nearer)
    near_side_turn: bool = _p(True)  # (the road model's heading is degrees off at its window's ends early on)
    own_heading: bool = _p(True)  # near side across the road model's local direction (bends), not the overall X
    # (false: across X everywhere, as the paper's tracked point)
    straightness_max_m: float = _p(0.1, 0.001, 100.0)  # [m] RMS residual off the road model; lane changers fail it
    dir_gate_deg: float = _p(2.0, 0.01, 90.0)  # [deg] directions farther from the estimate are outliers
    # road model (calib.roadmodel)
    road_max_tracks: int = _p(120, 3, 100000)  # trajectories kept (the oldest dropped): bounded state
    road_window_m: float = _p(50.0, 5.0, 1000.0)  # [m] positions this far along the road from the station
    road_reject_m: float = _p(0.12, 0.005, 10.0)  # [m] RMS residual floor beyond which a trajectory is left out
    road_min_gen_tracks: int = _p(10, 3, 100000)  # tracks of a newer generation that supersede older ones
    road_track_rms_m: float = _p(0.25, 0.005, 100.0)  # [m] a track's own line or arc residual beyond: not the road's
    road_max_angle_deg: float = _p(30.0, 0.1, 90.0)  # [deg] tracks turned farther from X are other movements
    # adaptation (mount changes)
    bump_dir_deg: float = _p(0.5, 0.01, 45.0)  # [deg] direction residual that votes for a mount change
    bump_max_deg: float = _p(10.0, 0.01, 90.0)  # [deg] larger residuals are other movements, not a knock
    bump_window: int = _p(5, 2, 1000)  # last vehicles looked at
    bump_votes: int = _p(4, 1, 1000)  # of which this many, same sign, trigger a mount change

    def _check(self) -> None:
        super()._check()
        if self.bump_max_deg <= self.bump_dir_deg:
            raise CalibConfigError(
                f"calibrator.bump_max_deg = {self.bump_max_deg} is not allowed; expected > bump_dir_deg "
                f"({self.bump_dir_deg})"
            )
        if self.bump_votes > self.bump_window:
            raise CalibConfigError(
                f"calibrator.bump_votes = {self.bump_votes} is not allowed; expected <= bump_window "
                f"({self.bump_window})"
            )
