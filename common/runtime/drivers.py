"""Clocks that drive a :class:`~teleop.common.runtime.node.StationNode`.

- :func:`lockstep_loop`: deterministic simulated time over a real transport. Before
  step ``k`` (time ``t = k dt``) the node waits until the peer's clock (the highest
  stamp received) reaches ``t``; packets are *accepted* (validated) as they arrive
  and *admitted* to the channel models once simulated time reaches their stamp, so
  every channel decision is taken in simulated time and the same scenario and seed
  give identical logs whatever the real network did. No deadlock: each side only
  waits for the peer to reach its own current time, and each publishes the state of
  the time it has reached.
- :func:`realtime_loop`: wall-clock steps at the configured rate from the common start
  instant of the two stations, paced by polling waits with a short busy tail (a pure
  Python spin starves Zenoh's threads of the GIL); packets are taken at their arrival;
  counts deadline misses (a step that ends after its period) and period jitter.
  The cyclic garbage collector is off inside the loop (everything built before it is
  frozen out of its reach) and runs its youngest generation in the slack after a
  step every :data:`GC_EVERY` steps, so a collection never lands inside a step.
  ``scenario.rt_priority`` (default 10; ``TELEOP_RT_PRIORITY=N`` in the environment
  overrides it) asks Linux for ``SCHED_FIFO`` priority N for the loop's thread and
  N-1 for its log's sender thread (where allowed; a warning otherwise; 0: normal
  scheduling), so other processes on the machine no longer delay its wake-ups, as
  real-time robot controllers do (ros2_control's controller manager asks for
  ``SCHED_FIFO`` 50 the same way);
  ``TELEOP_CPUS_MASTER=0`` / ``TELEOP_CPUS_SLAVE=1`` (comma-separated CPU numbers) pin
  the loop's thread to those CPUs (its caches stay warm between steps).
- :class:`LockstepInbox` is shared by the lockstep loop and the in-process runner
  so both make the same admissions.
"""

from __future__ import annotations

import gc
import logging
import math
import os
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from teleop.channel.clock_sync import TimeBase
from teleop.channel.transport import Transport
from teleop.common.errors import ConfigError, TeleopError
from teleop.common.runtime.node import StationNode
from teleop.common.scenario.config import Scenario
from teleop.common.wire.messages import Message

__all__ = ["LockstepInbox", "LockstepTimeout", "LogHistogram", "LoopStats", "StartMissed", "lockstep_loop",
           "realtime_loop"]


class LockstepTimeout(TeleopError, TimeoutError):
    """The peer did not reach the awaited simulated time within the wall timeout."""


class LockstepInbox:
    """Accepted packets waiting for simulated time to reach their stamp."""

    def __init__(self, node: StationNode) -> None:
        self.node = node
        self._queue: list[Message] = []

    def feed(self, packets: list[bytes], now_ns: int) -> None:
        """Validates arriving packets (rejections logged at ``now_ns``)."""
        link = self.node.link
        for raw in packets:
            msg = link.accept(raw, now_ns)
            if msg is not None:
                self._queue.append(msg)

    def admit_until(self, t_ns: int) -> None:
        """Admits, in sequence order, every queued packet stamped at or before ``t_ns``."""
        q = self._queue
        if not q:
            return
        q.sort(key=lambda m: m.seq)
        link = self.node.link
        keep = []
        for m in q:
            stamp = round(m.t * 1e9)
            if stamp <= t_ns:
                link.admit(m, stamp)
            else:
                keep.append(m)
        self._queue = keep


class LogHistogram:
    """Quantiles of a run-long stream of durations in constant memory.

    Log-spaced bins of 1 % relative width from ``lo`` to ``hi`` (values outside are
    clamped into the end bins; the exact maximum is kept apart), so memory stays flat
    however long the run and a quantile is within 1 % of the exact one.
    """

    def __init__(self, lo: float = 1e-8, hi: float = 100.0, rel: float = 0.01) -> None:
        self.lo = lo
        self._inv_log = 1.0 / math.log1p(rel)
        self._base = (1.0 + rel)
        self.counts = np.zeros(int(math.log(hi / lo) * self._inv_log) + 2, dtype=np.int64)
        self.n = 0
        self.max = 0.0

    def add(self, x: float) -> None:
        x = abs(x)
        if x > self.max:
            self.max = x
        i = int(math.log(x / self.lo) * self._inv_log) + 1 if x > self.lo else 0
        self.counts[min(i, len(self.counts) - 1)] += 1
        self.n += 1

    def quantile(self, q: float) -> float:
        """The ``q`` quantile (0..1), 0 when empty; the upper edge of its bin, at most the max."""
        if self.n == 0:
            return 0.0
        i = int(np.searchsorted(np.cumsum(self.counts), q * self.n, side="left"))
        return min(self.max, self.lo * self._base ** i) if i > 0 else min(self.max, self.lo)


@dataclass
class LoopStats:
    """Timing of a run, in constant memory (the per-step figures are in the log's
    ``/loop`` topic; here only their distributions).

    Attributes:
        steps: control steps run.
        wall_s: wall time of the loop [s].
        deadline_misses: steps that ended after their period (real time).
        step_times: distribution of each step's work [s].
        period_errors: distribution of |start of each step minus its target| [s] (real time).
        cpu_times: distribution of each step's CPU time on the loop's thread [s] (real time).
        waits: time spent waiting for the peer [s] (lockstep).
        scheduling: the loop thread's scheduling (real time): ``"SCHED_FIFO N"``, or
            ``"normal"`` (not asked, or not granted: the log says why).
    """

    steps: int = 0
    wall_s: float = 0.0
    deadline_misses: int = 0
    step_times: LogHistogram = field(default_factory=LogHistogram)
    period_errors: LogHistogram = field(default_factory=LogHistogram)
    cpu_times: LogHistogram = field(default_factory=LogHistogram)
    waits: float = 0.0
    cpu_s: float = 0.0
    scheduling: str = "normal"

    def as_dict(self) -> dict[str, Any]:
        st, pe = self.step_times, self.period_errors
        return {"steps": self.steps, "wall_s": self.wall_s, "deadline_misses": self.deadline_misses,
                "deadline_miss_ratio": self.deadline_misses / max(1, self.steps),
                "step_time_p50_s": st.quantile(0.5),
                "step_time_p99_s": st.quantile(0.99),
                "period_jitter_p99_s": pe.quantile(0.99),
                "period_jitter_max_s": pe.max, "wait_s": self.waits,
                "step_cpu_p50_s": self.cpu_times.quantile(0.5), "step_cpu_p99_s": self.cpu_times.quantile(0.99),
                "step_cpu_mean_s": self.cpu_s / max(1, self.steps),
                "steps_per_s": self.steps / self.wall_s if self.wall_s > 0 else 0.0,
                "scheduling": self.scheduling}


def n_steps(node: StationNode) -> int:
    """Steps of the run: duration / period."""
    return int(round(node.scenario.scenario.duration * 1e9)) // node.period_ns


def lockstep_loop(node: StationNode, transport: Transport, *, timeout_s: float) -> LoopStats:
    """Runs the node in lockstep with its peer over ``transport``.

    Raises:
        LockstepTimeout: the peer stopped advancing for ``timeout_s`` of wall time.
    """
    stats = LoopStats()
    inbox = LockstepInbox(node)
    steps = n_steps(node)
    t_start = time.perf_counter()
    node.publish()
    link = node.link
    rec = node.recorder
    rec.defer()  # as in real time (the same log either way): each step's records after it
    try:
        _lockstep_steps(node, transport, inbox, steps, timeout_s, stats)
    finally:
        rec.defer(False)
    stats.wall_s = time.perf_counter() - t_start
    return stats


def _lockstep_steps(node: StationNode, transport: Transport, inbox: LockstepInbox, steps: int, timeout_s: float,
                    stats: LoopStats) -> None:
    link = node.link
    rec = node.recorder
    for _ in range(steps):
        t_ns = node.k * node.period_ns
        inbox.feed(transport.drain(), t_ns)
        if link.peer_clock_ns < t_ns:
            w0 = time.perf_counter()
            while link.peer_clock_ns < t_ns:
                if not transport.wait(timeout_s):
                    if transport.peer_done:
                        break
                    raise LockstepTimeout(
                        f"{node.role}: peer clock stuck at {link.peer_clock_ns * 1e-9:.4f} s, "
                        f"waiting for {t_ns * 1e-9:.4f} s (no packet for {timeout_s:g} s)")
                inbox.feed(transport.drain(), t_ns)
            stats.waits += time.perf_counter() - w0
        inbox.admit_until(t_ns)
        s0 = time.perf_counter()
        node.step()
        stats.step_times.add(time.perf_counter() - s0)
        stats.steps += 1
        rec.commit()


def _fine_timer_slack() -> None:
    """Asks Linux for 10 us timer slack (default 50 us), so sleeps end close to their
    deadline and the busy tail can stay short; a no-op elsewhere."""
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(29, 10_000, 0, 0, 0)  # PR_SET_TIMERSLACK
    except (OSError, AttributeError):
        pass


class StartMissed(TeleopError, RuntimeError):
    """The loop was ready only after the agreed common start instant."""


#: how often the real-time loop looks for packets while it waits for its next step [ns]
POLL_NS = 500_000
#: the real-time loop runs the collector's youngest generation after every this many steps
GC_EVERY = 64

_log = logging.getLogger(__name__)


def rt_priority(scenario: Scenario) -> int:
    """The real-time loop's ``SCHED_FIFO`` priority: ``TELEOP_RT_PRIORITY`` if set, else
    ``scenario.rt_priority`` (0: normal scheduling).

    Raises:
        ConfigError: ``TELEOP_RT_PRIORITY`` is not an integer in 0..98.
    """
    env = os.environ.get("TELEOP_RT_PRIORITY", "")
    if not env:
        return scenario.scenario.rt_priority
    try:
        p = int(env)
    except ValueError:
        p = -1
    if not 0 <= p <= 98:
        raise ConfigError("TELEOP_RT_PRIORITY", f"must be an integer in 0..98, got {env!r}")
    return p


def _realtime_priority(node: StationNode) -> str:
    """``SCHED_FIFO`` at :func:`rt_priority` for the loop's thread, and one below it for
    the log's background sender or writer thread (a thread preempted while it holds the
    GIL would stall the loop), where allowed; CPU affinity from ``TELEOP_CPUS_ROLE``.
    Returns the loop thread's scheduling (:attr:`LoopStats.scheduling`)."""
    cpus = os.environ.get(f"TELEOP_CPUS_{node.role.upper()}", "")
    if cpus:
        try:
            os.sched_setaffinity(0, {int(c) for c in cpus.split(",")})
        except (AttributeError, OSError, ValueError) as exc:
            _log.warning("TELEOP_CPUS_%s=%s: affinity not set (%s)", node.role.upper(), cpus, exc)
    p = rt_priority(node.scenario)
    if not p:
        return "normal"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(p))
    except (AttributeError, OSError, ValueError) as exc:
        _log.warning("%s: SCHED_FIFO %d not granted, normal scheduling (%s; set scenario.rt_priority = 0 "
                     "to not ask)", node.role, p, exc)
        return "normal"
    log = node.recorder.log
    tid = getattr(log, "writer_thread_id", None) if log is not None else None
    if tid is not None:
        try:
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(max(1, p - 1)))
        except OSError as exc:
            _log.warning("%s: the log's sender thread keeps normal scheduling (%s)", node.role, exc)
    return f"SCHED_FIFO {p}"


def _wait_polling(transport: Transport, node: StationNode, clock: Any, start: int, until: int) -> None:
    """Waits until ``until`` (on ``clock``), ingesting each packet at its arrival time:
    the transport is polled every :data:`POLL_NS` of the wait (a few wake-ups per
    period, not a spin), so a packet's arrival is known to that much rather than to
    the receiver's period."""
    link = node.link
    while (remaining := until - clock()) > 0:
        time.sleep(min(remaining, POLL_NS) * 1e-9)
        packets = transport.drain()
        if packets:
            arrival = clock() - start
            for raw in packets:
                link.ingest(raw, arrival)


def realtime_loop(node: StationNode, transport: Transport, *, time_base: TimeBase | None = None,
                  spin_s: float = 8e-5) -> LoopStats:
    """Runs the node on the wall clock at its rate.

    Step ``k`` starts at ``start + k dt``, where ``start`` is the common start instant
    of ``time_base`` (both stations start together, so run time ``t`` means the same on
    both; see :mod:`teleop.channel.clock_sync`), or now when None. Between steps the
    loop waits polling the transport, and ingests each packet at its real arrival time
    (to the 0.5 ms of the poll); until ``spin_s`` before the step it then yields in a
    short busy tail. Deliveries are judged on the control grid ``k dt`` (a packet that
    arrived at ``a`` with delay ``d`` is delivered at the first step at or after
    ``a + d``); the logged lateness is the real start of the delivering step minus
    that schedule, and the measured delay runs from the packet's send instant on the
    common clock. The station integrates its nominal period.

    Raises:
        StartMissed: the loop was ready only after the agreed start instant.
    """
    stats = LoopStats()
    # Objects made during set-up (modules, models, sessions) never need the cyclic
    # collector again: freezing them keeps its passes short; inside the loop it runs
    # only in the slack after a step (GC_EVERY).
    gc.collect()
    gc.freeze()
    gc_was_on = gc.isenabled()
    gc.disable()
    _fine_timer_slack()
    stats.scheduling = _realtime_priority(node)
    # The interpreter's switch interval stays at CPython's 5 ms: measured with
    # tests/test_processes.py's real-time run on the loaded 2-core machine, 0.1 ms gave
    # 9-22 % deadline misses in 5 of 6 runs, 5 ms none over 5 % in 6 of 6 (the
    # forced GIL hand-overs cost the loop more than the waits they cut).
    node.recorder.defer()  # records are encoded in the slack after each step
    try:
        return _realtime_steps(node, transport, time_base, spin_s, stats)
    finally:
        node.recorder.defer(False)
        if gc_was_on:
            gc.enable()


def _realtime_steps(node: StationNode, transport: Transport, time_base: TimeBase | None, spin_s: float,
                    stats: LoopStats) -> LoopStats:
    steps = n_steps(node)
    period = node.period_ns
    link = node.link
    rec = node.recorder
    clock = time.perf_counter_ns
    cpu = time.thread_time_ns
    pump = getattr(rec.log, "pump", None)
    if time_base is None:
        start = clock()
        origin = time.time_ns()
    else:
        # The common clock (the master's) mapped once onto the monotonic one that paces.
        now_ref, now_mono = time_base.reference_now_ns(), clock()
        start = now_mono + (time_base.start_ns - now_ref)
        origin = time_base.start_ns
        late = now_mono - start
        if late > 0:
            raise StartMissed(f"{node.role}: ready {late * 1e-6:.1f} ms after the common start instant")
        link.wall_origin_ns = origin
        rec.log_origin_ns = origin
    node.wall_clock_ns = lambda: origin + (clock() - start)
    while clock() < start:
        time.sleep(max(0.0, (start - clock()) * 1e-9 - spin_s))
    node.publish()
    for k in range(steps):
        target = start + k * period
        _wait_polling(transport, node, clock, start, target - round(spin_s * 1e9))
        rec.commit()  # what the wait logged (packets ingested), before the busy tail
        while clock() < target:
            time.sleep(0)
        s0 = clock()
        c0 = cpu()
        for raw in transport.drain():
            link.ingest(raw, s0 - start)
        node.step(wall_ns=s0 - start)
        c1 = cpu()
        s1 = clock()
        miss = s1 > target + period
        err = (s0 - target) * 1e-9
        stats.step_times.add((s1 - s0) * 1e-9)
        stats.period_errors.add(err)
        stats.cpu_times.add((c1 - c0) * 1e-9)
        stats.cpu_s += (c1 - c0) * 1e-9
        stats.deadline_misses += miss
        stats.steps += 1
        rec.write("/loop", (k + 1) * period, {"t": (k + 1) * period * 1e-9, "step_time": (s1 - s0) * 1e-9,
                                              "period_error": err, "deadline_miss": bool(miss),
                                              "cpu_time": (c1 - c0) * 1e-9})
        rec.commit()  # the step's records, encoded in the slack after it
        if pump is not None:
            pump()  # the log's bytes to its writer process
        if k % GC_EVERY == GC_EVERY - 1:
            gc.collect(0)
    stats.wall_s = (clock() - start) * 1e-9
    return stats
