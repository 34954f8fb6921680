"""One simulation, several calibrators: every frame of a scenario fed to each (same scans, same truth), as
the calibrator comparison needs. Used by the pinned per-family results (test_calibrators.py)."""

from __future__ import annotations

import dataclasses
import math

from scipy.spatial.transform import Rotation

from calib import Scan, make_calibrator
from sim.config import Scenario
from sim.frames import geodesic_deg
from sim.loop.run import build_world, seeds, with_native_sensor
from sim.stress.cells import expand
from sim.stress.plan import load_plan
from sim.world.traffic import TrafficSim
from tools.cli import catalogue_dir, find_scenario


def shared_run(scenario: Scenario, calibrators: tuple[str, ...],
               settled_after_vehicles: int = 20) -> dict[str, dict]:
    """{name: {"err_deg", "yaw_err_deg", "unc_deg", "vehicles", "ready", "worst_settled_deg"}} after the
    scenario's last frame (yaw_err_deg: estimated minus true yaw, Z-Y-X Euler, degrees; worst_settled_deg:
    the largest error once `settled_after_vehicles` vehicles were fitted, what "converged within" that many
    judges)."""
    sc = with_native_sensor(scenario)
    world = build_world(sc, seeds(sc.seed))
    cals = {name: make_calibrator(name, **{"seed": sc.seed, **sc.calibrator.params}) for name in calibrators}
    period = 1.0 / sc.sensor.rate_hz
    last, worst = {}, {}
    try:
        with TrafficSim(sc, world.network, seed=sc.seed) as traffic:
            t0 = traffic.time_s
            before = after = traffic.states()
            for frame in range(math.floor(sc.duration_s * sc.sensor.rate_hz + 1e-9)):
                t_run = frame * period
                stamp = t0 + t_run
                if after.time_s <= stamp + 1e-9:
                    before = after
                while after.time_s < stamp + period - 1e-9:
                    after = traffic.step()
                    if after.time_s <= stamp + 1e-9:
                        before = after
                R_true = world.mount.R_road_sensor(t_run)
                f = world.lidar.scan(stamp, R_true, before, after)
                for name, cal in cals.items():
                    e = cal.update(Scan(points=f.points_sensor, time=f.time_s, stamp=t_run, ring=f.ring))
                    last[name] = (e, R_true)
                    if e.ready and e.vehicles_fitted >= settled_after_vehicles:
                        worst[name] = max(worst.get(name, 0.0), geodesic_deg(e.R, R_true))
    finally:
        world.lidar.close()
    return {name: {"err_deg": geodesic_deg(e.R, R), "yaw_err_deg": _yaw_deg(e.R) - _yaw_deg(R),
                   "unc_deg": e.uncertainty_deg, "vehicles": e.vehicles_fitted, "ready": e.ready,
                   "worst_settled_deg": worst.get(name, math.inf)}
            for name, (e, R) in last.items()}


def plan_cell(plan_name: str, want: dict, seed_index: int = 0):
    """The centreline cell of a shipped plan (scenarios/stress/<plan_name>.toml) with the values `want`, at
    the plan's seed_index-th seed."""
    plan = load_plan(catalogue_dir() / "stress" / f"{plan_name}.toml", find_base=find_scenario)
    want = {**want, "calibrator.name": "centreline"}
    (cell,) = [c for c in expand(plan) if all(c.values.get(k) == v for k, v in want.items())]
    return dataclasses.replace(cell.scenario, seed=plan.seeds[seed_index])


def _yaw_deg(R) -> float:
    return float(Rotation.from_matrix(R).as_euler("ZYX", degrees=True)[0])
