"""Tests of teleop.channel.schemes.tdp: time-domain passivity, thesis Sec. 4.6 (4.38)-(4.41).

Numbers quoted in comments were measured on the lockstep in-process runner (seed 1
unless said otherwise); they are deterministic.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from teleop.channel.schemes import SCHEMES, make_scheme
from teleop.channel.schemes.base import MasterView, SlaveView
from teleop.channel.schemes.tdp import (
    ENERGY_FIELDS,
    EnergyLedger,
    TdpMasterPort,
    TdpParams,
    TdpScheme,
    TdpSlavePort,
)
from teleop.common.errors import ConfigError, MessageError
from teleop.common.runtime.node import StationNode
from teleop.common.runtime.scenario import load_scenario
from teleop.common.wire.messages import Message, MessageCodec
from teleop.common.wire.ports import MASTER_STATE, SLAVE_STATE
from teleop.runner import InprocRun, run_inprocess

#: Fig. 4.5: Sec. 4.6 defaults (variable 20-200 ms delay each way) and a very stiff wall
FIG45 = ["slave.environment.stiffness=6e5", "slave.environment.damping=5e3"]
#: the press script holds from 2.0 s to 7.0 s; the first impact is at 1.41 s
#: (tdp at Ke = 6e5, seed 1 settles by 3.3 s)
HOLD = (3.5, 7.0)
SEC46 = TdpParams(Mm=0.2, Dm=20.0, Km=0.0, Ds=6.0, kp=1.0, kf=1.0, Ks=40.0)


def _run(*overrides: str, log_dir: Path | None = None) -> InprocRun:
    return run_inprocess(load_scenario(overrides=list(overrides)), log_dir=log_dir)


# ------------------------------------------------------------------ config, registry


def test_registry_and_config() -> None:
    assert SCHEMES["tdp"] is TdpScheme
    sc = load_scenario(overrides=["scheme.name=tdp", "scheme.drift_gain=3.0",
                                  "scheme.local_dissipation=true"])
    scheme = make_scheme(sc)
    assert isinstance(scheme, TdpScheme)
    assert scheme.master_fields == scheme.slave_fields == ENERGY_FIELDS
    p = scheme.params
    assert (p.drift_gain, p.local_dissipation, p.drift_compensation) == (3.0, True, True)
    assert (p.Mm, p.Dm, p.Ds, p.kp, p.kf) == (0.2, 20.0, 6.0, 1.0, 1.0)  # from [impedance]
    assert "drift_gain=3.0" in repr(scheme) and "local_dissipation=True" in repr(scheme)


@pytest.mark.parametrize("override, key", [
    ("scheme.max_damping=5", "scheme.max_damping"),  # not a key of this design
    ("scheme.drift_gain=-1", "scheme.drift_gain"),
    ("scheme.drift_gain=0", "scheme.drift_gain"),
    ("scheme.drift_max_rate=nan", "scheme.drift_max_rate"),
    ("scheme.force_threshold=-0.1", "scheme.force_threshold"),
    ("scheme.drift_compensation=1", "scheme.drift_compensation"),
    ("scheme.local_dissipation=\"yes\"", "scheme.local_dissipation"),
    ("scheme.force_cap_tau=-0.01", "scheme.force_cap_tau"),
    ("scheme.inelastic_stop=1", "scheme.inelastic_stop"),
    ("scheme.hold_band=1.0", "scheme.hold_band"),
    ("scheme.hold_tau=0", "scheme.hold_tau"),
    ("scheme.hold_max_rate=-0.01", "scheme.hold_max_rate"),
    ("scheme.hold_matching=0", "scheme.hold_matching"),
    ("scheme.return_damping=0", "scheme.return_damping"),
    ("scheme.return_tau=-1", "scheme.return_tau"),
    ("scheme.return_max_rate=nan", "scheme.return_max_rate"),
])
def test_bad_config_names_the_key(override: str, key: str) -> None:
    with pytest.raises(ConfigError) as err:
        load_scenario(overrides=["scheme.name=tdp", override])
    assert err.value.key == key


# ------------------------------------------------- the PO/PC pair alone (property)


@dataclass
class _Wire:
    """One direction of a toy channel: variable per-packet delay, Bernoulli loss,
    newest-wins delivery (like :class:`teleop.channel.link.Link`)."""

    rng: np.random.Generator
    loss: float
    d_max: float
    pending: list[tuple[float, Message]] = field(default_factory=list)
    latest: Message | None = None

    def send(self, msg: Message, check: Any) -> None:
        check(msg)  # the receiver validates on arrival, as Link.accept does
        if self.rng.random() >= self.loss:
            self.pending.append((msg.t + self.rng.uniform(0.0, self.d_max), msg))

    def deliver(self, now: float) -> bool:
        due = [m for t, m in self.pending if t <= now + 1e-12]
        self.pending = [(t, m) for t, m in self.pending if t > now + 1e-12]
        newest = max(due, key=lambda m: m.seq, default=None)
        if newest is not None and (self.latest is None or newest.seq > self.latest.seq):
            self.latest = newest
            return True
        return False


def _signal(rng: np.random.Generator, dof: int, scale: float, zero: float) -> np.ndarray:
    """A random vector of magnitude ~scale, exactly zero with probability ``zero``."""
    if rng.random() < zero:
        return np.zeros(dof)
    return scale * rng.standard_normal(dof) * 10.0 ** rng.uniform(-2.0, 0.5)


def _exercise_pair(seed: int, steps: int, dof: int, ratio: int, loss: float, d_max: float,
                   local: bool, f_scale: float, v_scale: float, zero: float,
                   params: TdpParams) -> dict[str, float]:
    """Drives a master and a slave port with random signals over a toy channel and
    checks the invariants after every step. Returns the worst observer values."""
    rng = np.random.default_rng(seed)
    params = TdpParams(**{**params.__dict__, "local_dissipation": local})
    dt_m = 1e-3
    dt_s = ratio * dt_m
    mport, sport = TdpMasterPort(params, dof, dt_m), TdpSlavePort(params, dof, dt_s)
    to_master, to_slave = _Wire(rng, loss, d_max), _Wire(rng, loss, d_max)
    seq = {"m": 0, "s": 0}
    last = {"m": (0.0, 0.0, 0.0), "s": (0.0, 0.0, 0.0)}
    worst = {"m": math.inf, "s": math.inf, "total": math.inf}

    def invariants(role: str, led: EnergyLedger) -> None:
        scale = 1e-9 * (1.0 + led.E_in + led.E_out + led.peer_in)
        assert led.observer >= -scale, f"{role} observer {led.observer} < 0"
        e_in, e_out, e_diss = last[role]
        assert led.E_diss >= e_diss >= 0.0, "dissipated energy went down or negative"
        assert led.E_in >= e_in and led.E_out >= e_out, "cumulative energies went down"
        last[role] = (led.E_in, led.E_out, led.E_diss)
        worst[role] = min(worst[role], led.observer / (1.0 + led.peer_in))

    for k in range(steps * ratio):
        t = k * dt_m
        # ---- master step
        fresh = to_master.deliver(t)
        view = MasterView(x=_signal(rng, dof, 0.1, zero), v=_signal(rng, dof, v_scale, zero),
                          F_h=_signal(rng, dof, f_scale, zero), F_ed=np.zeros(dof))
        raw = None if to_master.latest is None else to_master.latest.data["F_e"]
        F = mport.feedback(to_master.latest, fresh, view, dt_m)
        if raw is not None:  # the controller only scales the force down, never turns it
            g = 1.0 - mport.alpha
            assert 0.0 <= g <= 1.0 and np.allclose(F, g * raw, rtol=0, atol=1e-12 * (1 + abs(raw).max()))
        invariants("m", mport.ledger)
        data = {"x_m": view.x, "v_m": view.v, "F_h": view.F_h, "F_ed": F, **mport.outgoing(view)}
        to_slave.send(Message(MASTER_STATE, seq["m"], k, t, 0, data), sport.check)
        seq["m"] += 1
        # ---- slave step
        if k % ratio == 0:
            fresh = to_slave.deliver(t)
            sview = SlaveView(x=_signal(rng, dof, 0.1, zero), v=_signal(rng, dof, v_scale, zero),
                              F_e=_signal(rng, dof, f_scale, zero))
            if to_slave.latest is not None:
                sport.reference(to_slave.latest, fresh, sview, dt_s)
                assert 0.0 <= sport.beta <= 1.0
                invariants("s", sport.ledger)
            data = {"x_s": sview.x, "v_s": sview.v, "F_e": sview.F_e, **sport.outgoing(sview)}
            to_master.send(Message(SLAVE_STATE, seq["s"], k // ratio, t, 0, data), mport.check)
            seq["s"] += 1
        # (4.39) as a whole, with the undelayed energies of both ports
        total = (mport.ledger.E_in - mport.ledger.E_out) + (sport.ledger.E_in - sport.ledger.E_out)
        size = 1.0 + mport.ledger.E_in + sport.ledger.E_in
        assert total >= -1e-9 * size
        worst["total"] = min(worst["total"], total / size)
    return worst


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1), steps=st.integers(20, 150), dof=st.integers(1, 3),
       ratio=st.sampled_from([1, 2, 4]), loss=st.floats(0.0, 0.6), d_max=st.floats(0.0, 0.2),
       local=st.booleans(), f_scale=st.floats(1e-3, 1e3), v_scale=st.floats(1e-4, 10.0),
       zero=st.floats(0.0, 0.5))
def test_observers_never_negative_after_the_controllers(seed: int, steps: int, dof: int, ratio: int,
                                                        loss: float, d_max: float, local: bool,
                                                        f_scale: float, v_scale: float,
                                                        zero: float) -> None:
    """Random powers, variable delays and losses on the energy packets: after each
    controller acts its observer (4.40)/(4.41) is >= 0 (to rounding), the dissipated
    energy is >= 0 and never decreases, and (4.39) holds as a whole."""
    exact = TdpParams(**{**SEC46.__dict__, "force_threshold": 0.0})
    _exercise_pair(seed, steps, dof, ratio, loss, d_max, local, f_scale, v_scale, zero, exact)


def test_the_controllers_act_in_the_property_run() -> None:
    """The property above is not vacuous: on a typical draw both controllers act and
    dissipate, and the observers are driven to zero (not merely left positive)."""
    params = TdpParams(**{**SEC46.__dict__, "force_threshold": 0.0})
    rng_worst = _exercise_pair(7, 150, 2, 4, 0.3, 0.1, False, 10.0, 0.5, 0.1, params)
    # measured: both observers touch zero (to 1e-16) and the total stays >= 0
    assert -1e-12 <= rng_worst["m"] <= 1e-12
    assert -1e-12 <= rng_worst["s"] <= 1e-12


def test_slave_controller_pays_for_forces_below_the_threshold() -> None:
    """A force below ``force_threshold`` (a contact's first sub-mN sample) is made
    passive like any other: the reference is slowed along it and the observer ends at
    zero, not at -k_p F |x_m^d'| dt (what the old guard left: -2.2e-7 J once in the
    Ke = 6000 hold). The threshold only drops small forces at the master."""
    params = TdpParams(**{**SEC46.__dict__, "force_threshold": 0.01})
    msg = Message(MASTER_STATE, 0, 0, 0.0, 0, {"x_m": np.array([0.0]), "v_m": np.array([0.5]),
                                                "F_h": np.array([0.0]), "F_ed": np.array([0.0]),
                                                "E_in": 0.0, "E_out": 0.0})
    for f in (0.005, 1e-9, 0.5):  # below the threshold, far below it, above it
        port = TdpSlavePort(params, 1, 0.004)
        ref = port.reference(msg, True, SlaveView(np.zeros(1), np.zeros(1), np.array([f])), 0.004)
        # the unmodified step would book -f * 0.4 * 0.004 (mean reference velocity
        # 0.5 - 0.004/2 * 20 * 0.5 / 0.2 = 0.4 m/s by (4.12)); stopped along F_e instead
        assert port.beta == pytest.approx(1.0), f
        assert port.ledger.observer == pytest.approx(0.0, abs=1e-15), f
        assert abs(ref.v_md[0]) < 0.5 and np.isfinite(ref.v_md).all()
    # no force at all: nothing to pay for, the reference is left alone
    port = TdpSlavePort(params, 1, 0.004)
    ref = port.reference(msg, True, SlaveView(np.zeros(1), np.zeros(1), np.zeros(1)), 0.004)
    assert port.beta == 0.0 and port.ledger.observer == 0.0
    np.testing.assert_array_equal(ref.v_md, [0.5])


def test_master_caps_only_lower_the_force() -> None:
    """With credit to spare, a large force sample against a master moving into it is
    rendered only up to what stops the master within the step (inelastic stop, no
    elastic bounce); without the cap it is rendered whole. A still master in a
    balanced hold with an empty observer gets the force that keeps it still (the
    largest feasible scaling), not zero."""
    dt = 1e-3
    msg = Message(SLAVE_STATE, 0, 0, 0.0, 0, {"x_s": np.array([0.1]), "v_s": np.zeros(1),
                                               "F_e": np.array([50.0]), "E_in": 10.0, "E_out": 0.0})
    view = MasterView(x=np.array([0.15]), v=np.array([0.2]), F_h=np.array([4.0]), F_ed=np.zeros(1))
    free = TdpMasterPort(TdpParams(**{**SEC46.__dict__, "inelastic_stop": False, "force_cap_tau": 0.0}), 1, dt)
    np.testing.assert_array_equal(free.feedback(msg, True, view, dt), [50.0])  # credit: all of it
    stop = TdpMasterPort(TdpParams(**{**SEC46.__dict__, "force_cap_tau": 0.0}), 1, dt)
    F = stop.feedback(msg, True, view, dt)
    p = SEC46  # end velocity under (4.5): v + dt/M (F_h - D v - K x - k_f F) = 0
    v_end = 0.2 + dt / p.Mm * (4.0 - p.Dm * 0.2 - p.Km * 0.15 - p.kf * F[0])
    assert 0.0 < F[0] < 50.0 and v_end == pytest.approx(0.0, abs=1e-12)
    capped = TdpMasterPort(TdpParams(**{**SEC46.__dict__, "inelastic_stop": False}), 1, dt)
    assert 0.0 < capped.feedback(msg, True, view, dt)[0] < 50.0 * (1 - math.exp(-dt / 0.05)) + 1e-12
    # the hold: empty observer (no peer energy), still master pushing 3 N on a 3.5 N sample
    hold = TdpMasterPort(SEC46, 1, dt)
    held = Message(SLAVE_STATE, 0, 0, 0.0, 0, {"x_s": np.array([0.1]), "v_s": np.zeros(1),
                                                "F_e": np.array([3.5]), "E_in": 0.0, "E_out": 0.0})
    still = MasterView(x=np.array([0.19]), v=np.zeros(1), F_h=np.array([3.0]), F_ed=np.zeros(1))
    hold._F_lp[:] = 3.5  # a settled force
    F = hold.feedback(held, True, still, dt)
    assert F[0] == pytest.approx(3.0, rel=1e-12)  # the operator's push, not 0
    assert hold.ledger.observer >= -1e-15 and hold.ledger.E_diss == pytest.approx(0.0, abs=1e-15)


def test_slave_hold_step_earns_credit() -> None:
    """While the master renders less than (1 - hold_band) of the contact force, a
    still slave reference retreats along F_e at deficit / (k_p K_s hold_tau), at most
    hold_max_rate: the contact does work on the port (input energy, credited one
    step late), which the master may spend; the slave's own observer is untouched.
    Within the band it stands still."""
    dt = 0.004
    port = TdpSlavePort(SEC46, 1, dt)
    port._F_lp[:] = 3.5  # a settled contact force (the hold step reads its low-pass)

    def msg(F_ed: float) -> Message:  # a still master: F_h = F_ed, so a_m^d = 0 (4.12)
        return Message(MASTER_STATE, 0, 0, 0.0, 0, {"x_m": np.array([0.19]), "v_m": np.zeros(1),
                                                    "F_h": np.array([F_ed]), "F_ed": np.array([F_ed]),
                                                    "E_in": 0.0, "E_out": 0.0})

    view = SlaveView(np.array([0.1006]), np.zeros(1), np.array([3.5]))
    ref = port.reference(msg(1.0), True, view, dt)
    # deficit 0.8 * 3.5 - 1.0 = 1.8 N: 1.8 / (1 * 40 * 0.5) = 0.09 m/s, capped at 0.002 m/s
    np.testing.assert_allclose(ref.v_md, [-0.002], rtol=1e-12)
    assert port.ledger.E_in == 0.0 and port.ledger.E_out == 0.0  # credited one step late
    port.reference(msg(1.0), True, view, dt)
    assert port.ledger.E_in == pytest.approx(3.5 * 0.002 * dt, rel=1e-12)  # F_e . e' dt
    assert port.E_hold == pytest.approx(2 * 3.5 * 0.002 * dt, rel=1e-12)
    assert port.ledger.observer == 0.0 and port.ledger.E_diss == 0.0
    assert port.offset[0] == pytest.approx(2 * 0.002 * dt, rel=1e-12)
    # within the band (the master renders 2.9 N >= 0.8 * 3.5 N) nothing retreats
    still = TdpSlavePort(TdpParams(**{**SEC46.__dict__, "drift_compensation": False}), 1, dt)
    still._F_lp[:] = 3.5
    ref = still.reference(msg(2.9), True, view, dt)
    np.testing.assert_array_equal(ref.v_md, [0.0])
    assert still.E_hold == 0.0


def test_master_returns_only_with_credit() -> None:
    """A still master held against a larger force: with an empty observer it gets
    the operator's push and stays still; with credit it is pushed back, at no more
    than the return rate excess / return_damping (the excess of the low-passed force
    over what holds the master still), rendering at most the received force, with
    the observer kept >= 0."""
    p, dt = SEC46, 1e-3
    for credit in (0.0, 0.05):
        port = TdpMasterPort(p, 1, dt)
        port._F_lp[:] = 3.5  # a settled force
        msg = Message(SLAVE_STATE, 0, 0, 0.0, 0, {"x_s": np.array([0.1]), "v_s": np.zeros(1),
                                                   "F_e": np.array([3.5]), "E_in": credit, "E_out": 0.0})
        x, v, F_h = 0.19, 0.0, 3.0
        vs, Fs = [], []
        for _ in range(300):
            F = port.feedback(msg, True, MasterView(np.array([x]), np.array([v]), np.array([F_h]),
                                                    np.zeros(1)), dt)[0]
            v += dt / p.Mm * (F_h - p.Dm * v - p.Km * x - p.kf * F)  # (4.5), as the port predicts
            x += v * dt
            vs.append(v)
            Fs.append(F)
            assert port.ledger.observer >= -1e-15 and 0.0 <= F <= 3.5
        if credit == 0.0:
            assert max(abs(u) for u in vs) < 1e-12 and Fs[-1] == pytest.approx(F_h, rel=1e-12)
        else:
            # settles where v_ret = (3.5 - (F_h + D_m |v|)) / 100: |v| = 0.5 / 120 m/s
            assert min(vs) >= -0.5 / 100 - 1e-12
            assert vs[-1] == pytest.approx(-0.5 / 120, rel=1e-3)
            assert F_h < Fs[-1] < 3.5
            assert port.ledger.E_out > 0.0  # the return spent credit


# ------------------------------------------------------------- Fig. 4.5 reproduction


@pytest.fixture(scope="module")
def fig45() -> dict[str, InprocRun]:
    """The Fig. 4.5 runs (about 1-2.5 s of wall time each)."""
    return {
        "llewellyn": _run(*FIG45),
        "tdp": _run(*FIG45, "scheme.name=tdp"),
        "none": _run(*FIG45, "scheme.name=none"),
        "tdp_no_drift": _run(*FIG45, "scheme.name=tdp", "scheme.drift_compensation=false"),
    }


def _holds_contact(r: InprocRun) -> tuple[bool, float, float]:
    """Stability criterion: over the hold window the contact is never lost and the
    contact force stays within a narrow envelope. Returns (ok, F_min, F_max) [N]."""
    s = r.slave.recorder.columns("/slave/state")
    w = (s["t"] >= HOLD[0]) & (s["t"] <= HOLD[1])
    F = s["F_e"][w, 0]
    ok = bool(s["contact"][w].all()) and F.max() - F.min() < 0.1 and 2.0 < F.min()
    return ok, float(F.min()), float(F.max())


def _true_energy(r: InprocRun) -> tuple[np.ndarray, np.ndarray]:
    """(4.38) from the logs: int F_h x_m' dt at the master minus int F_e x_s' dt at the
    slave (trapezoids, the slave's integral sampled at the master's times) [s], [J]."""
    m = r.master.recorder.columns("/master/state")
    s = r.slave.recorder.columns("/slave/state")

    def cumulative(t: np.ndarray, F: np.ndarray, v: np.ndarray) -> np.ndarray:
        p = (F * v).sum(axis=1)
        return np.concatenate([[0.0], np.cumsum(0.5 * (p[1:] + p[:-1]) * np.diff(t))])

    E_m = cumulative(m["t"], m["F_h"], m["v_m"])
    E_s = np.interp(m["t"], s["t"], cumulative(s["t"], s["F_e"], s["v_s"]))
    return m["t"], E_m - E_s


def test_fig45_both_stable(fig45: dict[str, InprocRun]) -> None:
    """Both schemes settle into a steady contact; the plain channels do not (the
    criterion can fail)."""
    ok, lo, hi = _holds_contact(fig45["llewellyn"])
    assert ok, (lo, hi)  # measured F_e in [3.528, 3.531] N
    ok, lo, hi = _holds_contact(fig45["tdp"])
    assert ok, (lo, hi)  # measured F_e in [2.825, 2.838] N
    ok, lo, hi = _holds_contact(fig45["none"])
    assert not ok and hi > 100.0  # measured: contact lost, F_e up to 476 N
    for name in ("llewellyn", "tdp"):  # the slave follows the master back at the end
        s = fig45[name].slave.recorder.columns("/slave/state")
        assert abs(s["x_s"][-1, 0]) < 1e-3


@pytest.mark.parametrize("seed", [2, 9])
def test_fig45_tdp_stable_other_seeds(seed: int) -> None:
    """Other delay seeds: measured F_e in [3.149, 3.190] and [3.229, 3.274] N (seeds
    1-9 all hold, spreads 0.013-0.093 N; with the still master alone, before the hold
    step and the damped return, 3.629 and 3.797 N with no spread). Seed 9 lost
    contact through the hold when the master controller first took the largest
    feasible scaling alone: an aliased force sample then bounced the master back
    elastically; the inelastic stop and the force cap prevent that."""
    ok, lo, hi = _holds_contact(_run(*FIG45, "scheme.name=tdp", f"scenario.seed={seed}"))
    assert ok, (lo, hi)


@pytest.mark.parametrize("seed", [1, 2])
@pytest.mark.parametrize("wall", [("6000", "50"), ("6e5", "5e3")])
def test_tdp_renders_the_held_contact(seed: int, wall: tuple[str, str]) -> None:
    """Issue 11: in a steady hold the operator feels the contact. The slave's hold
    step retreats its reference while the master renders less than the slave feels
    (input energy at the slave port, credit for the master); the master spends the
    credit on a damped return that renders more than the operator's push. Measured
    hold fidelity (mean F_fb / mean F_e, 3.5-7 s): 0.997, 0.998 at Ke = 6000 and
    0.996, 0.991 at 6e5 (seeds 1, 2); it was 0.362, 0.761 and 0.143, 0.040 with the
    still master alone, 0.000 before the largest feasible scaling. The contact is
    held without chatter (F_e spread in the hold below 0.06 N, measured 0.006-0.041 N),
    and the observers stay >= 0."""
    r = _run(f"slave.environment.stiffness={wall[0]}", f"slave.environment.damping={wall[1]}",
             "scheme.name=tdp", f"scenario.seed={seed}")
    m = r.master.recorder.columns("/master/state")
    s = r.slave.recorder.columns("/slave/state")
    ss = r.slave.recorder.columns("/scheme")
    hold_m = (m["t"] >= HOLD[0]) & (m["t"] <= HOLD[1])
    hold_s = (s["t"] >= HOLD[0]) & (s["t"] <= HOLD[1])
    assert s["contact"][hold_s].all()
    F_e = s["F_e"][hold_s, 0]
    assert F_e.max() - F_e.min() < 0.06 and F_e.min() > 1.5  # a steady contact, no chatter
    fidelity = m["F_fb"][hold_m, 0].mean() / F_e.mean()
    assert fidelity >= 0.5
    assert ss["E_hold"][-1] > 0.0  # the slave's hold step earned the master's credit
    assert r.master.recorder.columns("/scheme")["E_obs"].min() >= -1e-12
    # the slave's observer too: its controller also pays for a contact's first sub-mN
    # sample (it read -2.2e-7 J at a 0.7 mN onset, Ke = 6000, seed 1, while the
    # controller ignored forces below force_threshold)
    assert ss["E_obs"].min() >= -1e-12
    for node in (r.master, r.slave):
        assert np.all(np.diff(node.recorder.columns("/scheme")["E_diss"]) >= 0.0)


def test_fig45_tdp_observers(fig45: dict[str, InprocRun]) -> None:
    """In the closed loop too the observers stay >= 0 and both controllers work."""
    for node in (fig45["tdp"].master, fig45["tdp"].slave):
        sc = node.recorder.columns("/scheme")
        assert sc["E_obs"].min() >= -1e-12  # measured -3.6e-18
        assert np.all(np.diff(sc["E_diss"]) >= 0.0)
        # measured E_diss: 0.169 J master, 0.377 J slave
        assert sc["E_diss"][-1] > 0.1
    ms = fig45["tdp"].master.recorder.columns("/scheme")
    assert ms["alpha"].max() == 1.0 and ms["alpha"].min() == 0.0


def test_fig45_tdp_lowers_force_feedback(fig45: dict[str, InprocRun]) -> None:
    """TDP meets (4.40) by lowering the force feedback (Fig. 4.5): over the contact
    (first impact to the end of the hold) its mean is 2.289 N against llewellyn's
    3.365 N; in the hold (3.5-7 s) 2.816 N against 3.529 N (lowered, not removed:
    the slave presses less, 2.83 N, and the operator feels nearly all of it). With
    the still master alone (no hold step, no return) these were 0.452 N and 0.463 N."""
    def mean_feedback(r: InprocRun) -> tuple[float, float]:
        m = r.master.recorder.columns("/master/state")
        s = r.slave.recorder.columns("/slave/state")
        t_contact = s["t"][np.argmax(s["contact"])]
        contact = (m["t"] >= t_contact) & (m["t"] <= HOLD[1])
        hold = (m["t"] >= HOLD[0]) & (m["t"] <= HOLD[1])
        return float(m["F_fb"][contact, 0].mean()), float(m["F_fb"][hold, 0].mean())

    lle, lle_hold = mean_feedback(fig45["llewellyn"])
    tdp, tdp_hold = mean_feedback(fig45["tdp"])
    assert lle == pytest.approx(3.365, abs=0.05) and lle_hold == pytest.approx(3.529, abs=0.01)
    assert tdp < 0.8 * lle
    assert 0.5 * lle_hold < tdp_hold < 0.9 * lle_hold


def test_fig45_true_energy(fig45: dict[str, InprocRun]) -> None:
    """The true energy (4.38) of the llewellyn run never goes negative (TDP's
    dissipation was not needed there, the thesis's point); neither does tdp's; the
    plain channels' does (they are active)."""
    _, E = _true_energy(fig45["llewellyn"])
    assert E.min() >= -1e-9 and E[-1] > 0.5  # measured min 0 (at t = 0), final 1.16 J
    _, E_none = _true_energy(fig45["none"])
    assert E_none.min() < -1.0  # measured -9.2 J: the channel generated energy
    _, E_tdp = _true_energy(fig45["tdp"])
    assert E_tdp.min() >= -1e-9


def test_drift_compensation(fig45: dict[str, InprocRun]) -> None:
    """After the contact episode (master back at rest at 0 from 8.5 s) the slave's
    offset from the master is 3.2e-4 m with drift compensation and 2.1e-2 m without
    it. (Before the master controller's inelastic stop and force cap, the lightly
    pressed slave without drift compensation also chattered through the hold; it
    now holds, at 2.81-2.87 N against 2.83-2.84 N with it.)"""
    def offset(r: InprocRun) -> float:
        m = r.master.recorder.columns("/master/state")
        s = r.slave.recorder.columns("/slave/state")
        w = s["t"] >= 9.5
        x_m = np.interp(s["t"][w], m["t"], m["x_m"][:, 0])
        return float(np.abs(s["x_s"][w, 0] - x_m).mean())

    on, off = offset(fig45["tdp"]), offset(fig45["tdp_no_drift"])
    assert on < 5e-4  # measured 3.2e-4 m
    assert off > 5e-3  # measured 2.1e-2 m
    drift_on = fig45["tdp"].slave.recorder.columns("/scheme")["drift"]
    drift_off = fig45["tdp_no_drift"].slave.recorder.columns("/scheme")["drift"]
    # built up (20.7 mm, the hold step's retreat included), then paid back to 0.19 mm
    assert drift_on.max() > 5e-3 and drift_on[-1] < 0.02 * drift_on.max()
    assert drift_off[-1] > 5e-3


# ---------------------------------------------------------------- switching schemes


def test_switching_scheme_changes_nothing_else() -> None:
    """Same operator reference, same channel (delays, losses, packets), and the same
    master and slave trajectories until the first contact force reaches the master."""
    common = ["scenario.duration=3.0",
              "channel.slave_to_master.loss={kind=\"bernoulli\", p=0.1}",
              "channel.master_to_slave.loss={kind=\"bernoulli\", p=0.1}"]
    runs = {name: _run(*common, f"scheme.name={name}") for name in ("none", "llewellyn", "tdp")}
    ref = runs["none"]
    m0 = ref.master.recorder.columns("/master/state")
    s0 = ref.slave.recorder.columns("/slave/state")
    t_contact = s0["t"][np.argmax(s0["contact"])]  # 1.41 s
    assert 1.0 < t_contact < 2.0
    for name in ("llewellyn", "tdp"):
        r = runs[name]
        m = r.master.recorder.columns("/master/state")
        s = r.slave.recorder.columns("/slave/state")
        np.testing.assert_array_equal(m["x_ref"], m0["x_ref"])  # operator reference
        for node, node0 in ((r.master, ref.master), (r.slave, ref.slave)):
            assert node.counters() == node0.counters()
            rx = node.recorder.columns("/channel/rx")
            rx0 = node0.recorder.columns("/channel/rx")
            for key in ("seq", "event", "injected_delay", "stamp", "t"):
                np.testing.assert_array_equal(rx[key], rx0[key])
        before_m = m["t"] < t_contact
        before_s = s["t"] < t_contact
        np.testing.assert_array_equal(m["seq"], m0["seq"])  # the packets sent, state by state
        np.testing.assert_array_equal(s["seq"], s0["seq"])
        for key in ("x_m", "v_m", "F_h", "F_fb"):
            np.testing.assert_array_equal(m[key][before_m], m0[key][before_m])
        for key in ("x_s", "v_s", "F_e", "x_ref"):
            np.testing.assert_array_equal(s[key][before_s], s0[key][before_s])
        assert ref.master.counters()["dropped"] > 0  # the losses did happen


# ------------------------------------------------------------------- bad messages


def _codec(send_type: str) -> MessageCodec:
    recv = MASTER_STATE if send_type == SLAVE_STATE else SLAVE_STATE
    return MessageCodec(dof=1, send_type=send_type, recv_type=recv, send_extra=ENERGY_FIELDS,
                        recv_extra=ENERGY_FIELDS,
                        limits={"position": 10.0, "velocity": 50.0, "force": 1e5})


def _packet(codec: MessageCodec, seq: int, e_in: float, e_out: float) -> bytes:
    if codec.send_type == SLAVE_STATE:
        data: dict[str, Any] = {"x_s": [0.0], "v_s": [0.0], "F_e": [0.0]}
    else:
        data = {"x_m": [0.0], "v_m": [0.0], "F_h": [0.0], "F_ed": [0.0]}
    period = 0.004 if codec.send_type == SLAVE_STATE else 0.001  # the sender's period
    return codec.encode(seq=seq, step=seq, t=seq * period, wall_ns=0,
                        data={**data, "E_in": e_in, "E_out": e_out})


@pytest.mark.parametrize("role, peer_type", [("master", SLAVE_STATE), ("slave", MASTER_STATE)])
def test_decreasing_energy_is_rejected(role: str, peer_type: str) -> None:
    """A packet whose cumulative energy goes backwards is rejected (counted by reason)
    and the observer keeps the last valid value."""
    sc = load_scenario(overrides=["scheme.name=tdp"])
    node = StationNode(role, sc, send=lambda raw: None, schedule="stamp")
    codec = _codec(peer_type)

    def run_until(t: float) -> None:
        while node.k * node.dt < t:
            node.step()

    node.link.ingest(_packet(codec, 0, 2.0, 0.5), 0)
    run_until(0.25)  # past the 0.2 s worst delay
    assert node.port.ledger.peer_in == 2.0
    node.link.ingest(_packet(codec, 1, 1.0, 0.5), node.k * node.period_ns)  # E_in went down
    node.link.ingest(_packet(codec, 2, 2.5, 0.4), node.k * node.period_ns)  # E_out went down
    run_until(0.5)
    assert node.link.stats.rejected_by_reason == {"energy": 2}
    assert node.port.ledger.peer_in == 2.0 and node.port.ledger.peer_out == 0.5
    node.link.ingest(_packet(codec, 3, 3.0, 0.5), node.k * node.period_ns)  # valid again
    run_until(0.75)
    assert node.port.ledger.peer_in == 3.0
    assert node.link.stats.rejected == 2 and node.link.stats.delivered == 2


def test_energy_check_cases() -> None:
    """Negative energies, and a late (older) packet that reports more than a newer one."""
    led = EnergyLedger()

    def msg(seq: int, e_in: float, e_out: float) -> Message:
        return Message(SLAVE_STATE, seq, seq, 0.0, 0, {"E_in": e_in, "E_out": e_out})

    with pytest.raises(MessageError) as err:
        led.check(msg(0, -1e-3, 0.0))
    assert err.value.reason == "energy"
    led.check(msg(5, 1.0, 1.0))
    led.check(msg(3, 0.5, 1.0))  # older and smaller: a late packet, fine
    led.check(msg(6, 1.0, 1.0))  # newer and equal: fine
    with pytest.raises(MessageError):
        led.check(msg(4, 1.5, 1.0))  # older but larger
    with pytest.raises(MessageError):
        led.check(msg(7, 1.0, 0.9))  # newer but smaller
    led.check(msg(7, 1.2, 1.0))


# ----------------------------------------------------------------------- the logs


def test_logs_and_plot_show_the_energies(tmp_path: Path) -> None:
    """The MCAP logs carry the observers and the controllers' actions, and
    ``teleop plot`` draws them in its energy and TDP panels (Fig. 4.5 right)."""
    from teleop.plot import build_figure, load_log

    _run(*FIG45, "scheme.name=tdp", "scenario.duration=2.5", log_dir=tmp_path)
    logs = [load_log(tmp_path / "master.mcap"), load_log(tmp_path / "slave.mcap")]
    fig = build_figure(logs)
    assert len(fig.axes) == 4
    energy, action = fig.axes[2], fig.axes[3]
    labels = {line.get_label() for line in energy.get_lines()}
    assert {"E_obs (master)", "E_obs (slave)", "E_diss (master)", "E_diss (slave)"} <= labels
    assert {line.get_label() for line in action.get_lines()} == {"alpha (master)", "beta (slave)"}
    alpha = next(ln for ln in action.get_lines() if ln.get_label() == "alpha (master)").get_ydata()
    assert np.max(alpha) > 0.9  # the first impact's feedback was cut (measured 0.98)
