"""Versions and scenario recorded as MCAP metadata, so a log says exactly what ran."""

from __future__ import annotations

import platform
from importlib import metadata

from teleop.common.scenario.config import Scenario

__all__ = ["log_metadata", "versions"]


def versions() -> dict[str, str]:
    """Versions of Python and the packages a run depends on."""
    out = {"python": platform.python_version()}
    for dist in ("teleop", "numpy", "scipy", "eclipse-zenoh", "mujoco", "pin", "msgpack", "mcap"):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[dist] = "absent"
    return out


def log_metadata(scenario: Scenario) -> dict[str, dict[str, str]]:
    """Metadata records of a station log: the scenario (source and resolved) and versions."""
    return {"scenario": {"name": scenario.scenario.name, "toml": scenario.source,
                         "resolved": scenario.to_json()},
            "versions": versions()}
