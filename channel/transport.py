"""Transports that carry encoded packets between the two stations.

:class:`ZenohTransport` is the real one: a Zenoh session per station, the state key
published with express, congestion control DROP (BLOCK in lockstep, where the channel
models, not the network, decide losses) and priority REAL_TIME, received by pulling
from a FIFO handler, never by work in a callback. A start-up handshake on the control
keys makes sure both sides are subscribed (and run the same scenario) before any state
is sent; a ``bye`` tells the peer the run ended in order.

:class:`LoopbackPair` is the in-process transport of the fast test matrix: two
endpoints that hand packets to each other's inbox.
"""

from __future__ import annotations

import logging
import sys
import time
from abc import ABC, abstractmethod
from collections import deque
from pathlib import Path
from typing import Any

from teleop.channel.run_identity import HelloState
from teleop.channel.clock_sync import TimeBase, synchronise
from teleop.common.errors import ConfigError, TeleopError
from teleop.common.scenario.config import TransportConfig
from teleop.common.wire.messages import decode_control, encode_control
from teleop.common.wire.ports import CTL_BYE, CTL_HELLO, Keys, peer_of

__all__ = ["HandshakeError", "LoopbackPair", "Transport", "ZenohTransport", "warn_if_exposed", "zenoh_config"]

log = logging.getLogger(__name__)


#: Packets the real-time receive ring holds (at 1 kHz a genuine peer fills 1 per ms).
RX_RING = 2048


class HandshakeError(TeleopError, RuntimeError):
    """The peer was not found in time, or runs another scenario."""


class Transport(ABC):
    """Carries packets to the peer and from it."""

    peer_done: bool = False

    @abstractmethod
    def send(self, data: bytes) -> None:
        """Publishes one packet to the peer."""

    @abstractmethod
    def drain(self) -> list[bytes]:
        """Every packet received since the last call (never blocks)."""

    @abstractmethod
    def wait(self, timeout_s: float) -> bool:
        """Waits until a packet is available; False on timeout or when the peer left."""

    def close(self) -> None:
        """Releases the transport."""


class _Endpoint(Transport):
    def __init__(self) -> None:
        self.inbox: deque[bytes] = deque()
        self.peer: _Endpoint | None = None

    def send(self, data: bytes) -> None:
        assert self.peer is not None
        self.peer.inbox.append(data)

    def drain(self) -> list[bytes]:
        out = list(self.inbox)
        self.inbox.clear()
        return out

    def wait(self, timeout_s: float) -> bool:
        return bool(self.inbox)


class LoopbackPair:
    """Two in-process endpoints, ``master`` and ``slave``, wired to each other."""

    def __init__(self) -> None:
        self.master = _Endpoint()
        self.slave = _Endpoint()
        self.master.peer, self.slave.peer = self.slave, self.master


def zenoh_config(tc: TransportConfig, role: str, base_dir: str = ".") -> Any:
    """The Zenoh configuration of one station.

    Embedded default: peer mode, multicast scouting off, the master listening on
    ``master_listen`` and the slave connecting to ``slave_connect`` (loopback by default),
    so a run needs no router and finds no stranger. ``zenoh_config`` names a JSON5
    file that replaces it (see ``deploy/``). With ``[transport.tls]`` the authenticated
    profile of :mod:`teleop.channel.security` goes on top of either: mutual TLS with the
    role's certificate and access control keyed on the peer's certificate name (the
    other station's; the router's in client mode).

    Raises:
        ConfigError: a missing or invalid file (``transport.zenoh_config``,
            ``transport.tls.*``), checked before any session opens.
    """
    import json

    import zenoh
    from teleop.channel.security import COMMON_NAMES, station_acl, tls_files, tls_link

    if tc.zenoh_config:
        path = Path(tc.zenoh_config)
        if not path.is_absolute():
            path = Path(base_dir) / path
        if not path.is_file():
            raise ConfigError("transport.zenoh_config", f"file not found: {path}")
        try:
            conf = zenoh.Config.from_file(str(path))
        except Exception as exc:  # zenoh raises ZError
            raise ConfigError("transport.zenoh_config", f"invalid Zenoh config {path}: {exc}") from exc
    else:
        conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps(tc.mode))
        conf.insert_json5("scouting/multicast/enabled", "false")
        if role == "master":
            listen, connect = list(tc.master_listen), list(tc.master_connect)
        else:
            listen, connect = list(tc.slave_listen), list(tc.slave_connect)
        conf.insert_json5("listen/endpoints", json.dumps(listen))
        conf.insert_json5("connect/endpoints", json.dumps(connect))
    if tc.tls.enabled:
        ca, cert, key = tls_files(tc.tls, role, base_dir)
        mode = (json.loads(conf.get_json("mode")) or "peer") if tc.zenoh_config else tc.mode
        peer_cn = COMMON_NAMES["router" if mode == "client" else peer_of(role)]
        try:
            conf.insert_json5("transport/link/tls", json.dumps(tls_link(ca, cert, key)))
            conf.insert_json5("access_control", json.dumps(station_acl(role, tc.key_prefix, peer_cn)))
            conf.insert_json5("scouting/gossip/enabled", "false")  # tell nobody about the peer
        except Exception as exc:  # zenoh raises ZError
            raise ConfigError("transport.tls", f"rejected by Zenoh: {exc}") from exc
    return conf


def warn_if_exposed(conf: Any, role: str) -> list[str]:
    """Says loudly (stderr and the log) when a station listens beyond loopback without
    TLS: anybody on that network could then talk to it. Returns those endpoints."""
    import json

    from teleop.channel.security import insecure_endpoints

    try:
        listen = json.loads(conf.get_json("listen/endpoints"))
        mode = json.loads(conf.get_json("mode")) or "peer"
    except Exception:  # noqa: BLE001  (a config without the key listens nowhere we know)
        return []
    if isinstance(listen, dict):  # per-mode form {router: [...], peer: [...]}
        listen = listen.get(mode) or []
    exposed = insecure_endpoints([str(ep) for ep in listen or []])
    if exposed:
        text = (f"WARNING: the {role} listens on {', '.join(exposed)} beyond loopback WITHOUT TLS: "
                f"anyone on that network can connect and send states. Use the authenticated "
                f"profile ([transport.tls], teleop certs; see README 'Two machines, authenticated').")
        log.warning("%s", text)
        if not logging.getLogger().hasHandlers():  # nobody would see the log record
            print(f"teleop {role}: {text}", file=sys.stderr, flush=True)
    return exposed


class ZenohTransport(Transport):
    """One station's Zenoh session (use as a context manager: it always closes).

    Args:
        tc: transport config.
        role: ``"master"`` or ``"slave"``.
        keys: the run's key expressions.
        lockstep: publish with congestion control BLOCK (no transport drops).
        base_dir: directory of relative config paths.
    """

    def __init__(self, tc: TransportConfig, role: str, keys: Keys, *, lockstep: bool,
                 base_dir: str = ".") -> None:
        import zenoh

        self.role = role
        self.keys = keys
        conf = zenoh_config(tc, role, base_dir)
        warn_if_exposed(conf, role)
        self.session = zenoh.open(conf)
        try:
            cc = zenoh.CongestionControl.BLOCK if lockstep else zenoh.CongestionControl.DROP
            self._pub = self.session.declare_publisher(
                keys.outgoing(role), congestion_control=cc, priority=zenoh.Priority.REAL_TIME,
                express=True)
            self._sub = self.session.declare_subscriber(
                keys.incoming(role),
                # Real time: a ring that drops the oldest packets when full, so a flood can
                # neither block the session nor queue the genuine packets for seconds.
                # Lockstep: a FIFO, nothing may be lost.
                zenoh.handlers.FifoChannel(1 << 16) if lockstep else zenoh.handlers.RingChannel(RX_RING))
            self._ctl_pub = self.session.declare_publisher(
                keys.ctl_out(role), congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE)
            self._ctl_sub = self.session.declare_subscriber(keys.ctl_in(role), zenoh.handlers.FifoChannel(256))
        except BaseException:
            self.session.close()
            raise
        self.peer_done = False
        self.hellos_ignored = 0
        self.run_id: int | None = None
        self._closed = False
        self._buf: list[bytes] = []

    def __enter__(self) -> ZenohTransport:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"ZenohTransport({self.role}, out={self.keys.outgoing(self.role)!r})"

    def handshake(self, fingerprint: str, timeout_s: float) -> int:
        """Waits until the peer is subscribed and runs the same scenario; agrees the run id.

        Each side repeats ``hello`` (its nonce and the peer nonce it has heard, see
        :mod:`teleop.channel.run_identity`) until it has heard a peer that has heard
        it; both then know the other's subscriptions exist. A ``hello`` with another
        fingerprint or nonce is logged and ignored: the station keeps waiting.

        Returns:
            The run id every state packet of this run carries.

        Raises:
            HandshakeError: no matching peer within ``timeout_s``.
        """
        state = HelloState(self.role, fingerprint)
        deadline = time.monotonic() + timeout_s
        next_hello = 0.0
        while True:
            now = time.monotonic()
            if now >= next_hello:
                self._ctl_pub.put(encode_control(CTL_HELLO, self.role, **state.hello_fields()))
                next_hello = now + 0.02
            if state.done:
                self.hellos_ignored = state.ignored
                self.run_id = state.run_id
                return self.run_id
            if now > deadline:
                extra = f" ({state.ignored} non-matching hellos ignored)" if state.ignored else ""
                raise HandshakeError(f"{self.role}: no {peer_of(self.role)} answered within {timeout_s:g} s "
                                     f"on {self.keys.ctl_in(self.role)!r}{extra}")
            sample = self._ctl_sub.try_recv()
            if sample is None:
                time.sleep(0.001)
                continue
            msg = decode_control(sample.payload.to_bytes())
            if msg is None or msg.get("role") != peer_of(self.role) or msg["type"] != CTL_HELLO:
                continue
            was_heard = state.peer_heard_us
            if state.on_hello(msg):
                next_hello = 0.0  # answer at once
            elif state.peer_heard_us and not was_heard:
                self._ctl_pub.put(encode_control(CTL_HELLO, self.role, **state.hello_fields()))

    def synchronise_clocks(self, *, lead_s: float, timeout_s: float) -> TimeBase:
        """After :meth:`handshake`: the clock offset and the common start instant, over
        the control keys (:func:`teleop.channel.clock_sync.synchronise`)."""
        def recv() -> bytes | None:
            sample = self._ctl_sub.try_recv()
            return None if sample is None else sample.payload.to_bytes()

        return synchronise(self.role, self._ctl_pub.put, recv, lead_s=lead_s, timeout_s=timeout_s,
                           run_id=self.run_id)

    def send(self, data: bytes) -> None:
        self._pub.put(data)

    def drain(self) -> list[bytes]:
        out, self._buf = self._buf, []
        sub = self._sub
        while (sample := sub.try_recv()) is not None:
            out.append(sample.payload.to_bytes())
        self._poll_ctl()
        return out

    def _poll_ctl(self) -> None:
        while (sample := self._ctl_sub.try_recv()) is not None:
            msg = decode_control(sample.payload.to_bytes())
            if msg is not None and msg.get("type") == CTL_BYE and msg.get("role") == peer_of(self.role) \
                    and msg.get("run") == self.run_id:  # a bye of this run only
                self.peer_done = True

    def wait(self, timeout_s: float) -> bool:
        """Polls the FIFO with short sleeps (a blocking ``recv`` could never time out,
        and a pure spin would starve Zenoh's threads of the GIL)."""
        deadline = time.perf_counter() + timeout_s
        sub = self._sub
        sleep = 0.0
        while True:
            sample = sub.try_recv()
            if sample is not None:
                self._buf.append(sample.payload.to_bytes())
                return True
            if time.perf_counter() > deadline:
                return False
            time.sleep(sleep)
            sleep = min(2e-4, sleep + 2e-5)

    def bye(self) -> None:
        """Tells the peer this station ended in order."""
        try:
            self._ctl_pub.put(encode_control(CTL_BYE, self.role, run=self.run_id))
        except Exception:  # the session may already be going down
            log.debug("bye not sent", exc_info=True)

    def close(self) -> None:
        """Closes the session (idempotent)."""
        if not self._closed:
            self._closed = True
            self.session.close()
