"""Watchdog: trips after the configured silence, fades, resumes without a jump."""

from __future__ import annotations

import numpy as np
from teleop.common.runtime.watchdog import Watchdog

MS = 1_000_000


def test_trip_fade_resume() -> None:
    wd = Watchdog(timeout_ns=10 * MS, fade_time=0.02, resume_time=0.01)
    assert wd.gain() == 0.0 and wd.state == "waiting"
    gains, events = [], []
    for k in range(200):
        fresh = k < 50 or k >= 120  # silence from 50 ms to 120 ms
        ev = wd.update(k * MS, fresh)
        if ev:
            events.append((k, ev))
        gains.append(wd.gain())
    g = np.array(gains)
    # last delivery at 49 ms: 11 ms of silence > 10 ms at step 60
    assert events == [(0, "resume"), (60, "trip"), (120, "resume")]
    assert g[11] == 1.0 and g[59] == 1.0  # alive, and not yet tripped (10 ms timeout)
    assert 0.0 < g[70] < 1.0  # fading
    assert np.all(np.abs(np.diff(g)) <= 0.1 + 1e-12), "no jump: at most 1 ms / 10 ms per step"
    assert g[82] == 0.0 and g[119] == 0.0  # faded to zero after 20 ms
    assert g[131] == 1.0  # back after 10 ms
    assert wd.trips == 1
