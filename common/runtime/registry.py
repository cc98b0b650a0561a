"""Station factories by role: the station packages fill it, the runtime asks it.

The runtime (:mod:`teleop.common.runtime.node`) runs whatever station a scenario
names without importing the station packages: ``teleop.master`` and ``teleop.slave``
register their factory here when imported (each factory dispatches on
``[master] kind`` / ``[slave] kind`` through its package's own kind registry).
Entry points import the station packages they run.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from teleop.common.errors import TeleopError

__all__ = ["ROLES", "StationFactory", "register_station_factory", "station_factory"]

#: the two roles of a bilateral teleoperation run
ROLES = ("master", "slave")

#: builds a role's station from a validated scenario
StationFactory = Callable[[Any], Any]

_FACTORIES: dict[str, StationFactory] = {}


def register_station_factory(role: str, factory: StationFactory) -> None:
    """Registers the factory of ``role`` (called by the station package at import)."""
    if role not in ROLES:
        raise ValueError(f"unknown role {role!r}; known: {', '.join(ROLES)}")
    _FACTORIES[role] = factory


def station_factory(role: str) -> StationFactory:
    """The registered factory of ``role``.

    Raises:
        TeleopError: no station package registered for the role (import ``teleop.<role>``).
    """
    try:
        return _FACTORIES[role]
    except KeyError:
        raise TeleopError(f"no station factory registered for role {role!r}: "
                          f"import teleop.{role} before building its node") from None
