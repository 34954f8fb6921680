"""`roadcal bench raycast`: the project's per-frame LiDAR scan against a raw Embree cast of the same frame.

In one process, on the same scene and the same rays:
  (a) raw: one embreex `run(output=1)` of every ray of the frame on ONE committed scene holding road,
      terrain, clutter and all vehicles at their poses (built beforehand, not timed): the physical limit;
  (b) project: `Lidar.scan` with moving vehicles (poses per firing slice), range noise and intensity,
      the static background cached per sensor pose as in a run.
Scene: the default straight road (400 m, 3 lanes, terrain, clutter 0.5) from sim.world.network/sim.world.scene and the
vehicle meshes of sim.world.vehicles; 40 vehicles over ±120 m of the site at 25–33 m/s; the sensor mis-mounted by
(roll, pitch, yaw) = (0.8, -1.2, 2.5) deg as in scenarios/straight.toml. Times are medians of --frames runs,
raw and project alternating so that both see the same machine load; the OS1-128 scan on 1 and on 2 threads
alternates with the same raw cast, so `threads_2_over_1` (2-thread scan time over 1-thread) is one run's ratio.
Targets (issue 10): scan <= 0.25 raw casts; 2 threads faster than 1 (threads_2_over_1 < 1).

    python -m tools.bench_raycast [--frames N] [--json]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np


def _world(seed: int):
    """The default scenario's road, site and static scene (the bench's fixed world)."""
    from sim.config import Scenario
    from sim.world.network import build_network
    from sim.world.scene import build_static_scene
    from sim.world.site import mount_site

    scenario = Scenario(name="bench-raycast")
    network = build_network(scenario)
    site = mount_site(network, scenario.mount)
    scene = build_static_scene(network.net_path, scenario.road.environment, np.random.default_rng(seed),
                               focus_world=site.sensor_origin_world)
    return scenario, site, scene


def _traffic(site, n: int, seed: int, dt_s: float = 0.1):
    """Two SUMO-like snapshots dt_s apart: n vehicles on the 3 lanes, along the road frame's X."""
    from sim.world.types import VehicleStates
    from sim.world.vtypes import VTYPES

    rng = np.random.default_rng(seed)
    X, Y = site.road_frame.x_world, site.road_frame.y_world
    o = site.road_frame.origin_world
    kinds = rng.choice(["passenger", "truck", "bus", "motorcycle"], size=n, p=[0.7, 0.15, 0.05, 0.1])
    lane = rng.integers(0, 3, size=n)
    s = np.linspace(-120.0, 120.0, n) + rng.uniform(-2.0, 2.0, n)
    speed = rng.uniform(25.0, 33.0, n)
    heading = np.full(n, np.arctan2(X[1], X[0]))
    dims = np.array([[VTYPES[k].length_m, VTYPES[k].width_m, VTYPES[k].height_m] for k in kinds])

    def at(t: float) -> VehicleStates:
        centre = o + np.outer(s + speed * t, X) + np.outer(3.5 * lane, Y)
        return VehicleStates(time_s=t, ids=np.array([f"veh{i}" for i in range(n)]), vtype=kinds, vclass=kinds,
                             centre_world=centre, heading_rad=heading, slope_rad=np.zeros(n), speed_mps=speed,
                             length_m=dims[:, 0], width_m=dims[:, 1], height_m=dims[:, 2])

    return at(0.0), at(dt_s)


def _interleaved_median_s(fns, reps: int) -> list[float]:
    """Median times of functions run in turn (so all see the same machine load), seconds."""
    times = [[] for _ in fns]
    for _ in range(reps):
        for fn, ts in zip(fns, times, strict=True):
            t0 = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t0)
    return [float(np.median(ts)) for ts in times]


def raw_embree_scene(scene, vehicles_mesh, origin_world: np.ndarray):
    """ONE embreex scene of the static scene and every placed vehicle, in the sensor-local frame (world −
    origin_world): the baseline a raw cast runs on. Returns (scene, triangle count)."""
    from embreex import rtcore_scene as rtcs
    from embreex.mesh_construction import TriangleMesh

    verts = np.vstack([scene.vertices_world, vehicles_mesh.vertices]) - origin_world
    faces = np.vstack([scene.faces, vehicles_mesh.faces + len(scene.vertices_world)])
    raw = rtcs.EmbreeScene()
    TriangleMesh(raw, verts.astype(np.float32), faces.astype(np.int32))
    return raw, len(faces)


def bench_cases(name: str, model: str, columns: int, threads: tuple[int, ...], world, states, reps: int
                ) -> list[dict]:
    """One case per thread count: the scan on `threads[i]` threads against the same raw cast, all timed in
    turn in one loop."""
    from sim.config import SensorConfig
    from sim.frames import R_from_rpy_deg
    from sim.sensor.catalogue import get_sensor
    from sim.sensor.lidar import Lidar
    from sim.world.vehicles import place_vehicles, vehicle_templates

    _, site, scene = world
    s0, s1 = states
    R_road_sensor = R_from_rpy_deg(*MIS_MOUNT_RPY_DEG)
    templates = vehicle_templates()
    lidars = [Lidar(get_sensor(model), SensorConfig(model=model, columns=columns, rate_hz=10.0, range_noise_m=0.03,
                                                    threads=n), scene, templates, site.sensor_origin_world,
                    site.R_world_road, np.random.default_rng(1)) for n in threads]
    frame = lidars[0].scan(0.0, R_road_sensor, s0, s1)  # warm-up: casts and caches the static background
    for lidar in lidars[1:]:
        lidar.scan(0.0, R_road_sensor, s0, s1)
    # (a) the same rays on one committed scene: static + every vehicle at its pose (sensor-local frame)
    raw, n_triangles = raw_embree_scene(scene, place_vehicles(templates, s0), site.sensor_origin_world)
    dirs = lidars[0].ray_directions_local(R_road_sensor)
    origins = np.zeros_like(dirs)
    raw.run(origins[:1], dirs[:1], output=1)  # commit (BVH build) outside the timing
    t_raw, *t_projects = _interleaved_median_s(
        [lambda: raw.run(origins, dirs, output=1)]
        + [lambda lidar=lidar: lidar.scan(0.0, R_road_sensor, s0, s1) for lidar in lidars], reps)
    for lidar in lidars:
        lidar.close()
    rays = len(dirs)
    return [{"case": f"{name}, {n} thread{'s' if n > 1 else ''}", "rays": rays, "threads": n, "points": len(frame),
             "vehicle_points": int((frame.label == 4).sum()), "triangles": n_triangles,
             "raw_ms": round(t_raw * 1e3, 2), "project_ms": round(t_project * 1e3, 2),
             "raw_mrays_s": round(rays / t_raw / 1e6, 2), "project_mrays_s": round(rays / t_project / 1e6, 2),
             "ratio": round(t_project / t_raw, 3)} for n, t_project in zip(threads, t_projects, strict=True)]


MIS_MOUNT_RPY_DEG = (0.8, -1.2, 2.5)  # scenarios/straight.toml's mis-mount
HEADLINE = "os1-128 2048x10, 40 vehicles, 2 threads"
HEADLINE_1_THREAD = "os1-128 2048x10, 40 vehicles, 1 thread"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="roadcal bench raycast", description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=21, help="timed repetitions per case (median)")
    parser.add_argument("--json", action="store_true", help="print one JSON object of the figures")
    args = parser.parse_args(argv)

    world = _world(seed=42)
    states = _traffic(world[1], 40, seed=7)
    cases = [*bench_cases("os1-128 2048x10, 40 vehicles", "ouster-os1-128", 2048, (1, 2), world, states, args.frames),
             # (a frame of under 131,072 rays is cast on one thread whatever sensor.threads asks)
             *bench_cases("default scenario: os1-64 1024x10, 40 vehicles", "ouster-os1-64", 1024, (1,), world,
                          states, args.frames)]
    head = next(c for c in cases if c["case"] == HEADLINE)
    one = next(c for c in cases if c["case"] == HEADLINE_1_THREAD)
    threads_2_over_1 = round(head["project_ms"] / one["project_ms"], 3)
    scene_note = "sim.world.scene.build_static_scene (straight 400 m, 3 lanes, terrain, clutter 0.5) + sim.world.vehicles"
    if args.json:
        print(json.dumps({"bench": "raycast", "case": HEADLINE, "ratio": head["ratio"],
                          "threads_2_over_1": threads_2_over_1, "scene": scene_note, "cases": cases}))
        return 0
    print(f"raycast bench — scene: {scene_note}; {cases[0]['triangles']} triangles in the raw scene")
    print(f"{'case':58s} {'rays':>8s} {'raw Mrays/s':>12s} {'project Mrays/s':>16s} {'b/a':>6s}")
    for c in cases:
        print(f"{c['case']:58s} {c['rays']:8d} {c['raw_mrays_s']:12.2f} {c['project_mrays_s']:16.2f} "
              f"{c['ratio']:6.3f}   ({c['raw_ms']:.1f} ms vs {c['project_ms']:.1f} ms, "
              f"{c['vehicle_points']} vehicle points)")
    print(f"headline ({HEADLINE}): b/a = {head['ratio']:.3f} (target <= 0.25); 2 threads over 1: "
          f"{threads_2_over_1:.3f} (target < 1)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
