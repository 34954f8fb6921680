"""`roadcal bench soak`: resident memory over a long simulated run, which must level off.

The run is an ordinary `run_scenario` of the default scenario with a small sensor (VLP-16 at 5 Hz, 3616
columns: ~58k rays a frame) so that 30 simulated minutes (the default) take 1.5-3 minutes on 2 cores. A sampler thread
reads the process's resident set (/proc/self/statm) and the rows metrics.csv holds (flushed per frame), so
every sample has its simulated time. Figures:
  ratio            = RSS at the end / RSS at 5 simulated minutes (the baseline, measured in the same run);
  growth_mb_per_h  = the least-squares slope of RSS against simulated time after the first 5 minutes,
                     MB per simulated hour (target <= 5);
  rss_mb           = RSS at 5 min and at the end, MB.
Recording: off by default (`--rrd` turns it on: the recording then grows on disk, not in memory).

    python -m tools.bench_soak [--duration S] [--rrd] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

WARMUP_S = 300.0  # the first 5 simulated minutes: caches fill, SUMO's network fills with traffic
PAGE_MB = os.sysconf("SC_PAGE_SIZE") / 2**20


def child_pids(pid: int) -> set[int]:
    """The processes whose parent is `pid` (from /proc)."""
    kids = set()
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            if int(stat.read_text().rsplit(")", 1)[1].split()[1]) == pid:
                kids.add(int(stat.parent.name))
        except (OSError, IndexError, ValueError):
            continue
    return kids


def rss_mb() -> float:
    """Resident set size of this process and its children (the calibrator's worker process, where the
    calibrator keeps its state), MB; a child's pages of the shared scan blocks count twice (constant)."""
    total = 0.0
    for pid in ["self", *child_pids(os.getpid())]:
        try:
            with open(f"/proc/{pid}/statm") as f:
                total += int(f.read().split()[1]) * PAGE_MB
        except OSError:  # ended meanwhile
            continue
    return total


def soak_scenario(duration_s: float, rrd: bool):
    from sim.config import load_scenario, with_overrides
    from tools.cli import catalogue_dir

    return with_overrides(load_scenario(catalogue_dir() / "straight.toml"), **{
        "name": "soak", "duration_s": duration_s, "sensor.model": "velodyne-vlp16", "sensor.rate_hz": 5.0,
        "sensor.columns": 3616, "output.rrd": rrd, "output.rrd_every_n_frames": 50})


class Sampler(threading.Thread):
    """Every period_s: (simulated seconds done, RSS MB), the former from metrics.csv's row count."""

    def __init__(self, metrics: Path, rate_hz: float, period_s: float = 0.25) -> None:
        super().__init__(daemon=True)
        self.metrics, self.rate_hz, self.period_s = metrics, rate_hz, period_s
        self.samples: list[tuple[float, float]] = []
        self.done = threading.Event()

    def _frames(self) -> int:
        try:
            with open(self.metrics, "rb") as f:
                return max(sum(chunk.count(b"\n") for chunk in iter(lambda: f.read(1 << 16), b"")) - 1, 0)
        except FileNotFoundError:
            return 0

    def run(self) -> None:
        while not self.done.wait(self.period_s):
            self.samples.append((self._frames() / self.rate_hz, rss_mb()))


def soak(duration_s: float, rrd: bool) -> dict:
    from sim.loop.run import run_scenario, with_native_sensor

    scenario = with_native_sensor(soak_scenario(duration_s, rrd))
    with tempfile.TemporaryDirectory() as tmp:
        sampler = Sampler(Path(tmp) / "metrics.csv", scenario.sensor.rate_hz)
        sampler.start()
        t0 = time.perf_counter()
        result = run_scenario(scenario, Path(tmp), progress=False)
        wall_s = time.perf_counter() - t0
        sampler.done.set()
        sampler.join()
    t, rss = np.array(sampler.samples).T
    end_mb = float(rss[-1])  # the last sample while the run ran (after it, its world is already freed)
    after = t >= WARMUP_S
    at_warmup_mb = float(rss[np.argmax(after)]) if after.any() else float("nan")
    slope = float(np.polyfit(t[after], rss[after], 1)[0]) * 3600.0 if after.sum() >= 2 else float("nan")
    return {"bench": "soak", "case": f"vlp16 3616x5, {duration_s / 60:g} simulated min, recording "
                                     f"{'on' if rrd else 'off'}",
            "ratio": round(end_mb / at_warmup_mb, 4), "growth_mb_per_h": round(slope, 2),
            "target_mb_per_h": 5.0, "rss_mb": {"at_5_min": round(at_warmup_mb, 1), "end": round(end_mb, 1)},
            "sim_s": result.summary["sim_duration_s"], "wall_s": round(wall_s, 1), "frames": result.frames,
            "samples": [[round(a, 1), round(b, 1)] for a, b in sampler.samples[:: max(1, len(t) // 40)]]}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="roadcal bench soak", description=__doc__.split("\n")[0])
    parser.add_argument("--duration", type=float, default=1800.0, help="simulated seconds (default: 30 min)")
    parser.add_argument("--rrd", action="store_true", help="record (every 50th scan) while soaking")
    parser.add_argument("--json", action="store_true", help="print one JSON object of the figures")
    args = parser.parse_args(argv)
    fig = soak(args.duration, args.rrd)
    if args.json:
        print(json.dumps(fig))
        return 0
    print(f"{fig['case']}: RSS {fig['rss_mb']['at_5_min']:.1f} MB at 5 min -> {fig['rss_mb']['end']:.1f} MB at the "
          f"end (ratio {fig['ratio']:.3f}); growth {fig['growth_mb_per_h']:+.1f} MB per simulated hour after 5 min "
          f"(target <= {fig['target_mb_per_h']:g}); {fig['frames']} frames in {fig['wall_s']:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
