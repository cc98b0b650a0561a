"""One time base for both stations: clock offset by ping-pong, and a common start.

After the handshake (:meth:`teleop.channel.transport.ZenohTransport.handshake`) the
slave measures the offset of its clock against the master's, NTP-style, over the
control keys: it sends ``ping`` (its send time ``t1``), the master answers ``pong``
with its receive and send times ``t2``, ``t3``, the slave notes ``t4`` on receipt.
One exchange gives (all times in ns, each on its own station's clock)

    round trip      rtt    = (t4 - t1) - (t3 - t2)
    offset          theta  = ((t2 - t1) + (t3 - t4)) / 2     (master clock - slave clock)

and the true offset lies within ``theta +- rtt / 2`` whatever the asymmetry of the two
paths (each one-way time is >= 0 and they add up to ``rtt``). Of several exchanges the
one with the smallest round trip is kept (its bound is the tightest). The slave sends
the result (``sync``); the master then picks the common start instant, a short lead
after now on its clock, and sends it (``start``). The master's clock is the reference:
run time ``t`` is ``start + t`` on it, both loops start at ``start`` (the slave waits
until its clock, corrected by the offset, reads it), MCAP ``log_time`` of a real-time
run is ``start + t`` (Unix epoch ns), and packets carry their send instant on it, so a
measured delay is the injected one plus the transport, within the uncertainty.

The clocks read are ``CLOCK_REALTIME`` (:func:`time.time_ns`), the only one two
machines share a meaning of; a test may skew a station's clock with the hidden
environment variable ``TELEOP_TEST_CLOCK_SKEW_NS`` (an artificial offset the
estimate must recover, since two namespaces of one machine share the clock).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass

from teleop.common.errors import TeleopError
from teleop.common.wire.messages import decode_control, encode_control

__all__ = [
    "CTL_PING",
    "CTL_PONG",
    "CTL_START",
    "CTL_SYNC",
    "ClockSyncError",
    "Exchange",
    "TimeBase",
    "best_exchange",
    "local_clock_ns",
    "simulated_time_base",
    "synchronise",
]

CTL_PING = "ping"
CTL_PONG = "pong"
CTL_SYNC = "sync"
CTL_START = "start"

#: hidden, test-only: an artificial offset [ns] added to this process's clock
SKEW_ENV = "TELEOP_TEST_CLOCK_SKEW_NS"


class ClockSyncError(TeleopError, RuntimeError):
    """The clock exchange with the peer did not complete in time."""


def _skew_ns() -> int:
    raw = os.environ.get(SKEW_ENV, "")
    try:
        return int(raw) if raw else 0
    except ValueError:
        raise ClockSyncError(f"{SKEW_ENV} must be an integer [ns], got {raw!r}") from None


_SKEW = _skew_ns()


def local_clock_ns() -> int:
    """This station's clock: Unix time [ns] (plus the test-only skew, if set)."""
    return time.time_ns() + _SKEW


@dataclass(frozen=True)
class Exchange:
    """One ping-pong: slave send/receive ``t1``/``t4``, master receive/send ``t2``/``t3`` [ns]."""

    t1: int
    t2: int
    t3: int
    t4: int

    @property
    def rtt_ns(self) -> int:
        """Round trip less the master's turnaround."""
        return (self.t4 - self.t1) - (self.t3 - self.t2)

    @property
    def offset_ns(self) -> float:
        """Estimate of slave clock minus master clock (the negative of NTP's theta)."""
        return ((self.t1 - self.t2) + (self.t4 - self.t3)) / 2


def best_exchange(exchanges: list[Exchange]) -> Exchange:
    """The exchange with the smallest round trip (the tightest offset bound)."""
    if not exchanges:
        raise ClockSyncError("no clock exchange completed")
    return min(exchanges, key=lambda e: e.rtt_ns)


@dataclass(frozen=True)
class TimeBase:
    """The run's common time base, as one station knows it.

    Attributes:
        role: the station.
        start_ns: the common start instant, Unix time on the master's clock [ns] (0:
            simulated time, lockstep and in-process runs).
        offset_ns: slave clock minus master clock, estimated [ns].
        uncertainty_ns: bound on the estimate's error, half the best round trip [ns].
        rtt_ns: the best round trip [ns].
        exchanges: ping-pongs done.
        clock: ``"realtime"`` or ``"simulated"``.
    """

    role: str
    start_ns: int
    offset_ns: int
    uncertainty_ns: int
    rtt_ns: int
    exchanges: int
    clock: str = "realtime"

    @property
    def to_reference_ns(self) -> int:
        """What this station adds to its own clock to read the master's."""
        return -self.offset_ns if self.role == "slave" else 0

    def reference_now_ns(self) -> int:
        """Now on the master's clock, as this station estimates it [ns]."""
        return local_clock_ns() + self.to_reference_ns

    def log_origin_ns(self, realtime: bool) -> int:
        """What MCAP ``log_time`` adds to run time: the start instant in real time, else 0."""
        return self.start_ns if realtime else 0

    def as_dict(self) -> dict[str, int | str]:
        return asdict(self)

    def metadata(self, *, realtime: bool) -> dict[str, str]:
        """The ``"clock"`` metadata record of a station log (strings)."""
        out = {k: str(v) for k, v in self.as_dict().items()}
        out["reference"] = "master"
        out["offset"] = "slave clock - master clock [ns]"
        out["log_time_origin_ns"] = str(self.log_origin_ns(realtime))
        out["log_time"] = ("Unix epoch ns on the master's clock: start_ns + run time t" if realtime
                           else "run time t [ns] (simulated)")
        return out


def check_skew_window(tb: TimeBase, clock_skew_s: float) -> None:
    """Refuses a time base whose offset is known less well than ``[limits] clock_skew``.

    The receive window admits stamps at most ``clock_skew`` ahead of the receiver's
    clock (:mod:`teleop.common.scenario.safety`): with the offset known to
    +-``uncertainty``, a genuine peer's stamp may lead by that much, so the window must
    be at least as wide, or genuine packets would be rejected as ``future``.

    Raises:
        ClockSyncError: the uncertainty exceeds the window, naming the key to raise.
    """
    if tb.clock != "realtime":
        return
    if tb.uncertainty_ns > clock_skew_s * 1e9:
        raise ClockSyncError(
            f"limits.clock_skew: the stations' clocks agree only to +-{tb.uncertainty_ns * 1e-6:.1f} ms "
            f"(best round trip {tb.rtt_ns * 1e-6:.1f} ms), wider than the {clock_skew_s * 1e3:g} ms window; "
            f"raise limits.clock_skew to at least {tb.uncertainty_ns * 2e-9:.3g} s")


def simulated_time_base(role: str) -> TimeBase:
    """The time base of a run with one process or simulated time: no offset at all."""
    return TimeBase(role, 0, 0, 0, 0, 0, clock="simulated")


def synchronise(role: str, put: Callable[[bytes], None], recv: Callable[[], bytes | None], *,
                exchanges: int = 16, lead_s: float = 0.5, timeout_s: float = 10.0,
                clock: Callable[[], int] = local_clock_ns, run_id: int | None = None) -> TimeBase:
    """Runs the offset exchange and agrees the start instant (see the module doc).

    Args:
        role: ``"master"`` (answers, picks the start) or ``"slave"`` (measures).
        put: sends one control message to the peer.
        recv: the next control message from the peer, or None (never blocks).
        exchanges: ping-pongs the slave makes.
        lead_s: the start instant is this long after the master received the result.
        timeout_s: wall time the whole exchange may take.
        clock: this station's clock [ns].
        run_id: the run id agreed at the handshake: every message of the exchange
            carries it, and one without it (a stranger's, another run's) is ignored, as
            is one with malformed numbers; None: no run id (unit tests).

    Raises:
        ClockSyncError: the peer did not complete the exchange within ``timeout_s``.
    """
    deadline = time.monotonic() + timeout_s
    if run_id is not None:
        def send(raw: bytes) -> None:
            put(_with_run(raw, run_id))

        def take() -> bytes | None:
            while (raw := recv()) is not None:
                msg = decode_control(raw)
                if msg is not None and msg.get("run") == run_id:
                    return raw
            return None
    else:
        send, take = put, recv
    if role == "master":
        return _serve(send, take, lead_s, deadline, clock)
    return _measure(send, take, exchanges, deadline, clock)


def _with_run(raw: bytes, run_id: int) -> bytes:
    """A control message with the run id added."""
    msg = decode_control(raw)
    assert msg is not None
    kind, role = msg.pop("type"), msg.pop("role")
    msg.pop("v", None)
    return encode_control(kind, role, **msg, run=run_id)


def _int(msg: dict, key: str, bound: int = 1 << 62) -> int | None:
    """``msg[key]`` if it is an integer within ``±bound``, else None (the message is ignored)."""
    x = msg.get(key)
    return x if type(x) is int and -bound <= x <= bound else None


def _next(recv: Callable[[], bytes | None], peer: str, deadline: float, what: str,
          until: float | None = None) -> dict | None:
    """The next control message of ``peer``, polled tightly; None once ``until`` passes."""
    while True:
        raw = recv()
        if raw is not None:
            msg = decode_control(raw)
            if msg is not None and msg.get("role") == peer:
                return msg
            continue
        now = time.monotonic()
        if now > deadline:
            raise ClockSyncError(f"clock synchronisation: no {what} from the {peer} in time")
        if until is not None and now > until:
            return None
        time.sleep(0)


def _serve(put: Callable[[bytes], None], recv: Callable[[], bytes | None], lead_s: float,
           deadline: float, clock: Callable[[], int]) -> TimeBase:
    start_ns: int | None = None
    while True:
        msg = _next(recv, "slave", deadline, "clock exchange")
        assert msg is not None
        t2 = clock()
        kind = msg["type"]
        if kind == CTL_PING:
            put(encode_control(CTL_PONG, "master", id=msg.get("id"), t1=msg.get("t1"), t2=t2, t3=clock()))
        elif kind == CTL_SYNC:
            fields = [_int(msg, k) for k in ("offset_ns", "uncertainty_ns", "rtt_ns", "exchanges")]
            if any(f is None for f in fields):
                continue  # malformed: ignored
            if start_ns is None:
                start_ns = clock() + round(lead_s * 1e9)
            put(encode_control(CTL_START, "master", start_ns=start_ns))
            return TimeBase("master", start_ns, *fields)  # type: ignore[arg-type]
        # stale hellos of the handshake and anything else: ignored


def _measure(put: Callable[[bytes], None], recv: Callable[[], bytes | None], n: int,
             deadline: float, clock: Callable[[], int]) -> TimeBase:
    done: list[Exchange] = []
    ident = 0
    while len(done) < n:
        ident += 1
        t1 = clock()
        put(encode_control(CTL_PING, "slave", id=ident, t1=t1))
        retry = time.monotonic() + 0.2  # a ping lost (e.g. during the handshake): again
        while (msg := _next(recv, "master", deadline, "pong", until=retry)) is not None:
            t4 = clock()
            t2, t3 = _int(msg, "t2"), _int(msg, "t3")
            if msg["type"] == CTL_PONG and msg.get("id") == ident and msg.get("t1") == t1 \
                    and t2 is not None and t3 is not None:
                done.append(Exchange(t1, t2, t3, t4))
                break
    best = best_exchange(done)
    offset = round(best.offset_ns)
    unc = (best.rtt_ns + 1) // 2
    result = encode_control(CTL_SYNC, "slave", offset_ns=offset, uncertainty_ns=unc,
                            rtt_ns=best.rtt_ns, exchanges=len(done))
    while True:
        put(result)
        retry = time.monotonic() + 0.2
        while (msg := _next(recv, "master", deadline, "start instant", until=retry)) is not None:
            start = _int(msg, "start_ns")
            # a start instant more than a minute away from now (on the master's clock) is not genuine
            if msg["type"] == CTL_START and start is not None and abs(start - (clock() - offset)) < 60 * 10**9:
                return TimeBase("slave", start, offset, unc, best.rtt_ns, len(done))
