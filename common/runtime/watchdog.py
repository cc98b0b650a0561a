"""Station watchdog: what a station does when its peer falls silent.

The watchdog tracks the time since the last *delivered* valid message. After
``timeout`` of silence it trips; its :meth:`Watchdog.gain` then fades linearly from
its current value to 0 over ``fade_time``; when messages return it ramps back to 1
over ``resume_time``. Before the first message the gain is 0 (a station starts held).

The stations use the gain so that nothing jumps: the master multiplies its feedback
force by it (fading the force to zero), the slave blends between a held reference
(its last one, standing still, with extra damping) and the live reference.
"""

from __future__ import annotations

from typing import Literal

__all__ = ["Watchdog"]

State = Literal["waiting", "ok", "tripped", "resuming"]


class Watchdog:
    """Silence detector with a smooth gain.

    Args:
        timeout_ns: silence that trips it [ns].
        fade_time: fade-out duration [s].
        resume_time: ramp-in duration [s].
    """

    def __init__(self, timeout_ns: int, fade_time: float, resume_time: float) -> None:
        self.timeout_ns = timeout_ns
        self._fade_ns = max(1, round(fade_time * 1e9))
        self._resume_ns = max(1, round(resume_time * 1e9))
        self.state: State = "waiting"
        self._last_ns: int | None = None
        self._gain = 0.0
        self._g0 = 0.0
        self._since = 0
        self.trips = 0

    def __repr__(self) -> str:
        return (f"Watchdog(timeout={self.timeout_ns * 1e-9:g}s, fade={self._fade_ns * 1e-9:g}s, "
                f"resume={self._resume_ns * 1e-9:g}s)")

    def update(self, now_ns: int, fresh: bool) -> str | None:
        """Advances to ``now_ns``; ``fresh`` when a message was delivered this step.

        Returns:
            ``"trip"`` or ``"resume"`` when the state changed that way, else None.
        """
        event = None
        if fresh:
            self._last_ns = now_ns
            if self.state in ("waiting", "tripped"):
                self.state, self._g0, self._since = "resuming", self._gain, now_ns
                event = "resume"
        elif self._last_ns is not None and self.state in ("ok", "resuming") \
                and now_ns - self._last_ns > self.timeout_ns:
            self.state, self._g0, self._since = "tripped", self._gain, now_ns
            self.trips += 1
            event = "trip"
        if self.state == "resuming":
            frac = (now_ns - self._since) / self._resume_ns
            self._gain = min(1.0, self._g0 + (1.0 - self._g0) * frac)
            if self._gain >= 1.0:
                self.state = "ok"
        elif self.state == "tripped":
            frac = (now_ns - self._since) / self._fade_ns
            self._gain = max(0.0, self._g0 * (1.0 - frac))
        elif self.state == "ok":
            self._gain = 1.0
        return event

    def gain(self) -> float:
        """Current gain in [0, 1]: 1 with a live peer, 0 when held."""
        return self._gain

    def silence_ns(self, now_ns: int) -> int:
        """Time since the last delivered message [ns] (-1 before the first)."""
        return -1 if self._last_ns is None else now_ns - self._last_ns
