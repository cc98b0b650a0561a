"""The ports: Zenoh key expressions and message schemas, defined once.

Key expressions, under the scenario's ``transport.key_prefix`` (``P``):

- ``P/master/state``: master -> slave, :data:`MASTER_STATE` messages (1 per master step)
- ``P/slave/state``: slave -> master, :data:`SLAVE_STATE` messages (1 per slave step)
- ``P/master/ctl``, ``P/slave/ctl``: control messages (``hello``, ``bye``) of the
  start-up handshake and the orderly end of a run.

Every message is a msgpack map with the envelope fields :data:`ENVELOPE` and the
payload fields of its type; a stability scheme may add scalar fields of its own
(:attr:`teleop.channel.schemes.base.Scheme.master_fields` / ``slave_fields``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

__all__ = [
    "CTL_BYE",
    "CTL_HELLO",
    "ENVELOPE",
    "MASTER_STATE",
    "SCHEMA_VERSION",
    "SLAVE_STATE",
    "Field",
    "Keys",
    "MESSAGE_FIELDS",
    "keys",
]

#: Version of the message schema; a message of another version is rejected.
SCHEMA_VERSION = 2

#: Message type names.
MASTER_STATE = "master_state"
SLAVE_STATE = "slave_state"
CTL_HELLO = "hello"
CTL_BYE = "bye"

#: Envelope fields every message carries: schema version, type, run id (the u64 agreed
#: at the handshake, :mod:`teleop.channel.run_identity`), sequence number (0, 1, 2, ...
#: per sender, unsigned 64-bit on the wire), control step, stamp (sender's time of the
#: state [s], simulated or since the run start) and the send instant [ns] (real time:
#: Unix ns on the run's common clock, the master's, see teleop.channel.clock_sync;
#: lockstep: 0).
ENVELOPE = ("v", "type", "run", "seq", "step", "t", "wall")


@dataclass(frozen=True)
class Field:
    """One payload field.

    Attributes:
        name: field name in the msgpack map.
        kind: ``"vector"`` (``dof`` floats) or ``"scalar"`` (one float).
        bound: which ``[limits]`` bound applies: ``"position"``, ``"velocity"``,
            ``"force"`` or ``"energy"`` (energies: finite, no magnitude bound).
    """

    name: str
    kind: Literal["vector", "scalar"]
    bound: Literal["position", "velocity", "force", "energy"]


#: Payload of each state message type. ``F_ed`` is the delayed slave force the master
#: applied (after the scheme), forwarded to the slave as F_e^dd of (4.12).
MESSAGE_FIELDS: dict[str, tuple[Field, ...]] = {
    MASTER_STATE: (
        Field("x_m", "vector", "position"),
        Field("v_m", "vector", "velocity"),
        Field("F_h", "vector", "force"),
        Field("F_ed", "vector", "force"),
    ),
    SLAVE_STATE: (
        Field("x_s", "vector", "position"),
        Field("v_s", "vector", "velocity"),
        Field("F_e", "vector", "force"),
    ),
}


@dataclass(frozen=True)
class Keys:
    """The key expressions of one run."""

    master_state: str
    slave_state: str
    master_ctl: str
    slave_ctl: str

    def outgoing(self, role: str) -> str:
        """State key a station of ``role`` publishes on."""
        return self.master_state if role == "master" else self.slave_state

    def incoming(self, role: str) -> str:
        """State key a station of ``role`` subscribes to."""
        return self.slave_state if role == "master" else self.master_state

    def ctl_out(self, role: str) -> str:
        return self.master_ctl if role == "master" else self.slave_ctl

    def ctl_in(self, role: str) -> str:
        return self.slave_ctl if role == "master" else self.master_ctl


def keys(prefix: str) -> Keys:
    """The key expressions under ``prefix`` (``transport.key_prefix``)."""
    p = prefix.rstrip("/")
    return Keys(f"{p}/master/state", f"{p}/slave/state", f"{p}/master/ctl", f"{p}/slave/ctl")


def peer_of(role: str) -> str:
    """The other station's role."""
    return "slave" if role == "master" else "master"
