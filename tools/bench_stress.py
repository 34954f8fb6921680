"""`roadcal bench stress`: how a stress plan's wall time scales, each case against a baseline measured in
the same run on the same cells (`roadcal stress` end to end: validation done, then run_plan, fresh folders).

  workers — 4 cells (each its own simulation) with 2 local worker processes against 1 (in this process);
            ratio = wall(2) / wall(1), target <= 0.56 (>= 1.8x on 2 cores).
  ray     — the same 4 cells as Ray tasks on a local Ray of 2 CPUs against the local pool of 2 workers;
            ratio = wall(Ray) / wall(pool), target <= 1.1. Ray's own start (`ray.init`, as when a cluster
            is already up) is timed apart and reported, not charged.
  shared  — one cell compared across 2 calibrators on shared scans against the same cell with 1;
            ratio = wall(2 calibrators) / wall(1), target <= 1.3.
  shared-process — the same 2 calibrators each in its own process (calibrator.runs_in = "process", the
            default) against the same 1-calibrator baseline on a thread.

Cells: the default straight (OS1-64 1024x10, 1800 veh/h), recording off, --duration simulated seconds,
the calibrator on a thread (calibrator.runs_in = "thread") except in shared-process: the pool's scaling of
cells that each keep one core busy, as before the calibrator's own process became the default.

    python -m tools.bench_stress [--duration S] [--json]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

HEADLINE = "workers"
TARGETS = {"workers": 0.56, "ray": 1.1, "shared": 1.3, "shared-process": 1.3}


def _plan(duration_s: float, axes: dict, runs_in: str = "thread"):
    from sim.stress.cells import expand
    from sim.stress.plan import parse_plan
    from tools.cli import find_scenario

    data = {"name": "bench", "base": "straight", "seeds": [1], "axes": axes,
            "set": {"duration_s": duration_s, "output.rrd": False, "calibrator.runs_in": runs_in}}
    plan = parse_plan(data, "roadcal bench stress", find_base=find_scenario)
    return plan, expand(plan)


def _wall_s(plan, cells, **kw) -> float:
    """Wall time of run_plan into a fresh folder; every run must come back ok."""
    from sim.stress.suite import run_plan

    with tempfile.TemporaryDirectory(prefix="roadcal-bench-stress-") as tmp:
        t0 = time.perf_counter()
        result = run_plan(plan, cells, Path(tmp), progress=False, **kw)
        wall = time.perf_counter() - t0
    bad = [r for r in result.rows if r["status"] != "ok"]
    if bad:
        raise RuntimeError(f"bench stress: a cell did not finish: {bad[0]['status']} {bad[0]['error']}")
    return wall


def bench(duration_s: float) -> list[dict]:
    import ray

    four = _plan(duration_s, {"mount.height_m": [5.0, 6.0, 7.0, 8.0]})
    one_w = _wall_s(*four, workers=1)
    two_w = _wall_s(*four, workers=2)
    t0 = time.perf_counter()
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    init_s = time.perf_counter() - t0
    try:
        on_ray = _wall_s(*four, workers=2, use_ray=True)  # run_ray uses the Ray already started
    finally:
        ray.shutdown()
    one_cal = _wall_s(*_plan(duration_s, {"calibrator.name": ["centreline"]}), workers=1)
    two_cal = _wall_s(*_plan(duration_s, {"calibrator.name": ["centreline", "wen2023"]}), workers=1)
    two_proc = _wall_s(*_plan(duration_s, {"calibrator.name": ["centreline", "wen2023"]}, "process"), workers=1)
    r = lambda x: round(x, 3)
    return [
        {"case": "workers", "what": "4 cells, 2 worker processes vs 1", "wall_s": r(two_w), "baseline_s": r(one_w),
         "ratio": r(two_w / one_w), "target": TARGETS["workers"]},
        {"case": "ray", "what": "4 cells, local Ray (2 CPUs) vs local pool (2 workers)", "wall_s": r(on_ray),
         "baseline_s": r(two_w), "ratio": r(on_ray / two_w), "target": TARGETS["ray"], "ray_init_s": r(init_s),
         "ratio_with_init": r((on_ray + init_s) / two_w)},
        {"case": "shared", "what": "1 cell, 2 calibrators on shared scans vs 1 calibrator", "wall_s": r(two_cal),
         "baseline_s": r(one_cal), "ratio": r(two_cal / one_cal), "target": TARGETS["shared"]},
        {"case": "shared-process", "what": "the same, each calibrator in its own process", "wall_s": r(two_proc),
         "baseline_s": r(one_cal), "ratio": r(two_proc / one_cal), "target": TARGETS["shared-process"]},
    ]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="roadcal bench stress", description=__doc__.split("\n")[0])
    parser.add_argument("--duration", type=float, default=40.0, help="simulated seconds per cell")
    parser.add_argument("--frames", type=int, help="frames per cell instead (at 10 Hz): --frames 400 is --duration 40")
    parser.add_argument("--json", action="store_true", help="print one JSON object of the figures")
    args = parser.parse_args(argv)
    cases = bench(args.frames / 10.0 if args.frames else args.duration)
    head = next(c for c in cases if c["case"] == HEADLINE)
    if args.json:
        print(json.dumps({"bench": "stress", "case": HEADLINE, "ratio": head["ratio"], "cases": cases}))
        return 0
    for c in cases:
        print(f"{c['what']:58s} {c['wall_s']:7.2f} s vs {c['baseline_s']:7.2f} s  ratio {c['ratio']:.3f} "
              f"(target <= {c['target']})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
