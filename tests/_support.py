"""Helpers shared by the tests (imported as ``_support``)."""

from __future__ import annotations

from teleop.common.runtime.scenario import load_scenario
from teleop.common.scenario.config import Scenario

#: A short press scenario (approach 1 s, hold 2.5 s): contact settles by 2.5 s.
SHORT_PRESS = ["scenario.duration=5.0", "master.operator.start_delay=0.2",
               "master.operator.approach_time=1.0", "master.operator.hold_time=2.5",
               "master.operator.release_time=1.0"]


def make_scenario(*overrides: str, path: str | None = None) -> Scenario:
    """A validated scenario: the built-in defaults (or ``path``) plus overrides."""
    return load_scenario(path, list(overrides))
