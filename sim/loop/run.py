"""The closed loop: simulate, scan, calibrate, score, record — one frame at a time.

`run_scenario` builds the world once (network, mount site, scene, sensor, calibrator, recorder), then per
LiDAR frame: SUMO steps until the frame's end, the LiDAR scans the revolution with vehicles at their firing
times, the calibrator updates on the scan alone, the estimate is scored against that frame's truth, and the
recorder logs. Ctrl-C or SIGTERM ends the loop early; what was written is flushed (`complete: false`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import signal
import sys
import threading
import time
from collections import deque
from collections.abc import Sequence
from concurrent.futures import Future
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sim.config import CalibratorConfig, OutputConfig, Scenario, to_dict, to_toml, with_absolute_paths
from sim.loop.faults import fault_summary
from sim.loop.record import NullRecorder, RerunRecorder
from sim.loop.score import (
    MetricsWriter,
    PositioningScore,
    RowLog,
    converged_after_vehicles,
    frame_row,
    reconvergence,
)


@dataclass(frozen=True)
class RunResult:
    out_dir: Path
    frames: int
    interrupted: bool
    summary: dict
    failure: str = ""  # why the loop stopped early on its own (the calibrator kept failing): exit 1


class _StopRequest:
    """Ctrl-C or SIGTERM asks the loop to stop at the next frame boundary, so every scored frame is also
    recorded; a second signal stops at once (KeyboardInterrupt), and outputs are flushed either way."""

    def __init__(self) -> None:
        self.requested = False
        self.flushing = False  # set while outputs are written: then signals only repeat the request

    def __call__(self, signum, frame) -> None:
        if self.requested and not self.flushing:
            raise KeyboardInterrupt
        self.requested = True


def run_dir(scenario: Scenario, out_dir: Path | None) -> Path:
    return Path(out_dir) if out_dir is not None else Path(scenario.output.dir.format(name=scenario.name))


def seeds(seed: int) -> dict[str, np.random.Generator]:
    """Independent generators per consumer from the one scenario seed (adding draws to one leaves the rest)."""
    names = ("scene", "lidar", "faults")
    children = np.random.SeedSequence(seed).spawn(len(names))
    return {name: np.random.default_rng(child) for name, child in zip(names, children)}


class Progress:
    """A one-line progress bar on stderr, only when stderr is a terminal."""

    def __init__(self, total: int, enabled: bool) -> None:
        self.total, self.enabled = total, enabled and sys.stderr.isatty()
        self.t0 = time.perf_counter()

    def update(self, done: int, text: str) -> None:
        if not self.enabled or (done % 5 and done != self.total):
            return
        width = 30
        filled = int(width * done / max(self.total, 1))
        rate = done / max(time.perf_counter() - self.t0, 1e-9)
        sys.stderr.write(f"\r[{'#' * filled}{'.' * (width - filled)}] {done}/{self.total} frames "
                         f"{rate:5.1f} fps  {text}   ")
        sys.stderr.flush()

    def close(self) -> None:
        if self.enabled:
            sys.stderr.write("\n")


class StageClock:
    """Wall time per loop stage: `lap(stage)` charges the time since the previous lap to `stage`."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}
        self._t = time.perf_counter()

    def lap(self, stage: str) -> None:
        now = time.perf_counter()
        self.seconds[stage] = self.seconds.get(stage, 0.0) + now - self._t
        self._t = now


@dataclass(frozen=True)
class World:
    """What a run builds once: the network, the mount site and its truth over time, the scene, the LiDAR."""

    network: Any
    site: Any
    mount: Any
    scene: Any
    lidar: Any


def scenario_dir(scenario: Scenario) -> Path | None:
    """The folder of the scenario's file (None for one built in memory): relative file references start there."""
    return Path(scenario.source).parent if scenario.source and not scenario.source.startswith("<") else None


def with_native_sensor(scenario: Scenario) -> Scenario:
    """`scenario` with sensor.rate_hz and sensor.columns filled from the model's native mode where unset."""
    from sim.sensor.catalogue import check_sensor_config, get_sensor

    spec = get_sensor(scenario.sensor.model, scenario_dir(scenario))
    return dataclasses.replace(scenario, sensor=check_sensor_config(spec, scenario.sensor))


def preflight(scenario: Scenario) -> Scenario:
    """What a run checks before it builds anything: the sensor's mode, every bump within the angle limits,
    the calibrator's name and keys. Raises ScenarioError or calib.CalibConfigError (one line); returns the
    scenario with its native sensor settings filled in."""
    from calib import make_calibrator
    from sim.sensor.mount import MountSchedule

    scenario = with_native_sensor(scenario)
    MountSchedule(scenario.mount, scenario.events)
    make_calibrator(scenario.calibrator.name, **{"seed": scenario.seed, **scenario.calibrator.params})
    return scenario


def build_world(scenario: Scenario, rng: dict[str, np.random.Generator]) -> World:
    """Network (netconvert, cached) → mount site → static scene → LiDAR with its cached background."""
    from calib.jitcache import load_cached
    from sim.sensor.catalogue import get_sensor
    from sim.sensor.lidar import Lidar
    from sim.sensor.mount import MountSchedule
    from sim.world.network import build_network
    from sim.world.scene import build_static_scene
    from sim.world.site import mount_site
    from sim.world.vehicles import vehicle_templates

    spec = get_sensor(scenario.sensor.model, scenario_dir(scenario))
    mount = MountSchedule(scenario.mount, scenario.events)
    network = build_network(scenario)
    site = mount_site(network, scenario.mount)
    scene = build_static_scene(network.net_path, scenario.road.environment, rng["scene"],
                               focus_world=site.sensor_origin_world, section=network.section)
    lidar = Lidar(spec, scenario.sensor, scene, vehicle_templates(), site.sensor_origin_world,
                  site.road_frame.R_world_road, rng["lidar"])
    load_cached("sim.")  # the scan's kernels now, not over the first frames (calib.jitcache)
    return World(network=network, site=site, mount=mount, scene=scene, lidar=lidar)


def run_scenario(scenario: Scenario, out_dir: Path | None = None, *, progress: bool = True,
                 stream_url: str | None = None) -> RunResult:
    """Run `scenario` for its duration; writes scenario.toml, metrics.csv, summary.json, recording.rrd.
    stream_url: a rerun gRPC proxy (`rerun+http://host:port/proxy`) the recording also streams to, live.
    Ctrl-C or SIGTERM ends it early with every output flushed (`complete: false`, `interrupted`)."""
    return run_shared([(scenario, out_dir)], progress=progress, stream_url=stream_url)[0]


def run_shared(targets: Sequence[tuple[Scenario, Path | None]], *, progress: bool = True,
               stream_url: str | None = None) -> list[RunResult]:
    """One simulation, several calibrators: `targets` are (scenario, out_dir) pairs that differ only in their
    [calibrator] table (and name and [output]). The world, SUMO, the scans and the faults are made once;
    every calibrator gets the same frames and each target's folder holds what `run_scenario` writes for it
    alone (the same metrics.csv, byte for byte). The first target's recording streams to `stream_url`."""
    def simulated(s: Scenario) -> Scenario:  # what the targets must share (name and [output] are each one's own)
        return dataclasses.replace(s, name="", calibrator=CalibratorConfig(), output=OutputConfig())

    for scenario, _ in targets[1:]:
        if simulated(scenario) != simulated(targets[0][0]):
            raise ValueError(f"run_shared: {scenario.name} differs from {targets[0][0].name} outside "
                             "[calibrator], name and [output]")
    from threadpoolctl import threadpool_limits

    stop = _StopRequest()
    in_main_thread = threading.current_thread() is threading.main_thread()  # only it may set handlers
    previous = (signal.signal(signal.SIGINT, stop), signal.signal(signal.SIGTERM, stop)) if in_main_thread else None
    try:
        # one BLAS thread: the loop runs its own (the scan's pool, the calibrator); OpenBLAS's on top of them
        # spin between calls: a third of the CPU on 2 cores (busy loop: 6.2 -> 3.9 s of CPU over 200 frames)
        with threadpool_limits(limits=1, user_api="blas"):
            return _run(targets, progress, stop, stream_url)
    finally:
        if previous is not None:
            signal.signal(signal.SIGINT, previous[0])
            signal.signal(signal.SIGTERM, previous[1])


# frames a calibrator may be behind the scan: a fit that takes several frames' time (tens of ms on a busy
# road) then delays the scan only when more are queued, and the cheap frames after it catch up
IN_FLIGHT = 4


@dataclass
class _Frame:
    """One frame between its scan and its scoring: the calibrator may still be working on it."""

    index: int
    t_run_s: float
    R_true: np.ndarray
    true_rpy: tuple[float, float, float]
    scan: Any  # sim.sensor.lidar.LidarFrame
    estimate: Future | None  # of sim.loop.faults.Outcome, or the process stage's handle (set by the feed)
    faults: tuple[str, ...] = ()  # fault kinds active in the frame


def calibrator_stage(scenario: Scenario):
    """The run's calibrator on a thread or in its own process (calibrator.runs_in; sim.loop.calibproc)."""
    from calib import make_calibrator
    from sim.loop.calibproc import ProcessStage, ThreadStage

    # the one seed reaches the calibrator too (its RANSAC draws), unless the scenario sets calibrator.seed
    name, params = scenario.calibrator.name, {"seed": scenario.seed, **scenario.calibrator.params}
    if scenario.calibrator.runs_in == "process":
        return ProcessStage(name, params, in_flight=IN_FLIGHT + 1)  # the feed's queue, and the frame just sent
    return ThreadStage(lambda: make_calibrator(name, **params))


class _Feed:
    """One calibrator fed by the run's frames, into its own run folder: it calibrates up to
    IN_FLIGHT frames behind the scan, on its own thread or process (deliveries stay in frame order), then
    scores and records the finished frames in order (metrics rows, positioning, the recording, exported
    frames). A frame whose fit costs several frames' time then holds the scan up only once the queue is
    full, and the frames after it catch up."""

    def __init__(self, scenario: Scenario, out: Path, world: World, progress: Progress | None,
                 stream_url: str | None, stage) -> None:
        self.scenario, self.out, self.world, self.bar = scenario, out, world, progress
        self.stage = stage  # calibrator_stage(scenario)
        self.oracle = self.stage.oracle  # the oracle (ablation) mode alone gets true instance labels
        out.mkdir(parents=True, exist_ok=True)
        (out / "scenario.toml").write_text(to_toml(with_absolute_paths(scenario)), encoding="utf-8")
        self.recorder = (RerunRecorder(out / "recording.rrd" if scenario.output.rrd else None,
                                       f"{scenario.name}-{scenario.seed}",
                                       every_n_frames=scenario.output.rrd_every_n_frames, stream_url=stream_url,
                                       max_mb=scenario.output.rrd_max_mb,
                                       n_frames=math.floor(scenario.duration_s * scenario.sensor.rate_hz + 1e-9))
                         if scenario.output.rrd or stream_url else NullRecorder())
        self.recorder.static_scene(world.scene, world.site)
        if scenario.output.export_frames:
            (out / "frames").mkdir(exist_ok=True)
            (out / "frames" / "stamps.csv").write_text("file,stamp_s\n", encoding="utf-8")
        self.metrics = MetricsWriter(out / "metrics.csv")
        self.positioning = PositioningScore()
        self.rows = RowLog()  # compact: a list of row dicts grew ~1 KB a frame (18 MB per hour at 5 Hz)
        self.max_in_view = 0
        self.calibrate_s = 0.0
        self.uncertainty_deg: float | None = None  # the last scored frame's estimate's
        self.failure = ""  # set once the calibrator failed max_consecutive_failures frames in a row
        self.pending: deque[_Frame] = deque()  # submitted, not yet scored, in frame order

    def calibrate(self, frame: _Frame, delivery, clock: StageClock) -> None:
        """Hand the frame's delivery to the calibrator; score and record the earlier frames it has done,
        waiting for the oldest only when IN_FLIGHT are in hand. `delivery` carries the true instance
        labels: only the oracle keeps them."""
        if not self.oracle:
            delivery = dataclasses.replace(delivery, scans=tuple(dataclasses.replace(s, instance=None)
                                                                 for s in delivery.scans))
        self.pending.append(dataclasses.replace(frame, estimate=self.stage.submit(delivery)))
        while self.pending and not self.failure and (len(self.pending) > IN_FLIGHT
                                                     or self.pending[0].estimate.done()):
            self.finish(self.pending.popleft(), clock)

    def flush(self, clock: StageClock) -> None:
        """Score and record the frames in hand, up to the one at which the calibrator failed
        max_consecutive_failures in a row (the frames after it are dropped, however many were in flight:
        the rows do not depend on timing)."""
        while self.pending and not self.failure:
            self.finish(self.pending.popleft(), clock)
        self.pending.clear()

    def finish(self, f: _Frame, clock: StageClock) -> None:
        from sim.sensor.pcd import write_pcd

        outcome = f.estimate.result()
        est = outcome.estimate
        self.uncertainty_deg = float(est.uncertainty_deg)
        self.calibrate_s += outcome.seconds
        limit = self.scenario.calibrator.max_consecutive_failures
        if outcome.failures_in_a_row >= limit and not self.failure:
            self.failure = (f"the calibrator failed {limit} frames in a row (calibrator.max_consecutive_failures"
                            f" = {limit}); last: {outcome.error}")
        clock.lap("wait for calibrator")
        # score: against this frame's truth
        row = frame_row(f.index, f.t_run_s, est, f.R_true, f.true_rpy, faults=";".join(f.faults),
                        calib_error=outcome.error)
        self.rows.append(row)  # before the write: an interrupt between them leaves the file one row short
        self.metrics.write(row)
        instance = f.scan.instance
        self.max_in_view = max(self.max_in_view, int(np.count_nonzero(np.bincount(instance[instance >= 0]))))
        if est.ready:
            self.positioning.add(f.scan.points_sensor, instance, f.R_true, np.asarray(est.R))
        clock.lap("score")
        # record
        rec = self.recorder
        rec.frame(f.index, f.t_run_s)
        rec.vehicles(f.scan.vehicles_mid, self.world.site.sensor_origin_world)  # truth at mid-revolution
        rec.truth(f.R_true, f.true_rpy)
        rec.scan(f.scan.points_sensor, f.scan.label, f.scan.intensity)
        rec.estimate(est, f.scan.points_sensor)
        if row["err_deg"] is not None:
            rec.error(row["err_deg"])
        if self.scenario.output.export_frames:  # the PCD, then its stamp (`roadcal calibrate` reads both)
            write_pcd(self.out / "frames" / f"{f.index:06d}.pcd", f.scan)
            with open(self.out / "frames" / "stamps.csv", "a", encoding="utf-8") as stamps:
                stamps.write(f"{f.index:06d}.pcd,{f.t_run_s!r}\n")
        clock.lap("record")
        if self.bar is not None:
            self.bar.update(f.index + 1, f"vehicles fitted {row['vehicles_fitted']}"
                            + (f"  err {row['err_deg']:.3f} deg" if row["err_deg"] is not None else ""))

    def close(self) -> None:
        self.stage.close()
        self.metrics.close()
        self.recorder.close()


def _run(targets: Sequence[tuple[Scenario, Path | None]], progress: bool, stop: _StopRequest,
         stream_url: str | None) -> list[RunResult]:
    from calib import Scan
    from sim.loop.faults import FaultInjector
    from sim.world.traffic import TrafficSim

    t_build = time.perf_counter()
    # the rate sets the frame count; scenario.toml names the values
    targets = [(with_native_sensor(s), out_dir) for s, out_dir in targets]
    scenario = targets[0][0]  # the simulation they share
    stages = [calibrator_stage(s) for s, _ in targets]  # a calibrator process starts while the world is built
    try:
        rng = seeds(scenario.seed)
        world = build_world(scenario, rng)
        frame_period_s = 1.0 / scenario.sensor.rate_hz
        n_frames = math.floor(scenario.duration_s * scenario.sensor.rate_hz + 1e-9)
        bar = Progress(n_frames, progress)
        feeds = [_Feed(s, run_dir(s, out_dir), world, *((bar, stream_url) if i == 0 else (None, None)), stage)
                 for i, ((s, out_dir), stage) in enumerate(zip(targets, stages))]
        for stage in stages:  # a worker's start is part of the build, as a thread's calibrator is
            stage.ready()
    except BaseException:
        for stage in stages:
            stage.close()
        raise
    build_s = time.perf_counter() - t_build

    faults = FaultInjector(scenario.events, frame_period_s, rng["faults"])
    clock = StageClock()  # restarted once SUMO runs; this one only times a failed start
    finished = False
    # Each calibrator runs on its own thread (or process), up to IN_FLIGHT frames behind: frame k is
    # calibrated while SUMO steps and the LiDAR scans the next ones (both release the GIL in numpy and Embree).
    active = list(feeds)  # a feed whose calibrator kept failing stops; the others go on
    try:
        with TrafficSim(scenario, world.network, seed=scenario.seed) as traffic:
            clock = StageClock()  # from here on: the frame loop (SUMO's start and warm-up apart)
            t_start_s = traffic.time_s
            before = after = traffic.states()
            for frame in range(n_frames):
                for feed in [f for f in active if f.failure]:
                    feed.flush(clock)
                    active.remove(feed)
                if stop.requested or not active:
                    break
                t_run_s = frame * frame_period_s
                stamp_s = t_start_s + t_run_s
                # simulate: SUMO steps until the revolution [stamp, stamp + period] lies between two
                # snapshots, the last at or before its start and the first at or after its end
                if after.time_s <= stamp_s + 1e-9:
                    before = after
                while after.time_s < stamp_s + frame_period_s - 1e-9:
                    after = traffic.step()
                    if after.time_s <= stamp_s + 1e-9:
                        before = after
                clock.lap("simulate")
                # scan: the mis-mount of this frame, vehicles placed at each firing time
                R_true = world.mount.R_road_sensor(t_run_s)
                scan = world.lidar.scan(stamp_s, R_true, before, after)
                clock.lap("scan")
                # calibrate: each calibrator sees the scan only (the oracle mode also gets instance labels),
                # as the scenario's faults deliver it; the previous frame is scored and recorded meanwhile
                delivery = faults.deliver(t_run_s, Scan(
                    points=scan.points_sensor, time=scan.time_s, stamp=t_run_s, ring=scan.ring,
                    instance=scan.instance))
                f = _Frame(frame, t_run_s, R_true, world.mount.rpy_deg(t_run_s), scan, None, delivery.active)
                for feed in active:
                    feed.calibrate(f, delivery, clock)
            for feed in active:
                feed.flush(clock)
        finished = not stop.requested
    except KeyboardInterrupt:
        pass  # a second signal: the frame in hand is dropped; the rest is flushed below
    finally:
        stop.flushing = True  # a further signal must not cut the flush short
        bar.close()
        for feed in feeds:
            feed.close()
        world.lidar.close()
        results = []
        for feed in feeds:
            complete = finished and not feed.failure
            summary = _summary(feed.scenario, feed, clock, build_s, complete=complete, oracle=feed.oracle)
            summary["faults"] = fault_summary(feed.scenario, feed.rows, faults, feed.failure)
            (feed.out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
            results.append(RunResult(out_dir=feed.out, frames=len(feed.rows),
                                     interrupted=not complete and not feed.failure, summary=summary,
                                     failure=feed.failure))
    return results


def _summary(scenario: Scenario, scoring: _Feed, clock: StageClock, build_s: float, *, complete: bool,
             oracle: bool) -> dict:
    """summary.json (DESIGN.md); wall_s and realtime_factor are the frame loop's (the world build apart).
    stage_wall_s: main-thread time per stage, plus `calibrate`, the calibrator thread's (overlapped) time."""
    rows, positioning = scoring.rows, scoring.positioning
    sim_duration_s = len(rows) / scenario.sensor.rate_hz
    wall_s = sum(clock.seconds.values())
    last = rows[-1] if rows else None
    final = None
    if last is not None and last["ready"]:
        final = {"est": {f"{a}_deg": last[f"est_{a}_deg"] for a in ("roll", "pitch", "yaw")},
                 "true": {f"{a}_deg": last[f"true_{a}_deg"] for a in ("roll", "pitch", "yaw")},
                 "err_deg": last["err_deg"], "uncertainty_deg": scoring.uncertainty_deg}
    return {
        "name": scenario.name,
        "seed": scenario.seed,
        "calibrator": scenario.calibrator.name + (" (ORACLE: true detections given)" if oracle else ""),
        "frames": len(rows),
        "sim_duration_s": sim_duration_s,
        "wall_s": round(wall_s, 3),
        "realtime_factor": round(sim_duration_s / wall_s, 3) if wall_s > 0 else None,
        "build_s": round(build_s, 3),
        "stage_wall_s": {**{stage: round(s, 3) for stage, s in clock.seconds.items()},
                         "calibrate": round(scoring.calibrate_s, 3)},
        "vehicles_fitted": last["vehicles_fitted"] if last else 0,
        "max_vehicles_in_view": scoring.max_in_view,
        "complete": complete,
        "final": final,
        "converged_after_vehicles": converged_after_vehicles(rows),
        "positioning": positioning.summary(),
        "events": [{**to_dict(e), "response": reconvergence(rows, e.at_s)} for e in scenario.events
                   if e.kind == "bump"],
    }
