"""One station's control step, the same whatever the clock and the transport.

A :class:`StationNode` owns a station, its scheme port, the :class:`Link` of the
direction towards it, its watchdog and its recorder. Each control step (period ``dt``,
step ``k`` at ``t = k dt``):

1. deliver the newest due peer message (:meth:`Link.deliver`);
2. update the watchdog;
3. master: the scheme port gives F_e^d, faded by the watchdog gain, and the master
   steps; slave: the scheme port gives the reference, blended with the held one by
   the watchdog gain (plus hold damping), and the slave steps;
4. publish the new state stamped ``t + dt`` (the time it describes), with the
   scheme's extra fields (the state record logs the packet's ``seq``: send and
   receive stamps stay apart, in each station's own log);
5. record state, the station's extra topics (e.g. an arm's joints and torques),
   channel events, scheme internals, watchdog and safety events.

The safety envelope (:mod:`teleop.common.scenario.safety`) is enforced here whatever
the station kind: the link's :class:`~teleop.channel.sanity.Sanity` rejects received
states outside it; the slave clips its reference into the workspace, and *yields*
when its contact force exceeds ``[slave] max_force`` or its speed the speed at which
an impact on the wall would (it holds where it is with the hold damping, ignoring the
live reference, until force and speed have fallen to half their limits); the master
clamps the force it renders to ``[master] max_force``. Each yield, release and start
of a clamp is logged on ``/safety``.

Drivers (:mod:`teleop.common.runtime.drivers`) call :meth:`StationNode.step` in real time or
in lockstep and feed the link with what the transport received.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from teleop.channel.delay import make_delay_model
from teleop.channel.link import Link
from teleop.channel.loss import make_loss_model
from teleop.channel.sanity import Sanity
from teleop.channel.schemes import make_scheme
from teleop.channel.schemes.base import MasterView, SlaveReference
from teleop.common.runtime.mcaplog import McapLog
from teleop.common.runtime.recorder import STATE_TOPICS, Recorder
from teleop.common.runtime.registry import station_factory
from teleop.common.runtime.watchdog import Watchdog
from teleop.common.scenario.config import Scenario
from teleop.common.scenario.safety import safety_limits
from teleop.common.wire.messages import MessageCodec
from teleop.common.wire.ports import MASTER_STATE, SLAVE_STATE, peer_of

__all__ = ["StationNode", "direction_seed"]

#: per-direction salts so the two directions draw different random streams
_DIRECTION_SALT = {"master_to_slave": 1, "slave_to_master": 2}


def direction_seed(seed: int, direction: str, what: str) -> int:
    """Seed of one direction's delay or loss model, derived from the scenario seed."""
    return seed * 16 + _DIRECTION_SALT[direction] * 4 + (0 if what == "delay" else 1)


class StationNode:
    """The control step of one station.

    Args:
        role: ``"master"`` or ``"slave"``.
        scenario: the validated scenario.
        send: publishes one encoded packet to the peer.
        schedule: ``"stamp"`` (lockstep) or ``"arrival"`` (real time), see Link.
        log: MCAP log to write, or None.
        memory: keep records in memory (for metrics).
        wall_clock: stamp packets with the wall clock (False in lockstep, so logs and
            packets are identical between runs).
        run_id: the run id packets carry (:meth:`set_run_id` after the handshake).
    """

    def __init__(self, role: str, scenario: Scenario, *, send: Callable[[bytes], None],
                 schedule: str, log: McapLog | None = None, memory: bool = False,
                 wall_clock: bool = False, run_id: int = 0) -> None:
        self.role = role
        self.scenario = sc = scenario
        dof = sc.scenario.dof
        cfg = sc.master if role == "master" else sc.slave
        peer_cfg = sc.slave if role == "master" else sc.master
        self.period_ns = cfg.period_ns
        self.dt = self.period_ns * 1e-9
        self.scheme = make_scheme(sc)
        if role == "master":
            self.station: Any = station_factory("master")(sc)
            self.port: Any = self.scheme.master_port(dof, self.dt)
            send_type, recv_type = MASTER_STATE, SLAVE_STATE
            send_extra, recv_extra = self.scheme.master_fields, self.scheme.slave_fields
        else:
            self.station = station_factory("slave")(sc)
            self.port = self.scheme.slave_port(dof, self.dt)
            send_type, recv_type = SLAVE_STATE, MASTER_STATE
            send_extra, recv_extra = self.scheme.slave_fields, self.scheme.master_fields
        self.safety = safe = safety_limits(sc)
        # The codec's position bound is loose: the sanity check names the workspace.
        self.codec = MessageCodec(dof=dof, send_type=send_type, recv_type=recv_type,
                                  send_extra=send_extra, recv_extra=recv_extra,
                                  limits={"position": 10.0 * safe.workspace * max(1.0, sc.impedance.kp),
                                          "velocity": safe.velocity * max(1.0, sc.impedance.kp),
                                          "force": safe.force}, run_id=run_id)
        direction = f"{peer_of(role)}_to_{role}"
        dcfg = getattr(sc.channel, direction)
        delay = make_delay_model(dcfg.delay, seed=direction_seed(sc.scenario.seed, direction, "delay"),
                                 key=f"channel.{direction}.delay", base_dir=Path(sc.base_dir))
        loss = make_loss_model(dcfg.loss, seed=direction_seed(sc.scenario.seed, direction, "loss"),
                               key=f"channel.{direction}.loss")
        topics = dict(STATE_TOPICS)
        topics["/scheme"] = {"t": "number", **{f: "number" for f in self.port.internal_fields}}
        own = "/master/state" if role == "master" else "/slave/state"
        drop = "/slave/state" if role == "master" else "/master/state"
        topics.pop(drop)
        if not wall_clock:
            topics.pop("/loop")
        extra = {k: v for k, v in self.station.extra_topics.items() if wall_clock or not k.startswith("/loop")}
        topics.update(extra)
        topics["/safety"] = {"t": "number", "event": "string", "value": "number"}
        self._extra_topics = frozenset(extra)
        self._state_topic = own
        self.recorder = Recorder(log, memory, topics)
        lead, lag = safe.lead_ns(sc), safe.lag_ns(sc)
        peer_steps = int(round(sc.scenario.duration * 1e9)) // peer_cfg.period_ns
        # the workspace and speed limit are the master's; the slave's positions are kp times those
        scale = sc.impedance.kp if role == "master" else 1.0
        sanity = Sanity(position="x_s" if role == "master" else "x_m", peer_period_ns=peer_cfg.period_ns,
                        peer_steps=peer_steps, lead_ns=lead, lag_ns=lag, workspace=scale * safe.workspace,
                        velocity=scale * safe.velocity, dof=dof)
        self.link = Link(self.codec, delay, loss, schedule=schedule,  # type: ignore[arg-type]
                         check=self.port.check, on_event=self._on_channel_event, sanity=sanity,
                         seen_cap=2 * (lead + lag) // peer_cfg.period_ns + 64)
        timeout = max(sc.watchdog.timeout_periods * peer_cfg.period_ns, 2 * self.period_ns + peer_cfg.period_ns)
        self.watchdog = Watchdog(int(timeout), sc.watchdog.fade_time, sc.watchdog.resume_time)
        self._send = send
        #: the clock of the packets' ``wall`` send stamps [ns]; the real-time loop sets
        #: it to the run's common clock (the master's, Unix ns); None: stamps are 0
        self.wall_clock_ns: Callable[[], int] | None = time.time_ns if wall_clock else None
        self.seq = 0
        self.sent = 0
        self.k = 0
        self._hold: SlaveReference | None = None
        self._last_ref: SlaveReference | None = None
        self._yield: SlaveReference | None = None
        self._x_lim = safe.workspace  # reference bound, in master units (the slave's: kp times)
        self._clamping = False
        env = sc.slave.environment
        #: the slave's safe speed: an impact at v on a wall of stiffness Ke peaks near
        #: v sqrt(Ke Ms), so above v_safe = max_force / sqrt(Ke Ms) the slave yields too
        self._v_safe = float("inf") if env.kind != "wall" or env.stiffness <= 0 else \
            safe.slave_force / float(np.sqrt(env.stiffness * sc.impedance.Ms))
        self.yields = 0
        self.clamped_steps = 0
        self.reference_clipped = 0
        if log is not None:
            log.add_metadata("station", self.metadata())

    def __repr__(self) -> str:
        return f"StationNode({self.role}, {self.station!r}, {self.scheme!r}, {self.link!r}, {self.watchdog!r})"

    def set_run_id(self, run_id: int) -> None:
        """Sets the run id agreed at the handshake (sent and required in every packet)."""
        self.codec.run_id = run_id

    def metadata(self) -> dict[str, str]:
        sc = self.scenario
        env = sc.slave.environment
        return {"role": self.role, "scheme": repr(self.scheme), "dof": str(sc.scenario.dof),
                "station": repr(self.station), "link": repr(self.link),
                "wall_x": str(env.position) if env.kind == "wall" else "",
                "wall_axis": str(env.axis), "rate": str(1e9 / self.period_ns),
                "safety": repr(self.safety), "sanity": repr(self.link.sanity)}

    def _on_channel_event(self, event: dict[str, Any]) -> None:
        self.recorder.write("/channel/rx", max(0, round(event["t"] * 1e9)), event)

    # ------------------------------------------------------------------------------
    def publish(self) -> None:
        """Sends the current state, stamped with the time it describes."""
        st = self.station
        t = self.k * self.dt
        view = st.view()
        if self.role == "master":
            data = {"x_m": view.x, "v_m": view.v, "F_h": view.F_h, "F_ed": view.F_ed}
        else:
            data = {"x_s": view.x, "v_s": view.v, "F_e": view.F_e}
        data.update(self.port.outgoing(view))
        wall = self.wall_clock_ns() if self.wall_clock_ns is not None else 0
        self._send(self.codec.encode(seq=self.seq, step=self.k, t=t, wall_ns=wall, data=data))
        self.seq += 1
        self.sent += 1

    def step(self, wall_ns: int | None = None) -> None:
        """Runs control step ``self.k`` (at ``t = k dt``) and publishes the result.

        Deliveries are judged at the step's time ``t`` on the control grid, in real
        time too (the real-time loop also takes arrivals on that grid), so a packet
        due at a step is delivered at that step whatever the loop's jitter.

        Args:
            wall_ns: real time of the step since the run's start [ns] (real time
                only): the delivery lateness and measured delay are logged against it.
        """
        t_ns = self.k * self.period_ns
        now = t_ns
        msg = self.link.deliver(now, wall_ns)
        fresh = msg is not None
        event = self.watchdog.update(now, fresh)
        if event is not None:
            self.recorder.write("/watchdog", t_ns, {"t": t_ns * 1e-9, "event": event,
                                                    "silence": self.watchdog.silence_ns(now) * 1e-9})
        g = self.watchdog.gain()
        latest = self.link.latest
        st = self.station
        if self.role == "master":
            view: MasterView = st.view()
            F = self.port.feedback(latest, fresh, view, self.dt)
            if g < 1.0:
                F = F * g
            F = self._clamp_rendered(F, t_ns)
            st.step(t_ns * 1e-9, self.dt, F)
        else:
            sview = st.view()
            if latest is not None:
                live = self._clip_reference(self.port.reference(latest, fresh, sview, self.dt))
                self._last_ref = live
            if g < 1.0 or latest is None:
                ref = self._held_reference(g, sview)
            else:
                self._hold = None
                ref = live
            damping = (1.0 - g) * self.scenario.watchdog.hold_damping
            ref, damping = self._contact_reflex(ref, sview, damping, t_ns)
            st.step(t_ns * 1e-9, self.dt, ref, damping)
        self.k += 1
        rec = st.record()
        rec["seq"] = self.seq  # the packet publish() sends now carries this state
        self.recorder.write(self._state_topic, self.k * self.period_ns, rec)
        if self._extra_topics:
            for topic, payload in st.extra_records():
                if topic in self._extra_topics:
                    self.recorder.write(topic, self.k * self.period_ns, payload)
        internals = self.port.internals()
        if internals:
            self.recorder.write("/scheme", self.k * self.period_ns, {"t": rec["t"], **internals})
        self.publish()

    def _safety_event(self, t_ns: int, event: str, value: float) -> None:
        self.recorder.write("/safety", t_ns, {"t": t_ns * 1e-9, "event": event, "value": value})

    def _clamp_rendered(self, F: np.ndarray, t_ns: int) -> np.ndarray:
        """The force the master renders (``k_f F``), clamped to the device limit
        ``[master] max_force``."""
        limit = self.safety.master_force / self.scenario.impedance.kf
        peak = max(abs(f) for f in F.tolist())
        if peak <= limit:
            self._clamping = False
            return F
        self.clamped_steps += 1
        if not self._clamping:
            self._clamping = True
            self._safety_event(t_ns, "clamp", peak)
        return np.clip(F, -limit, limit)

    def _clip_reference(self, ref: SlaveReference) -> SlaveReference:
        """The slave's reference with its position clipped into the workspace."""
        lim = self._x_lim
        if all(-lim <= x <= lim for x in ref.x_md.tolist()):
            return ref
        self.reference_clipped += 1
        return SlaveReference(np.clip(ref.x_md, -lim, lim), ref.v_md, ref.F_hd, ref.F_edd)

    def _contact_reflex(self, ref: SlaveReference, view: Any, damping: float,
                        t_ns: int) -> tuple[SlaveReference, float]:
        """Yields above the contact-force limit ``[slave] max_force``: holds where the
        slave is (no feed-forward, hold damping) until the force has fallen to half the
        limit, then follows the live reference again."""
        peak = max(abs(f) for f in view.F_e.tolist())
        limit = self.safety.slave_force
        if self._yield is None:
            if peak <= limit and max(abs(v) for v in view.v.tolist()) <= self._v_safe:
                return ref, damping
            kp = self.scenario.impedance.kp
            x = np.asarray(view.x, dtype=float) / kp
            zero = np.zeros_like(x)
            self._yield = SlaveReference(x, zero, self.scenario.impedance.Km * x, zero)
            self.yields += 1
            self._safety_event(t_ns, "yield", peak)
        elif peak <= 0.5 * limit and max(abs(v) for v in view.v.tolist()) <= 0.5 * self._v_safe:
            self._yield = None
            self._safety_event(t_ns, "release", peak)
            return ref, damping
        return self._yield, max(damping, self.scenario.watchdog.hold_damping)

    def _held_reference(self, g: float, view: Any) -> SlaveReference:
        """Blend of the held reference (standing still where the last one was) and the
        live one, by the watchdog gain ``g``."""
        if self._hold is None:
            base = self._last_ref
            x = view.x / self.scenario.impedance.kp if base is None else base.x_md
            Km = self.scenario.impedance.Km
            zero = np.zeros_like(x)
            self._hold = SlaveReference(np.array(x, dtype=float), zero, Km * np.asarray(x, dtype=float), zero)
        h = self._hold
        live = self._last_ref
        if live is None or g <= 0.0:
            return h
        return SlaveReference(h.x_md + g * (live.x_md - h.x_md), g * live.v_md,
                              h.F_hd + g * (live.F_hd - h.F_hd), g * live.F_edd)

    def close(self) -> None:
        self.station.close()
        self.recorder.close()

    def counters(self) -> dict[str, Any]:
        """Packets sent and the link's counters, watchdog trips."""
        return {"sent": self.sent, **self.link.stats.as_dict(), "watchdog_trips": self.watchdog.trips}

    def safety_counters(self) -> dict[str, int]:
        """What the safety envelope did: slave yields, clamped master steps, clipped references."""
        return {"yields": self.yields, "clamped_steps": self.clamped_steps,
                "reference_clipped": self.reference_clipped}
