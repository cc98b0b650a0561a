"""The receiving end of one channel direction: validation, loss, delay, delivery.

Each station owns one :class:`Link` for the direction towards it. A raw packet from
the transport goes through, in order:

1. **validation** (:class:`~teleop.common.wire.messages.MessageCodec`: form, run id,
   bounds; then :class:`~teleop.channel.sanity.Sanity`: sequence window, stamp, step,
   workspace, jumps; then the scheme's own check): a bad message is *rejected*,
   counted by reason, logged, never applied, and moves nothing (not the peer clock,
   not the newest sequence number, not the jump anchor). No packet, whatever its
   bytes, raises out of :meth:`Link.accept`;
2. **duplicate check**: a sequence number already seen is a *duplicate* (the set of
   seen numbers is bounded: the sanity window rejects older ones as *stale*);
3. **loss model**: the direction's :class:`~teleop.channel.loss.LossModel` decides
   from the sequence number whether the packet is *dropped*;
4. **delay model**: the packet is scheduled for delivery at
   ``base + d(seq, t_send)``, where ``base`` is the sender's stamp in lockstep
   (simulated time, exact) and the local arrival time in real time — the control
   step at which the receiver's loop saw the packet — so the wall clocks of two
   machines never need to agree; the transport's own latency adds to the injected
   delay.

Each event logged on ``/channel/rx`` carries the injected delay, the measured one
(delivery time minus the sender's stamp; in real time, minus the packet's send instant
on the common clock of :mod:`teleop.channel.clock_sync`, so it is the injected delay
plus the transport and the receiver's step granularity) and, for deliveries, the
*lateness*: delivery time minus scheduled time (the receiver's step granularity plus
loop jitter).

Delivery policy (:meth:`Link.deliver`): at time ``now`` every packet due is taken;
the one with the highest sequence number is delivered if it is newer than the last
delivered one. Older due packets are *superseded* (normal when the sender runs faster
than the receiver) and a due packet older than one already delivered is *overtaken*
(only delay models that reorder, e.g. jitter, produce it). Neither is applied: the
station always acts on the newest state it has. Note that with independent
per-packet delays newest-wins shrinks the effective delay towards ``d_min``; use
the time-varying model when a scenario means "variable delay".
"""

from __future__ import annotations

import heapq
import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

from teleop.channel.delay import DelayModel
from teleop.channel.loss import LossModel
from teleop.channel.sanity import Sanity
from teleop.common.errors import MessageError
from teleop.common.wire.messages import Message, MessageCodec

__all__ = ["Link", "LinkStats"]

_log = logging.getLogger(__name__)

#: Most rejections logged per reason and second (the rest are only counted).
REJECT_LOG_PER_S = 200

#: Callback receiving one channel event (logged on ``/channel/rx``).
EventSink = Callable[[dict[str, Any]], None]


#: sequence numbers kept for the duplicate check (memory stays flat over long runs): a
#: packet this far behind the newest counts as a duplicate (8 s of reordering at 1 kHz)
SEEN_WINDOW = 8192


@dataclass
class LinkStats:
    """Counters of one direction, as seen by its receiver."""

    received: int = 0
    rejected: int = 0
    duplicate: int = 0
    dropped: int = 0
    delivered: int = 0
    superseded: int = 0
    overtaken: int = 0
    rejected_by_reason: dict[str, int] = field(default_factory=dict)
    #: rejections and duplicates counted but not logged (over :data:`REJECT_LOG_PER_S`)
    unlogged: int = 0

    def as_dict(self) -> dict[str, Any]:
        return {
            "received": self.received, "rejected": self.rejected, "unlogged": self.unlogged,
            "duplicate": self.duplicate,
            "dropped": self.dropped, "delivered": self.delivered, "superseded": self.superseded,
            "overtaken": self.overtaken, "rejected_by_reason": dict(self.rejected_by_reason),
        }


class Link:
    """Receiving end of one direction.

    Args:
        codec: validates incoming messages.
        delay: the direction's delay model.
        loss: the direction's loss model.
        schedule: ``"stamp"`` (lockstep) or ``"arrival"`` (real time), see module doc.
        check: extra validation of the scheme (raises MessageError), or None.
        on_event: sink of channel events, or None.
        sanity: the sequence/time/plausibility checks, or None (none but the codec's).
        seen_cap: most sequence numbers kept for the duplicate check.
    """

    def __init__(self, codec: MessageCodec, delay: DelayModel, loss: LossModel, *,
                 schedule: Literal["stamp", "arrival"],
                 check: Callable[[Message], None] | None = None,
                 on_event: EventSink | None = None, sanity: Sanity | None = None,
                 seen_cap: int = 200_000) -> None:
        self.codec = codec
        self.delay = delay
        self.loss = loss
        self.schedule = schedule
        self._check = check
        self._on_event = on_event
        self._pending: list[tuple[int, int, Message, float]] = []
        self.sanity = sanity
        self._seen_max = -1
        self._seen: set[int] = set()
        self._seen_cap = max(16, seen_cap)
        self._seen_floor = -1
        self._reject_log: dict[str, list[int]] = {}
        self.latest: Message | None = None
        self.latest_delivery_ns: int | None = None
        #: highest stamp [ns] of any valid packet received (lost ones included):
        #: the peer's clock, which lockstep waits on.
        self.peer_clock_ns = -1
        self.peer_done = False
        self.stats = LinkStats()
        #: real time only: the run's start on the common clock [Unix ns], so the
        #: measured delay runs from the packet's send instant (its ``wall`` stamp, on
        #: the same clock, see :mod:`teleop.channel.clock_sync`); None: from its stamp ``t``
        self.wall_origin_ns: int | None = None

    def __repr__(self) -> str:
        return f"Link(schedule={self.schedule!r}, delay={self.delay!r}, loss={self.loss!r})"

    def _event(self, now_ns: int, event: str, seq: int, stamp: float, injected: float,
               measured: float, reason: str = "", lateness: float = float("nan")) -> None:
        if self._on_event is not None:
            self._on_event({"t": now_ns * 1e-9, "seq": seq, "stamp": stamp, "event": event,
                            "injected_delay": injected, "measured_delay": measured,
                            "lateness": lateness, "reason": reason})

    def ingest(self, raw: bytes, arrival_ns: int, clock_ns: int | None = None) -> None:
        """Takes one raw packet from the transport: :meth:`accept` then :meth:`admit`."""
        msg = self.accept(raw, arrival_ns, clock_ns)
        if msg is not None:
            self.admit(msg, arrival_ns)

    def accept(self, raw: bytes, arrival_ns: int, clock_ns: int | None = None) -> Message | None:
        """Validates one raw packet; a rejected one is counted, logged and dropped.

        Also advances :attr:`peer_clock_ns`. Lockstep drivers accept packets as they
        arrive and :meth:`admit` them once simulated time reaches their stamp, so that
        the channel's decisions and logs never depend on real arrival times.

        Args:
            raw: the packet's bytes.
            arrival_ns: local time of arrival [ns] (simulated time in lockstep).
            clock_ns: the receiver's clock for the sanity window, if it differs from
                ``arrival_ns`` (real time: the wall clock since the start, which a
                loop running late does not fall behind).

        Returns:
            The valid message, or None.
        """
        self.stats.received += 1
        try:
            msg = self.codec.decode(raw)
            sanity = self.sanity
            if sanity is not None:
                sanity.check(msg, arrival_ns if clock_ns is None else clock_ns)
            if self._check is not None:
                self._check(msg)
        except MessageError as exc:
            self._reject(arrival_ns, exc.reason, str(exc))  # str(exc) starts with the reason
            return None
        except Exception as exc:  # a bug must not let a packet crash the station
            if self.stats.rejected_by_reason.get("error", 0) < 5:
                _log.warning("a packet raised in the receive path (counted as 'error')", exc_info=True)
            self._reject(arrival_ns, "error", f"error: {type(exc).__name__}: {str(exc)[:80]}")
            return None
        if sanity is not None:
            sanity.commit(msg)
        stamp_ns = round(msg.t * 1e9)
        if stamp_ns > self.peer_clock_ns:
            self.peer_clock_ns = stamp_ns
        return msg

    def _reject(self, now_ns: int, reason: str, text: str) -> None:
        st = self.stats
        st.rejected += 1
        st.rejected_by_reason[reason] = st.rejected_by_reason.get(reason, 0) + 1
        log, skipped = self._may_log(now_ns, reason)
        if log:
            if skipped:
                text = f"{text} (+{skipped} of this reason not logged)"
            self._event(now_ns, "rejected", -1, float("nan"), float("nan"), float("nan"), text)

    def _may_log(self, now_ns: int, what: str) -> tuple[bool, int]:
        """Whether to log one more ``what`` event (rejection reason or ``duplicate``):
        at most :data:`REJECT_LOG_PER_S` per second (a flood must not flood the log
        too); the rest are counted in :attr:`LinkStats.unlogged`, and the next logged
        event says how many went unlogged (returned)."""
        second = now_ns // 1_000_000_000
        window = self._reject_log.get(what)
        if window is None or window[0] != second:
            window = self._reject_log[what] = [second, 0, window[2] if window else 0]
        if window[1] >= REJECT_LOG_PER_S:
            window[2] += 1
            self.stats.unlogged += 1
            return False, 0
        window[1] += 1
        skipped, window[2] = window[2], 0
        return True, skipped

    def admit(self, msg: Message, arrival_ns: int) -> None:
        """Duplicate check, loss model and delay model for one valid message."""
        seq = msg.seq
        if seq in self._seen or seq <= self._seen_floor:
            self.stats.duplicate += 1
            log, skipped = self._may_log(arrival_ns, "duplicate")
            if log:
                self._event(arrival_ns, "duplicate", seq, msg.t, float("nan"), float("nan"),
                            f"+{skipped} duplicates not logged" if skipped else "")
            return
        self._seen.add(seq)
        if seq > self._seen_max:
            self._seen_max = seq
            if len(self._seen) > self._seen_cap:
                floor = seq - self._seen_cap // 2
                self._seen = {s for s in self._seen if s > floor}
                self._seen_floor = floor
        if self.loss.lost(seq):
            self.stats.dropped += 1
            self._event(arrival_ns, "dropped", seq, msg.t, float("nan"), float("nan"))
            return
        d = self.delay.delay(seq, msg.t)
        base = round(msg.t * 1e9) if self.schedule == "stamp" else arrival_ns
        heapq.heappush(self._pending, (base + round(d * 1e9), seq, msg, d))

    def deliver(self, now_ns: int, wall_ns: int | None = None) -> Message | None:
        """Delivers the newest packet due at ``now_ns``, or None if none is new.

        The delivered message also stays in :attr:`latest`.

        Args:
            now_ns: the time deliveries are judged at [ns].
            wall_ns: the real time of the delivery [ns], if it differs (real time):
                lateness and measured delay are logged against it.
        """
        pending = self._pending
        if not pending or pending[0][0] > now_ns:
            return None
        best: tuple[int, int, Message, float] | None = None
        while pending and pending[0][0] <= now_ns:
            item = heapq.heappop(pending)
            if self.latest is not None and item[1] < self.latest.seq:
                self.stats.overtaken += 1
                self._event(now_ns, "overtaken", item[1], item[2].t, item[3], now_ns * 1e-9 - item[2].t)
                continue
            if best is None or item[1] > best[1]:
                if best is not None:
                    self.stats.superseded += 1
                best = item
            else:
                self.stats.superseded += 1
        if best is None:
            return None
        due, seq, msg, d = best
        self.latest = msg
        self.latest_delivery_ns = now_ns
        self.stats.delivered += 1
        at = now_ns if wall_ns is None else wall_ns
        sent = msg.t
        if wall_ns is not None and self.wall_origin_ns is not None and msg.wall_ns > 0:
            sent = (msg.wall_ns - self.wall_origin_ns) * 1e-9
        self._event(now_ns, "delivered", seq, msg.t, d, at * 1e-9 - sent, lateness=(at - due) * 1e-9)
        return msg

    @property
    def pending(self) -> int:
        """Packets scheduled but not yet due."""
        return len(self._pending)
