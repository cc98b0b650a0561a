"""Where a station node writes what it logs: an MCAP file, memory, or both.

MCAP ``log_time`` is the run time plus :attr:`Recorder.log_origin_ns` (the common
start instant, Unix ns, in real time; 0 in simulated time); the ``t`` fields are run
time. Topics and fields (times [s], vectors of length dof) — the MCAP schema and the
in-memory columns are the same, so metrics read either:

- ``/master/state``: t, seq, x_m, v_m, F_h, F_fb, x_ref — also the send record: the
  state at stamp ``t`` went out as packet ``seq``
- ``/slave/state``: t, seq, x_s, v_s, F_e, x_ref, contact
- ``/channel/rx``: t, seq, stamp, event, injected_delay, measured_delay, lateness, reason
- ``/scheme``: t plus the scheme port's internal fields
- ``/watchdog``: t, event, silence
- ``/loop``: t, step_time, period_error, deadline_miss, cpu_time (the step's CPU time
  on the loop's thread) (real-time runs)
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from teleop.common.runtime.mcaplog import McapLog

__all__ = ["Recorder", "STATE_TOPICS"]

STATE_TOPICS: dict[str, dict[str, str]] = {
    "/master/state": {"t": "number", "seq": "integer", "x_m": "array", "v_m": "array", "F_h": "array",
                      "F_fb": "array", "x_ref": "array"},
    "/slave/state": {"t": "number", "seq": "integer", "x_s": "array", "v_s": "array", "F_e": "array",
                     "x_ref": "array", "contact": "boolean"},
    # stamp and delays are null where undefined: a rejected packet has no stamp, a lost
    # one no delay, only a delivered one a lateness
    "/channel/rx": {"t": "number", "seq": "integer", "stamp": "number_or_null", "event": "string",
                    "injected_delay": "number_or_null", "measured_delay": "number_or_null",
                    "lateness": "number_or_null", "reason": "string"},
    "/watchdog": {"t": "number", "event": "string", "silence": "number"},
    "/loop": {"t": "number", "step_time": "number", "period_error": "number",
              "deadline_miss": "boolean", "cpu_time": "number"},
}


class Recorder:
    """Fan-out of logged records to an MCAP log and/or in-memory columns, and to any
    sinks added (:meth:`add_sink`: the live view, :mod:`teleop.common.runtime.live`).

    Args:
        log: the MCAP log, or None.
        memory: keep every record in memory (:meth:`columns`), for metrics.
        topics: topic -> field types (``/scheme`` fields added by the node).
    """

    def __init__(self, log: McapLog | None, memory: bool, topics: Mapping[str, Mapping[str, str]]) -> None:
        self.log = log
        self.memory = memory
        #: added to the run time [ns] to give MCAP ``log_time``: the common start
        #: instant (Unix ns) in real time, 0 in simulated time
        self.log_origin_ns = 0
        self._rows: dict[str, list[Mapping[str, Any]]] = {t: [] for t in topics}
        self.topics = {t: dict(p) for t, p in topics.items()}
        self._sinks: list[Any] = []
        #: deferred writes (:meth:`defer`), in write order; None: written at once
        self._deferred: list[tuple[str, int, Mapping[str, Any]]] | None = None
        if log is not None:
            for topic, props in topics.items():
                log.add_topic(topic, props)

    def write(self, topic: str, time_ns: int, payload: Mapping[str, Any]) -> None:
        """Records one message on ``topic`` at run time ``time_ns`` (at the next
        :meth:`commit` while deferred)."""
        deferred = self._deferred
        if deferred is not None:
            deferred.append((topic, time_ns, payload))
            return
        self._write(topic, time_ns, payload)

    def defer(self, on: bool = True) -> None:
        """Defers every :meth:`write` to the next :meth:`commit` (``on``), or writes what
        is deferred and writes at once again (``on=False``).

        The real-time loop defers the encoding of a step's records to its slack after
        the step: a payload must then stay unchanged until the commit, which the loop
        makes right after each step and each wait (the station's next step is what
        changes its state). The same records in the same order: the same log.
        """
        if on:
            if self._deferred is None:
                self._deferred = []
        else:
            self.commit()
            self._deferred = None

    def commit(self) -> None:
        """Writes the deferred records, in the order they were written."""
        deferred = self._deferred
        if deferred:
            self._deferred = []
            write = self._write
            for topic, time_ns, payload in deferred:
                write(topic, time_ns, payload)

    def _write(self, topic: str, time_ns: int, payload: Mapping[str, Any]) -> None:
        if self.log is not None:
            self.log.write(topic, time_ns + self.log_origin_ns, payload)
        if self.memory:
            self._rows[topic].append(payload)
        for sink in self._sinks:
            sink.write(topic, time_ns + self.log_origin_ns, payload)

    def add_sink(self, sink: Any) -> None:
        """Also hands every record to ``sink.write(topic, log_time_ns, payload)`` (after
        the log; the sink must not block), declaring the topics with ``sink.add_topics``."""
        sink.add_topics(self.topics)
        self._sinks.append(sink)

    def columns(self, topic: str) -> dict[str, np.ndarray]:
        """In-memory records of ``topic`` as columns (vectors stacked to (N, dof))."""
        rows = self._rows.get(topic, [])
        if not rows:
            return {}
        return {k: np.array([r[k] for r in rows]) for k in rows[0]}

    def close(self) -> None:
        self.defer(False)
        if self.log is not None:
            self.log.close()
