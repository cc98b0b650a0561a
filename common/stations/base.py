"""Station interfaces: what the node drives, whatever the station is made of.

A station is a plant plus its local controller, seen through its ports: state in,
command out, ``step(t, dt, ...)``. The ``ideal`` stations of the skeleton *are* the
impedances their local controllers enforce (thesis Sec. 4.4: master (4.5), slave
(4.10)); the MPSMC-driven MuJoCo arms replace them behind the same interface without
touching the channel.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping
from typing import Any

import numpy as np
from teleop.channel.schemes.base import MasterView, SlaveReference, SlaveView
from teleop.common.errors import ConfigError

__all__ = ["MasterStation", "SlaveStation", "StationExtras", "build_station"]


class StationExtras:
    """Optional extra logs of a station, beside its ``/master/state`` or ``/slave/state``.

    Attributes:
        extra_topics: topic -> field types (:data:`teleop.common.runtime.mcaplog.FIELD_TYPES`)
            of the station's own topics (e.g. an arm's joint states and torques);
            topics under ``/loop`` hold wall-clock measurements and are logged in real
            time only (as ``/loop``), so lockstep logs stay identical between runs.
    """

    extra_topics: Mapping[str, Mapping[str, str]] = {}

    def extra_records(self) -> list[tuple[str, Mapping[str, Any]]]:
        """(topic, payload) of this step's extra records, in :attr:`extra_topics`."""
        return []

    def close(self) -> None:
        """Releases what the station holds (a viewer, a renderer); default: nothing."""


class MasterStation(StationExtras, ABC):
    """Master device driven by the operator and the delayed slave force."""

    dof: int

    @abstractmethod
    def view(self) -> MasterView:
        """State at the start of the next step (x_m, x_m', F_h, applied F_e^d)."""

    @abstractmethod
    def step(self, t: float, dt: float, F_ed: np.ndarray) -> None:
        """Advances from ``t`` to ``t + dt`` [s] applying the delayed slave force F_e^d [N]."""

    @abstractmethod
    def record(self) -> dict[str, Any]:
        """Logged state: t, x_m, v_m, F_h, F_fb (= k_f F_e^d applied), x_ref."""


class SlaveStation(StationExtras, ABC):
    """Slave device tracking the delayed master, in contact with its environment."""

    dof: int

    @abstractmethod
    def view(self) -> SlaveView:
        """State at the start of the next step (x_s, x_s', F_e)."""

    @abstractmethod
    def step(self, t: float, dt: float, ref: SlaveReference, extra_damping: float) -> None:
        """Advances from ``t`` to ``t + dt`` tracking ``ref``; ``extra_damping`` [Ns/m]
        is the watchdog's hold damping."""

    @abstractmethod
    def record(self) -> dict[str, Any]:
        """Logged state: t, x_s, v_s, F_e, x_ref (k_p x_m^d), contact."""


def build_station(role: str, kinds: Mapping[str, type], scenario: Any) -> Any:
    """The station of ``role`` that ``[ROLE] kind`` names, from that role's kind registry.

    Raises:
        ConfigError: an unknown kind (the message lists the known ones), or options
            given to a kind that takes none (``takes_options = False``).
    """
    cfg = getattr(scenario, role)
    kind = cfg.kind
    if kind not in kinds:
        raise ConfigError(f"{role}.kind", f"unknown station kind {kind!r}; known: {', '.join(sorted(kinds))}")
    cls = kinds[kind]
    if cfg.options and not getattr(cls, "takes_options", True):
        raise ConfigError(f"{role}.options.{next(iter(cfg.options))}",
                          f"station kind {kind!r} takes no options (remove [{role}.options])")
    return cls(scenario)
