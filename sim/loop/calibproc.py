"""Where a run's calibrator works: on a thread of the loop's process, or in a worker process of its own.

Both take a frame's delivery (sim.loop.faults.Delivery) with `submit` and give its Outcome back with
`result()`, in submission order, so the loop is the same either way (metrics byte-identical: the worker
runs the same CalibratorFeeder on the same bytes). The thread shares the GIL with SUMO, the scan and the
recorder; the process does not, at the price of handing the scans over: they are copied into shared memory
(one block per frame in flight, grown when a scan does not fit), only their layout goes through the pipe,
and the Outcome comes back pickled.

A calibrator exception is caught by the feeder and recorded per frame, wherever it runs. A worker that
dies (killed, crashed) makes every later frame fail with that reason, so the loop's
calibrator.max_consecutive_failures stops the feed as it would for a failing calibrator. The worker
ignores Ctrl-C, and SIGTERM while it has a calibrator (the loop decides when to stop, and flushes). It is
spawned, not forked (the loop's process holds SUMO, Embree and rerun threads), without the caller's script
(a script that runs the loop needs no `if __name__ == "__main__":` guard). Its start (~1 s: imports,
compiled kernels) is paid once per process: a stage that closes cleanly hands its worker back, idle, and
the next stage of this process (a stress worker's next cell, a benchmark's next run) makes its calibrator
there. An idle worker is a
daemon: it is stopped when this process exits, and ends by itself when the pipe breaks.
"""

from __future__ import annotations

import atexit
import multiprocessing as mp
import signal
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from multiprocessing import shared_memory

import numpy as np

from calib.api import Scan
from sim.loop.faults import CalibratorFeeder, Delivery, Outcome

_FIELDS = ("points", "time", "ring", "instance")  # the Scan's arrays, in block order
_ALIGN = 64  # bytes: each array starts on a cache line


class ThreadStage:
    """The calibrator on one thread of this process, behind the scan (frames queue in order)."""

    def __init__(self, make: Callable[[], object]) -> None:
        self.feeder = CalibratorFeeder(make)
        self.oracle = bool(self.feeder.calibrator.oracle)
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="calibrator")

    @property
    def failures(self) -> int:
        return self.feeder.failures

    def ready(self) -> None:
        """Made in __init__ already."""

    def submit(self, delivery: Delivery) -> Future:
        return self._pool.submit(self.feeder.feed, delivery)

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)


@dataclass(frozen=True)
class _Spec:
    """What the worker needs to make the calibrator (picklable: a name and keyword parameters)."""

    name: str
    params: dict


def _make(spec: _Spec):
    from calib import make_calibrator

    return make_calibrator(spec.name, **spec.params)


class _Worker:
    """A calibrator process and its end of the pipe."""

    def __init__(self) -> None:
        ctx = mp.get_context("spawn")  # never fork a process that holds SUMO, Embree and rerun threads
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_worker, args=(child,), name="roadcal-calibrator", daemon=True)
        _start_without_main(self.proc)
        child.close()

    def stop(self) -> None:
        """End it (it finishes the frame in hand); terminated if it does not."""
        if self.proc.is_alive():
            try:
                self.conn.send(("stop",))
            except (BrokenPipeError, ConnectionError, OSError):
                pass
            self.proc.join(timeout=10.0)
        if self.proc.is_alive():
            self.proc.terminate()
            self.proc.join(timeout=5.0)
        self.conn.close()


_IDLE: list[_Worker] = []  # workers handed back by closed stages, for the next ones of this process
_IDLE_MAX = 2  # a shared run's calibrators each need one
_IDLE_LOCK = threading.Lock()


@atexit.register  # idle workers stopped cleanly at exit (a multiprocessing child runs no atexit: its exit
def _stop_idle() -> None:  # terminates its daemons instead, and an idle worker takes SIGTERM)
    with _IDLE_LOCK:
        idle, _IDLE[:] = list(_IDLE), []
    for worker in idle:
        worker.stop()


def _take_worker(spec: _Spec) -> _Worker:
    """An idle worker told to make `spec`'s calibrator, else a new one."""
    while True:
        with _IDLE_LOCK:
            worker = _IDLE.pop() if _IDLE else None
        if worker is None:
            worker = _Worker()
        elif not worker.proc.is_alive():
            worker.stop()
            continue
        try:
            worker.conn.send(("make", spec))
            return worker
        except (BrokenPipeError, ConnectionError, OSError):
            worker.stop()


class ProcessStage:
    """The calibrator in a worker process; scans in shared memory, outcomes back in submission order."""

    def __init__(self, name: str, params: dict, in_flight: int = 2) -> None:
        from calib import make_calibrator

        # made here too: a bad key raises now, as on the thread, and the oracle flag is known at once
        self.oracle = bool(make_calibrator(name, **params).oracle)
        self._spec = _Spec(name, dict(params))
        self._worker = _take_worker(self._spec)
        self._conn, self._proc = self._worker.conn, self._worker.proc
        # frame k uses block k % in_flight: the frames sent and not yet answered
        self._blocks: list[shared_memory.SharedMemory | None] = [None] * max(int(in_flight), 1)
        self._sent = 0
        self._waiting: deque[_Handle] = deque()
        self._dead = ""  # why the worker is gone, once it is
        self.failures = 0
        self._in_a_row = 0
        self._last = None
        self._started = False  # the worker's first message (it starts while the loop builds its world)

    def ready(self) -> None:
        """Wait for the worker's calibrator (its imports and compiled kernels load meanwhile: ~1 s)."""
        self._start()

    def _start(self) -> None:
        if self._started:
            return
        self._started = True
        reply = self._receive()
        if reply is None:
            raise RuntimeError(f"the calibrator process did not start: {self._dead}")
        kind, value = reply
        if kind == "error":  # make_calibrator failed there though it did not here
            raise value
        self._last = value

    def submit(self, delivery: Delivery) -> _Handle:
        self._start()
        while len(self._waiting) >= len(self._blocks):  # block k % m is free once frame k - m is answered
            self._waiting.popleft().outcome = self._next_outcome()
        handle = _Handle(self)
        self._waiting.append(handle)
        if not self._dead:
            slot = self._sent % len(self._blocks)
            layout = self._pack(slot, delivery.scans)
            names = tuple(b.name for b in self._blocks if b is not None)
            try:
                self._conn.send(("feed", self._blocks[slot].name if layout else "", names, layout,
                                 delivery.restart))
            except (BrokenPipeError, ConnectionError, EOFError, OSError) as exc:
                self._died(exc)
        self._sent += 1
        return handle

    def _pack(self, slot: int, scans: tuple[Scan, ...]) -> list:
        """Copy the scans' arrays into block `slot`; returns per scan (stamp, [(field, dtype, shape,
        offset) for each array it has])."""
        arrays = [[(f, np.ascontiguousarray(getattr(s, f))) for f in _FIELDS if getattr(s, f) is not None]
                  for s in scans]
        layout, offset = [], 0
        for scan, fields in zip(scans, arrays):
            entry = []
            for f, a in fields:
                entry.append((f, a.dtype.str, a.shape, offset))
                offset += -(-a.nbytes // _ALIGN) * _ALIGN
            layout.append((float(scan.stamp), entry))
        if not scans:
            return layout
        block = self._blocks[slot]
        if block is None or block.size < offset:
            if block is not None:
                block.close()
                block.unlink()
            block = self._blocks[slot] = shared_memory.SharedMemory(create=True, size=max(offset, 1) * 5 // 4)
        for fields, (_, entry) in zip(arrays, layout):
            for (_, a), (_, dtype, shape, off) in zip(fields, entry):
                np.ndarray(shape, dtype, buffer=block.buf, offset=off)[...] = a
        return layout

    def _receive(self):
        if self._dead:
            return None
        try:
            return self._conn.recv()
        except (EOFError, ConnectionError, OSError) as exc:
            self._died(exc)
            return None

    def _died(self, exc: BaseException) -> None:
        self._proc.join(timeout=1.0)
        code = self._proc.exitcode
        self._dead = (f"the calibrator process exited (code {code})" if code is not None
                      else f"the calibrator process stopped answering ({type(exc).__name__})")

    def _next_outcome(self) -> Outcome:
        """The outcome of the oldest frame still waiting (the worker answers in order)."""
        reply = self._receive()
        if reply is not None:
            outcome = reply
        else:  # gone: the frame fails like a calibrator exception, the last estimate stands
            outcome = Outcome(self._last, 0.0, self._dead, self._in_a_row + 1)
        self._last = outcome.estimate
        self._in_a_row = outcome.failures_in_a_row
        self.failures += bool(outcome.error)
        return outcome

    def _poll(self, handle: _Handle) -> bool:
        """Take the answers already in the pipe, without waiting; True once `handle`'s has come."""
        while handle.outcome is None and self._waiting and (self._dead or self._conn.poll()):
            self._waiting.popleft().outcome = self._next_outcome()
        return handle.outcome is not None

    def _resolve(self, handle: _Handle) -> None:
        while handle.outcome is None and self._waiting:
            self._waiting.popleft().outcome = self._next_outcome()
        if handle.outcome is None:  # closed before it was answered
            handle.outcome = Outcome(self._last, 0.0, "the calibrator process was closed", self._in_a_row + 1)

    def _released(self, timeout_s: float = 10.0) -> bool:
        """Ask the worker to let go of this stage's calibrator and blocks; True once it has (answers to
        frames still in flight come first and are dropped)."""
        if self._dead or not self._proc.is_alive() or not self._started:
            return False
        try:
            self._conn.send(("release",))
            deadline = time.monotonic() + timeout_s
            while self._conn.poll(max(deadline - time.monotonic(), 0.0)):
                reply = self._conn.recv()
                if reply == ("released",):  # the answers to frames in flight before it are Outcomes
                    return True
        except (EOFError, BrokenPipeError, ConnectionError, OSError):
            pass
        return False

    def close(self) -> None:
        """Hand the worker back idle once it has answered every frame sent and let go of the calibrator
        and the shared memory (else stop it), then free the shared memory."""
        self._waiting.clear()
        if self._released():
            with _IDLE_LOCK:
                kept = len(_IDLE) < _IDLE_MAX
                if kept:
                    _IDLE.append(self._worker)
            if not kept:
                self._worker.stop()
        else:
            self._worker.stop()
        for i, block in enumerate(self._blocks):
            if block is not None:
                block.close()
                block.unlink()
                self._blocks[i] = None


def _start_without_main(proc: mp.Process) -> None:
    """Start a spawned process without running the caller's script again in it. Spawn re-imports __main__
    (by its spec's name, else by its file) so that functions defined there unpickle; the worker's are all
    in this module, and an unguarded script (no `if __name__ == "__main__":`) would run its whole body
    again there and fail. multiprocessing leaves a __main__ with neither alone (as in an interactive
    session): they are hidden while it reads them, in start()."""
    main = sys.modules["__main__"]
    saved = {k: main.__dict__[k] for k in ("__spec__", "__file__") if k in main.__dict__}
    main.__spec__ = None
    main.__dict__.pop("__file__", None)
    try:
        proc.start()
    finally:
        main.__dict__.update(saved)


class _Handle:
    """A submitted frame's outcome, as a Future's result()."""

    def __init__(self, stage: ProcessStage) -> None:
        self._stage = stage
        self.outcome: Outcome | None = None

    def done(self) -> bool:
        return self._stage._poll(self)

    def result(self) -> Outcome:
        self._stage._resolve(self)
        return self.outcome


def _worker(conn) -> None:
    """The worker's loop: make a calibrator when told ("make"), feed it every delivery in order, let it go
    ("release", then idle until the next "make"), until told to stop or the pipe breaks."""
    def working(busy: bool) -> None:
        # with a calibrator, Ctrl-C and SIGTERM are the loop's to handle (it flushes, then closes us); idle,
        # SIGTERM ends it (multiprocessing's exit terminates a child process's daemons: no atexit runs there)
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN if busy else signal.SIG_DFL)

    working(False)
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=1, user_api="blas")  # as the loop's own process (sim.loop.run.run_shared)
    feeder = None
    blocks: dict[str, shared_memory.SharedMemory] = {}

    def let_go() -> None:
        for block in blocks.values():
            block.close()
        blocks.clear()

    try:
        while True:
            try:
                msg = conn.recv()
            except EOFError:  # the loop is gone
                return
            if msg[0] == "stop":
                return
            if msg[0] == "make":
                let_go()
                working(True)
                try:
                    feeder = CalibratorFeeder(lambda spec=msg[1]: _make(spec))
                except Exception as exc:  # noqa: BLE001 (handed to the loop, which raises it)
                    feeder = None
                    working(False)
                    conn.send(("error", exc))
                    continue
                conn.send(("ready", feeder.last))
                continue
            if msg[0] == "release":
                feeder = None
                let_go()
                working(False)
                conn.send(("released",))
                continue
            _, name, current, layout, restart = msg
            for old in [n for n in blocks if n not in current]:
                blocks.pop(old).close()  # a block the loop replaced by a larger one
            if layout and name not in blocks:
                blocks[name] = shared_memory.SharedMemory(name=name)
            scans = tuple(_unpack(blocks[name], stamp, entry) for stamp, entry in layout)
            conn.send(feeder.feed(Delivery(scans=scans, restart=restart, active=())))
    finally:
        let_go()
        conn.close()


def _unpack(block: shared_memory.SharedMemory, stamp: float, entry: list) -> Scan:
    """A Scan of private copies of the arrays in `block` (the loop reuses the block once the frame is answered)."""
    arrays = {f: np.ndarray(shape, dtype, buffer=block.buf, offset=off).copy() for f, dtype, shape, off in entry}
    return Scan(stamp=stamp, **arrays)
