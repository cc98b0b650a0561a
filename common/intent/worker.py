"""The intent networks on their own thread (Sec. 6.4: networks at 5 Hz, control at 250 Hz).

The control loop only submits samples and reads the newest estimate, so it never waits
for the networks; in ``lockstep`` mode an estimate is used exactly ``latency`` ticks after
its sample, for reproducible runs faster than real time.
"""

from __future__ import annotations

import queue
import threading
from dataclasses import dataclass

import numpy as np

__all__ = ["InferenceWorker", "ProcessInferenceWorker"]


@dataclass
class _Job:
    tick: int
    pos: np.ndarray
    vel: np.ndarray
    reset: bool


class InferenceWorker:
    """The intent networks on their own thread (5 Hz), never waited for by the loop.

    ``estimator`` has ``step(pos, vel) -> Estimate`` and ``reset()`` (networks' units).
    ``lockstep=True``: :meth:`poll` at tick k returns the estimate of the sample of tick
    k - latency exactly then (blocking if needed, for runs faster than real time);
    otherwise it returns the newest finished estimate and never blocks.
    """

    def __init__(self, estimator, *, lockstep: bool = True, latency: int = 1) -> None:
        self.estimator, self.lockstep, self.latency = estimator, lockstep, int(latency)
        self._jobs: queue.Queue[_Job | None] = queue.Queue()
        self._lock = threading.Condition()
        self._done: list[tuple[int, object]] = []
        self._pending: list[int] = []
        self.latest = None
        self.errors: list[BaseException] = []
        self._thread = threading.Thread(target=self._run, name="intent-inference", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            import torch

            torch.set_num_threads(1)
        except ImportError:  # pragma: no cover
            pass
        while True:
            job = self._jobs.get()
            if job is None:
                return
            try:
                if job.reset:
                    self.estimator.reset()
                est = self.estimator.step(job.pos, job.vel)
            except BaseException as exc:  # surfaced by poll()
                self.errors.append(exc)
                est = None
            with self._lock:
                self._done.append((job.tick, est))
                self._lock.notify_all()

    def submit(self, tick: int, pos: np.ndarray, vel: np.ndarray, reset: bool = False) -> None:
        self._pending.append(tick)
        self._jobs.put(_Job(tick, np.array(pos, dtype=float), np.array(vel, dtype=float), reset))

    def poll(self, tick: int):
        """The estimate in force at ``tick`` (None before the first)."""
        if self.errors:
            raise RuntimeError("intent inference failed") from self.errors[0]
        with self._lock:
            if self.lockstep:
                while self._pending and self._pending[0] <= tick - self.latency:
                    due = self._pending.pop(0)
                    while not any(t == due for t, _ in self._done):
                        self._lock.wait(timeout=5.0)
                        if self.errors:
                            raise RuntimeError("intent inference failed") from self.errors[0]
                    self.latest = next(e for t, e in self._done if t == due)
                    self._done = [(t, e) for t, e in self._done if t > due]
            elif self._done:
                self.latest = self._done[-1][1]
                done_ticks = {t for t, _ in self._done}
                self._pending = [t for t in self._pending if t not in done_ticks]
                self._done.clear()
        return self.latest

    def close(self) -> None:
        self._jobs.put(None)
        self._thread.join(timeout=5.0)


def _serve(factory, conn) -> None:  # the inference process's main loop
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:  # pragma: no cover
        pass
    est = factory()
    while True:
        msg = conn.recv()
        if msg is None:
            return
        tick, pos, vel, reset = msg
        if reset:
            est.reset()
        conn.send((tick, est.step(pos, vel)))


class ProcessInferenceWorker:
    """:class:`InferenceWorker`'s interface with the networks in their own *process*.

    A thread shares the GIL with the control loop (the networks' small torch calls hold
    it, so the tick that hands over a sample runs slower); a process does not.
    ``factory`` is a picklable callable returning the estimator (built in the child,
    e.g. ``functools.partial(make_estimator, models_dir, "lstm")``).
    """

    def __init__(self, factory, *, lockstep: bool = False, latency: int = 1) -> None:
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_serve, args=(factory, child), name="intent-inference", daemon=True)
        self._proc.start()
        self.lockstep, self.latency = lockstep, int(latency)
        self._pending: list[int] = []
        self.latest = None

    def submit(self, tick: int, pos: np.ndarray, vel: np.ndarray, reset: bool = False) -> None:
        self._pending.append(tick)
        self._conn.send((tick, np.array(pos, dtype=float), np.array(vel, dtype=float), reset))

    def _take(self) -> None:
        t, est = self._conn.recv()
        self._pending.remove(t)
        self.latest = est

    def poll(self, tick: int):
        """The estimate in force at ``tick`` (None before the first); never blocks unless lockstep."""
        if not self._proc.is_alive():
            raise RuntimeError("intent inference process died")
        if self.lockstep:
            while self._pending and self._pending[0] <= tick - self.latency:
                self._take()
        else:
            while self._conn.poll():
                self._take()
        return self.latest

    def close(self) -> None:
        try:
            self._conn.send(None)
        except (BrokenPipeError, OSError):
            pass
        self._proc.join(timeout=5.0)
        if self._proc.is_alive():
            self._proc.terminate()
