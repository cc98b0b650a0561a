"""``none``: the plain three-plus-one channels of thesis Sec. 4.3, no stabilisation.

The master applies the delayed slave force as received, F_e^d(t) = F_e(t - d_2)
(4.5); the slave tracks the delayed master signals (4.10)-(4.12). Absolutely stable
only without delay (Lambda of (4.22) goes negative for any d_rt > 0).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from teleop.channel.schemes.base import (
    MasterPort,
    MasterView,
    Scheme,
    SlavePort,
    SlaveReference,
    SlaveView,
    reference_from,
)
from teleop.common.errors import ConfigError
from teleop.common.wire.messages import Message


class PassMasterPort(MasterPort):
    """Applies the delivered slave force unchanged (held between deliveries)."""

    def __init__(self, dof: int) -> None:
        self._zero = np.zeros(dof)

    def feedback(self, msg: Message | None, fresh: bool, view: MasterView, dt: float) -> np.ndarray:
        return self._zero if msg is None else msg.data["F_e"]


class PassSlavePort(SlavePort):
    """Tracks the delivered master signals unchanged."""

    def reference(self, msg: Message, fresh: bool, view: SlaveView, dt: float) -> SlaveReference:
        return reference_from(msg)


class NoScheme(Scheme):
    """Plain channels."""

    name = "none"

    @classmethod
    def from_config(cls, table: Mapping[str, Any], scenario: Any) -> NoScheme:
        extra = sorted(set(table) - {"name"})
        if extra:
            raise ConfigError(f"scheme.{extra[0]}", "unknown key for scheme 'none' (it has none)")
        return cls()

    def master_port(self, dof: int, dt: float) -> MasterPort:
        return PassMasterPort(dof)

    def slave_port(self, dof: int, dt: float) -> SlavePort:
        return PassSlavePort()
