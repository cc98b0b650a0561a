"""Sequence, time and physical sanity of a received state, before anything uses it.

The codec (:mod:`teleop.common.wire.messages`) has checked the message's form, its run
id and the magnitude bounds. :class:`Sanity` then checks what a single message cannot
show by itself, with a few integer and float comparisons (the receive path runs at the
control rate and under floods):

1. ``step``: the node sends one packet per control step, so ``step == seq``;
2. ``horizon``: ``seq`` within the run (at most the sender's steps in ``duration``);
3. ``stamp``: ``t`` agrees with ``step`` and the sender's period within 1 us;
4. ``future`` / ``stale``: the stamp ``seq T_peer`` lies within
   ``[now - lag, now + lead]`` of the receiver's clock (see
   :class:`~teleop.common.scenario.safety.SafetyLimits`). This is the window of
   acceptable sequence numbers: rate x (clock skew + latency), anchored at the
   receiver's clock rather than at the last accepted packet, so no packet can push
   it forward (lock-out) and a genuine sender comes back after any outage;
5. ``workspace``: every position inside the box around the start pose;
6. ``jump``: the position moved from the last accepted state by at most
   ``v_max |dt| + margin`` (the anchor starts at the start pose, 0, at seq 0).

A failing packet raises :class:`~teleop.common.errors.MessageError` with that reason;
the link counts, logs and drops it, and it moves nothing (:meth:`Sanity.commit` is
called only for packets that passed every check, the scheme's included).
"""

from __future__ import annotations

from teleop.common.errors import MessageError
from teleop.common.wire.messages import Message

__all__ = ["JUMP_MARGIN", "Sanity"]

#: position margin of the jump check [m]
JUMP_MARGIN = 0.005
#: tolerance of the stamp against step x period [s]
_STAMP_TOL = 1e-6


class Sanity:
    """Checks of one receiving direction.

    Args:
        position: name of the position field (``x_m`` or ``x_s``).
        peer_period_ns: the sender's control period [ns].
        peer_steps: the sender's steps in the run.
        lead_ns: how far ahead of the receiver's clock a stamp may be [ns].
        lag_ns: how far behind it [ns].
        workspace: half-width of the box around the start pose [m].
        velocity: speed limit [m/s].
        dof: vector length.
    """

    def __init__(self, *, position: str, peer_period_ns: int, peer_steps: int, lead_ns: int,
                 lag_ns: int, workspace: float, velocity: float, dof: int) -> None:
        self.position = position
        self.period_ns = peer_period_ns
        self.period = peer_period_ns * 1e-9
        self.max_seq = peer_steps
        self.lead_ns = lead_ns
        self.lag_ns = lag_ns
        self.workspace = workspace
        self.velocity = velocity
        self._v_per_seq = velocity * self.period
        self._anchor_seq = 0
        self._anchor_x = [0.0] * dof

    def __repr__(self) -> str:
        return (f"Sanity(workspace=±{self.workspace:g} m, v_max={self.velocity:g} m/s, "
                f"window=[-{self.lag_ns * 1e-9:g}, +{self.lead_ns * 1e-9:g}] s, max_seq={self.max_seq})")

    def window(self, now_ns: int) -> tuple[int, int]:
        """Lowest and highest sequence numbers accepted at ``now_ns``."""
        return -(-(now_ns - self.lag_ns) // self.period_ns), (now_ns + self.lead_ns) // self.period_ns

    def check(self, msg: Message, now_ns: int) -> None:
        """Raises MessageError when ``msg`` fails a check (see the module docstring)."""
        seq = msg.seq
        if msg.step != seq:
            raise MessageError("step", f"step {msg.step} != seq {seq}")
        if seq > self.max_seq:
            raise MessageError("horizon", f"seq {seq} beyond the run's {self.max_seq} steps")
        if not abs(msg.t - seq * self.period) <= _STAMP_TOL:
            raise MessageError("stamp", f"t = {msg.t!r} s != seq x {self.period:g} s")
        stamp_ns = seq * self.period_ns
        if stamp_ns > now_ns + self.lead_ns:
            raise MessageError("future", f"stamp {stamp_ns * 1e-9:.4f} s ahead of {now_ns * 1e-9:.4f} s")
        if stamp_ns < now_ns - self.lag_ns:
            raise MessageError("stale", f"stamp {stamp_ns * 1e-9:.4f} s behind {now_ns * 1e-9:.4f} s")
        w = self.workspace
        allowed = abs(seq - self._anchor_seq) * self._v_per_seq + JUMP_MARGIN
        for xi, ai in zip(msg.data[self.position].tolist(), self._anchor_x):
            if not -w <= xi <= w:
                raise MessageError("workspace", f"{self.position} = {xi:g} outside ±{w:g} m")
            if abs(xi - ai) > allowed:
                raise MessageError("jump", f"{self.position} moved {abs(xi - ai):g} m in "
                                           f"{abs(seq - self._anchor_seq)} periods (> {allowed:g})")

    def commit(self, msg: Message) -> None:
        """Takes an accepted packet as the anchor of the jump check if it is the newest."""
        if msg.seq > self._anchor_seq:
            self._anchor_seq = msg.seq
            self._anchor_x = msg.data[self.position].tolist()
