"""The calibrator in its own process (calibrator.runs_in = "process"): the same metrics as on a thread, its
exceptions recorded per frame, a dead worker failing the frames after it, Ctrl-C flushing and the worker
gone on every exit path."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from sim.config import load_scenario, to_toml, with_overrides
from sim.loop import calibproc
from sim.loop.calibproc import ProcessStage
from sim.loop.faults import Delivery
from sim.loop.run import run_shared
from tools.bench_calib import SyntheticRoad, traffic
from tools.bench_soak import child_pids
from tools.cli import catalogue_dir


def _scenario(runs_in: str, calibrator: str, **overrides):
    base = load_scenario(catalogue_dir() / "straight.toml")
    return with_overrides(base, **{"duration_s": 20.0, "output.rrd": False, "calibrator.runs_in": runs_in,
                                   "calibrator.name": calibrator, **overrides})


def test_shared_scans_in_worker_processes_give_the_threads_metrics_byte_for_byte(tmp_path):
    """Two calibrators on one simulation, with faults that deliver 0, 1 and 2 scans and restart one:
    every metrics.csv byte and fault count is the thread run's."""
    events = [{"at_s": 3.0, "kind": "drop", "duration_s": 0.3}, {"at_s": 4.0, "kind": "duplicate"},
              {"at_s": 5.0, "kind": "sector", "from_deg": 30.0, "to_deg": 90.0, "duration_s": 1.0},
              {"at_s": 16.0, "kind": "restart"}]
    results = {}
    for runs_in in ("thread", "process"):
        targets = [(_scenario(runs_in, cal, events=events), tmp_path / runs_in / cal)
                   for cal in ("centreline", "wen2023")]
        results[runs_in] = run_shared(targets, progress=False)
    for cal in ("centreline", "wen2023"):
        a, b = ((tmp_path / m / cal / "metrics.csv").read_bytes() for m in ("thread", "process"))
        assert a == b and a.count(b"\n") == 201
        fitted = [int(line.split(b",")[2]) for line in a.splitlines()[1:]]
        assert max(fitted) >= 3 and fitted[-1] < max(fitted)  # vehicles were fitted, then the restart
    for t, p in zip(results["thread"], results["process"]):
        assert t.summary["faults"] == p.summary["faults"]
        assert p.summary["faults"]["frames_with"]["restart"] == 1


def _scans(n: int):
    road = SyntheticRoad((1.0, 3.0, 5.0), beams=16, columns=256, rng=np.random.default_rng(0))
    cars, _ = traffic(5, np.random.default_rng(1))
    return [road.frame(0.1 * k, cars) for k in range(n)]


def test_a_calibrator_exception_in_the_worker_is_recorded_for_its_frame_only():
    stage = ProcessStage("wen2023", {})
    try:
        scans = _scans(4)
        outs = [stage.submit(Delivery((s,), False, ())).result() for s in scans[:3]]
        assert [o.error for o in outs] == ["", "", ""] and not stage.oracle
        back = stage.submit(Delivery((scans[0],), False, ())).result()  # its stamp goes backwards
        assert back.error.startswith("ValueError: Scan.stamp 0.000000 s is before the previous frame's")
        assert back.failures_in_a_row == 1 and stage.failures == 1
        assert back.estimate.stamp == outs[-1].estimate.stamp  # the last good estimate stands
        ok = stage.submit(Delivery((scans[3],), False, ())).result()
        assert ok.error == "" and ok.failures_in_a_row == 0 and ok.estimate.stamp == pytest.approx(0.3)
    finally:
        stage.close()
    assert stage._worker in calibproc._IDLE and stage._proc.is_alive()  # handed back for the next stage


def test_a_closed_stage_hands_its_worker_to_the_next_with_the_same_outcomes():
    """The next stage of this process makes its calibrator in the idle worker (no new process, no start):
    a fresh calibrator there gives the same outcomes, and a worker whose stage did not close cleanly
    (killed) is not handed on."""
    scans = _scans(3)

    def outcomes(stage):
        try:
            return stage._proc.pid, [stage.submit(Delivery((s,), False, ())).result() for s in scans]
        finally:
            stage.close()

    pid_a, a = outcomes(ProcessStage("centreline", {}))
    pid_b, b = outcomes(ProcessStage("centreline", {}))
    assert pid_b == pid_a and [o.error for o in b] == ["", "", ""]
    assert [o.estimate.R.tobytes() for o in a] == [o.estimate.R.tobytes() for o in b]
    assert [o.estimate.vehicles_fitted for o in a] == [o.estimate.vehicles_fitted for o in b]
    stage = ProcessStage("centreline", {})
    assert stage._proc.pid == pid_a
    stage.submit(Delivery((scans[0],), False, ())).result()
    os.kill(stage._proc.pid, signal.SIGKILL)
    stage._proc.join(timeout=10)
    stage.close()
    assert stage._worker not in calibproc._IDLE
    fresh = ProcessStage("centreline", {})
    fresh.close()
    assert fresh._proc.pid != pid_a


def test_a_killed_worker_fails_every_later_frame_and_close_frees_the_shared_memory():
    stage = ProcessStage("centreline", {})
    scans = _scans(3)
    first = stage.submit(Delivery((scans[0],), False, ())).result()
    blocks = [b.name for b in stage._blocks if b is not None]
    assert first.error == "" and blocks and all(Path("/dev/shm", n).exists() for n in blocks)
    os.kill(stage._proc.pid, signal.SIGKILL)
    stage._proc.join(timeout=10)
    outs = [stage.submit(Delivery((s,), False, ())).result() for s in scans[1:]]
    assert [o.error for o in outs] == ["the calibrator process exited (code -9)"] * 2
    assert [o.failures_in_a_row for o in outs] == [1, 2] and stage.failures == 2
    assert outs[-1].estimate is first.estimate
    stage.close()
    assert not any(Path("/dev/shm", n).exists() for n in blocks)


def test_ctrl_c_flushes_and_the_worker_is_gone(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text(to_toml(_scenario("process", "centreline", duration_s=600.0)))
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "tools.cli", "run", str(path), "--out", str(out), "--quiet",
                             "--no-rrd"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            env={**os.environ, "MPLBACKEND": "Agg"})
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline:  # frames are being written
        metrics = out / "metrics.csv"
        if metrics.is_file() and metrics.read_text().count("\n") > 11:
            break
        time.sleep(0.2)
    workers = child_pids(proc.pid)
    assert workers  # the calibrator's process (and multiprocessing's resource tracker)
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=60) == 130
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"] is False and summary["frames"] > 10
    assert (out / "metrics.csv").read_text().count("\n") == summary["frames"] + 1
    assert summary["faults"]["calibrator_failures"] == 0  # the worker ignored the signal and finished
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and any(Path(f"/proc/{w}").exists() for w in workers):
        time.sleep(0.1)
    assert not any(Path(f"/proc/{w}").exists() for w in workers)


def test_a_script_without_the_main_guard_starts_the_worker_without_running_again(tmp_path):
    """Spawn re-imports the caller's script in the worker unless it is hidden: an unguarded script would
    run its body twice and the worker's own start would fail there."""
    marker = tmp_path / "ran.txt"
    script = tmp_path / "unguarded.py"
    script.write_text(
        f"import sys\nsys.path.insert(0, {str(Path(__file__).resolve().parents[1])!r})\n"
        f"with open({str(marker)!r}, 'a') as f:\n    f.write('x')\n"
        "from sim.loop.calibproc import ProcessStage\n"
        "stage = ProcessStage('centreline', {})\nstage.ready()\nstage.close()\nprint('started')\n")
    out = subprocess.run([sys.executable, str(script)], check=False, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and "started" in out.stdout, out.stderr[-2000:]
    assert marker.read_text() == "x"  # once: the worker did not run the script
