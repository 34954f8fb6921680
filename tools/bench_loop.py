"""`roadcal bench loop`: the real-time factor of the whole closed loop against its raw stage costs.

The loop (SUMO + scan + calibrate + score, and recording when on) runs through `run_scenario`, exactly as
`roadcal run` does. The baseline, measured in the same process on the same scenario, is the sum of the raw
costs of the same stages:
  SUMO   — `libsumo.simulationStep()` alone for the same steps (no state read-out);
  cast   — one raw embreex `run(output=1)` of the frame's rays on one committed scene with every vehicle
           at its pose (the physical limit of the ray casting; the BVH build is not charged), the median of
           7 casts before the loop and 7 after;
  calib  — one numpy range-image comparison of the frame's points (tools/bench_calib.baseline_pass);
  record — (recording on only) the raw scan logged as one rerun Points3D per logged frame.
ratio = loop wall time / baseline; realtime_factor = simulated seconds / loop wall seconds;
raw_casts_per_frame = loop wall time per frame / the raw cast above (issue 10's yardstick, with its targets:
<= 0.5 recording off, <= 0.7 recording on). The loop runs --repeats times (3) per case; the median run is
reported and every run's wall time listed (loop_s_runs).

Cases: the default scenario (scenarios/straight.toml) and OS1-128 2048×10 with ~40 vehicles (a 3+3-lane
two-way road at 4000 veh/h per direction), each with recording off (the headline) and on.

    python -m tools.bench_loop [--duration S | --frames N] [--repeats N] [--json]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

HEADLINE = "os1-128 2048x10, ~40 vehicles, recording off"
RAW_CASTS_TARGET = {False: 0.5, True: 0.7}  # loop time per frame in raw casts, by recording on/off (issue 10)


def default_scenario(duration_s: float):
    from sim.config import load_scenario, with_overrides
    from tools.cli import catalogue_dir

    return with_overrides(load_scenario(catalogue_dir() / "straight.toml"), duration_s=duration_s)


def busy_scenario(duration_s: float):
    """The default scenario with an OS1-128 at 2048×10 over a 4+4-lane two-way road at 6000 veh/h per
    direction and 20 m/s: ~40 vehicles within the sensor's 120 m (the headline case of every bench)."""
    from sim.config import with_overrides

    return with_overrides(default_scenario(duration_s), **{
        "name": "straight-os1-128-busy", "sensor.model": "ouster-os1-128", "sensor.columns": 2048,
        "road.lanes": 4, "road.bidirectional": True, "road.speed_limit_mps": 20.0, "traffic.flow_veh_h": 6000.0})


def _scenarios(duration_s: float):
    return [("default scenario (os1-64 1024x10)", default_scenario(duration_s)),
            ("os1-128 2048x10, ~40 vehicles", busy_scenario(duration_s))]


def _raw_sumo_s(scenario, world) -> float:
    """libsumo.simulationStep() alone, for the run's steps."""
    import libsumo

    from sim.world.traffic import TrafficSim

    steps = round(scenario.duration_s / scenario.step_s)
    with TrafficSim(scenario, world.network, seed=scenario.seed):
        t0 = time.perf_counter()
        for _ in range(steps):
            libsumo.simulationStep()
        return time.perf_counter() - t0


def _raw_frame(scenario, world):
    """One busy frame: the scan, the raw scene (static + every vehicle at its pose, BVH built, not charged)
    and its rays; also the vehicle count."""
    from sim.world.traffic import TrafficSim
    from sim.world.vehicles import place_vehicles, vehicle_templates
    from tools.bench_raycast import raw_embree_scene

    with TrafficSim(scenario, world.network, seed=scenario.seed) as traffic:
        before = traffic.states()
        after = traffic.step()
    R = world.mount.R_road_sensor(0.0)
    frame = world.lidar.scan(after.time_s - scenario.step_s, R, before, after)
    scene, _ = raw_embree_scene(world.scene, place_vehicles(vehicle_templates(), after),
                                world.site.sensor_origin_world)
    dirs = world.lidar.ray_directions_local(R)
    origins = np.zeros_like(dirs)
    scene.run(origins[:1], dirs[:1], output=1)  # BVH build, not charged
    return frame, scene, origins, dirs, len(after)


def _raw_cast_samples_s(scene, origins, dirs, reps: int = 7) -> list[float]:
    """Times of `reps` raw casts of the frame's rays, seconds."""
    samples = []
    for _ in range(reps):
        t0 = time.perf_counter()
        scene.run(origins, dirs, output=1)
        samples.append(time.perf_counter() - t0)
    return samples


def _raw_calib_record_s(frame, columns: int, reps: int = 7) -> tuple[float, float]:
    """Median calib floor and rerun log of the frame, seconds."""
    import rerun as rr

    from tools.bench_calib import baseline_pass

    background = np.full((int(frame.ring.max()) + 1, columns), 200.0, np.float32)
    rec = rr.RecordingStream("roadcal-bench", send_properties=False)
    with tempfile.TemporaryDirectory() as tmp:
        rec.save(str(Path(tmp) / "raw.rrd"))
        calib, record = [], []
        for _ in range(reps):
            t1 = time.perf_counter()
            baseline_pass(frame.points_sensor, frame.ring, background)
            t2 = time.perf_counter()
            rec.log("scan", rr.Points3D(frame.points_sensor))
            calib.append(t2 - t1)
            record.append(time.perf_counter() - t2)
        rec.flush()
        rec.disconnect()
    return float(np.median(calib)), float(np.median(record))


def bench_case(name: str, scenario, rrd: bool, runs_in: str = "process", repeats: int = 3) -> dict:
    from sim.config import with_overrides
    from sim.loop.run import build_world, run_scenario, seeds

    scenario = with_overrides(scenario, **{"output.rrd": rrd, "calibrator.runs_in": runs_in})
    world = build_world(scenario, seeds(scenario.seed))
    sumo_s = _raw_sumo_s(scenario, world)
    frame, raw_scene, origins, dirs, vehicles = _raw_frame(scenario, world)
    world.lidar.close()
    cast_samples = _raw_cast_samples_s(raw_scene, origins, dirs)
    calib_s, record_s = _raw_calib_record_s(frame, world.lidar.columns)
    runs = []
    for _ in range(repeats):  # one run's time moves by ±15 % on this shared machine: the median run's
        with tempfile.TemporaryDirectory() as tmp:
            runs.append(run_scenario(scenario, Path(tmp), progress=False).summary)
    # the raw cast is timed before and after the loops: the machine's load may change during them
    cast_s = float(np.median(cast_samples + _raw_cast_samples_s(raw_scene, origins, dirs)))
    s = sorted(runs, key=lambda r: r["wall_s"])[len(runs) // 2]
    frames = s["frames"]
    logged = -(-frames // scenario.output.rrd_every_n_frames) if rrd else 0
    baseline_s = sumo_s + frames * (cast_s + calib_s) + logged * record_s
    return {"case": f"{name}, recording {'on' if rrd else 'off'}", "frames": frames, "rays": len(dirs),
            "calibrator_runs_in": runs_in,
            "vehicles_on_road": vehicles, "sim_s": s["sim_duration_s"], "loop_s": s["wall_s"],
            "loop_s_runs": [r["wall_s"] for r in runs],
            "realtime_factor": s["realtime_factor"], "stage_s": s["stage_wall_s"],
            "raw_cast_ms": round(cast_s * 1e3, 2),
            "raw_casts_per_frame": round(s["wall_s"] / max(frames, 1) / cast_s, 3),
            "raw_casts_target": RAW_CASTS_TARGET[rrd],
            "baseline_s": round(baseline_s, 3), "baseline_realtime_factor": round(s["sim_duration_s"] / baseline_s, 2),
            "ratio": round(s["wall_s"] / baseline_s, 3)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="roadcal bench loop", description=__doc__.split("\n")[0])
    parser.add_argument("--duration", type=float, default=20.0, help="simulated seconds per case")
    parser.add_argument("--frames", type=int, help="LiDAR frames per case instead of --duration (10 Hz), as "
                        "the other benches take it: `roadcal bench --json --frames 1` is a quick run of all")
    parser.add_argument("--json", action="store_true", help="print one JSON object of the figures")
    parser.add_argument("--repeats", type=int, default=3, help="loop runs per case; the median run is reported")
    parser.add_argument("--runs-in", choices=("thread", "process"), default="process",
                        help="where the calibrator works (calibrator.runs_in; default process)")
    args = parser.parse_args(argv)
    if args.frames is not None and args.frames < 1:
        parser.error(f"--frames {args.frames}: must be >= 1")
    if args.repeats < 1:
        parser.error(f"--repeats {args.repeats}: must be >= 1")
    duration_s = args.frames / 10.0 if args.frames is not None else args.duration  # both cases run at 10 Hz
    cases = [bench_case(name, scenario, rrd, args.runs_in, args.repeats) for name, scenario in _scenarios(duration_s)
             for rrd in (False, True)]
    head = next(c for c in cases if c["case"] == HEADLINE)
    if args.json:
        print(json.dumps({"bench": "loop", "case": HEADLINE, "ratio": head["ratio"],
                          "realtime_factor": head["realtime_factor"],
                          "raw_casts_per_frame": head["raw_casts_per_frame"], "cases": cases}))
        return 0
    print(f"{'case':55s} {'RTF':>7s} {'raw RTF':>8s} {'ratio':>6s} {'casts/frame':>11s} {'target':>6s}  stages [s]")
    for c in cases:
        stages = " ".join(f"{k} {v:.2f}" for k, v in c["stage_s"].items())
        print(f"{c['case']:55s} {c['realtime_factor']:7.2f} {c['baseline_realtime_factor']:8.2f} "
              f"{c['ratio']:6.2f} {c['raw_casts_per_frame']:11.3f} {c['raw_casts_target']:6.1f}  {stages}")
    print(f"headline ({HEADLINE}): {head['realtime_factor']:.1f}x real time, ratio {head['ratio']:.2f}, "
          f"{head['raw_casts_per_frame']:.3f} raw casts per frame (raw cast {head['raw_cast_ms']:.1f} ms; "
          "targets: <= 0.5 raw casts per frame recording off, <= 0.7 on)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
