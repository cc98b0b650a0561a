"""The stability-scheme interface: a master port and a slave port at the channel.

A scheme sits between the transport and the stations (the "three-plus-one" channel
of thesis Sec. 4.3). Its **master port** turns the delivered slave message into the
delayed force F_e^d that the master impedance (4.5) receives; its **slave port**
turns the delivered master message into the slave's reference (x_m^d, x_m^d', F_h^d,
F_e^dd) for (4.10)-(4.12). Either port may add scalar fields to the messages it sends
(e.g. energies for time-domain passivity) and validate the fields it receives. The
stations and the transport know nothing of schemes.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any

import numpy as np
from teleop.common.wire.messages import Message

__all__ = ["MasterPort", "MasterView", "Scheme", "SlavePort", "SlaveReference", "SlaveView"]


@dataclass(frozen=True, slots=True)
class MasterView:
    """What the master port sees of its station at the start of a step.

    Attributes:
        x: master position x_m [m], shape (dof,).
        v: master velocity x_m' [m/s], shape (dof,).
        F_h: operator force [N], shape (dof,).
        F_ed: delayed slave force applied in the last step [N], shape (dof,).
    """

    x: np.ndarray
    v: np.ndarray
    F_h: np.ndarray
    F_ed: np.ndarray


@dataclass(frozen=True, slots=True)
class SlaveView:
    """What the slave port sees of its station at the start of a step.

    Attributes:
        x: slave position x_s [m], shape (dof,).
        v: slave velocity x_s' [m/s], shape (dof,).
        F_e: force exerted on the environment [N], shape (dof,).
    """

    x: np.ndarray
    v: np.ndarray
    F_e: np.ndarray


@dataclass(frozen=True, slots=True)
class SlaveReference:
    """The delayed master signals the slave impedance (4.10)-(4.12) uses.

    Attributes:
        x_md: delayed master position x_m^d [m], shape (dof,).
        v_md: delayed master velocity [m/s], shape (dof,).
        F_hd: delayed operator force F_h^d [N], shape (dof,).
        F_edd: twice-delayed slave force F_e^dd the master applied [N], shape (dof,).
    """

    x_md: np.ndarray
    v_md: np.ndarray
    F_hd: np.ndarray
    F_edd: np.ndarray


class MasterPort(ABC):
    """Master side of a scheme."""

    #: names of the numbers :meth:`internals` returns (logged on ``/scheme``)
    internal_fields: tuple[str, ...] = ()

    @abstractmethod
    def feedback(self, msg: Message | None, fresh: bool, view: MasterView, dt: float) -> np.ndarray:
        """The delayed slave force F_e^d the master applies this step [N], shape (dof,).

        Args:
            msg: newest delivered slave message (None before the first).
            fresh: ``msg`` was delivered this step.
            view: the master's state at the start of the step.
            dt: control period [s].
        """

    def outgoing(self, view: MasterView) -> dict[str, float]:
        """Extra fields of the outgoing master message (the scheme's master_fields)."""
        return {}

    def check(self, msg: Message) -> None:
        """Scheme-specific validation of an incoming slave message (raise MessageError)."""

    def internals(self) -> dict[str, float]:
        """Numbers to log on ``/scheme``, keyed by :attr:`internal_fields`."""
        return {}


class SlavePort(ABC):
    """Slave side of a scheme."""

    internal_fields: tuple[str, ...] = ()

    @abstractmethod
    def reference(self, msg: Message, fresh: bool, view: SlaveView, dt: float) -> SlaveReference:
        """The reference the slave tracks this step, from the newest master message."""

    def outgoing(self, view: SlaveView) -> dict[str, float]:
        """Extra fields of the outgoing slave message (the scheme's slave_fields)."""
        return {}

    def check(self, msg: Message) -> None:
        """Scheme-specific validation of an incoming master message (raise MessageError)."""

    def internals(self) -> dict[str, float]:
        return {}


class Scheme(ABC):
    """A stability scheme: a factory of its two ports plus its message fields.

    Attributes:
        name: registry name.
        master_fields: scalar fields the master port adds to master messages.
        slave_fields: scalar fields the slave port adds to slave messages.
    """

    name: str = ""
    master_fields: tuple[str, ...] = ()
    slave_fields: tuple[str, ...] = ()

    @abstractmethod
    def master_port(self, dof: int, dt: float) -> MasterPort:
        """A fresh master port for a master running at period ``dt`` [s]."""

    @abstractmethod
    def slave_port(self, dof: int, dt: float) -> SlavePort:
        """A fresh slave port for a slave running at period ``dt`` [s]."""

    def describe(self) -> dict[str, Any]:
        """Parameters, for logs."""
        return {"name": self.name}

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self.describe().items() if k != "name")
        return f"{type(self).__name__}({args})"


def reference_from(msg: Message) -> SlaveReference:
    """The plain three-plus-one reference carried by a master message."""
    d = msg.data
    return SlaveReference(d["x_m"], d["v_m"], d["F_h"], d["F_ed"])
