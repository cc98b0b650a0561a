"""Shared fixtures: scenarios with overrides, and two real station processes."""

from __future__ import annotations

import uuid
from pathlib import Path

import pytest
from teleop.demo import free_port, loopback_overrides, run_pair


@pytest.fixture
def station_pair(tmp_path: Path):
    """Runs master and slave as two real processes over Zenoh on a free loopback port."""

    def run(overrides: list[str], out: Path | None = None, timeout_s: float = 120.0,
            scenario_path: str | None = None):
        out = out or tmp_path / uuid.uuid4().hex[:6]
        ov = list(overrides) + loopback_overrides(free_port(), f"teleop/test-{uuid.uuid4().hex[:8]}")
        rc_m, rc_s, text = run_pair(scenario_path, ov, out, timeout_s=timeout_s)
        assert rc_m == 0 and rc_s == 0, f"stations failed (master {rc_m}, slave {rc_s}):\n{text}"
        return out

    return run
