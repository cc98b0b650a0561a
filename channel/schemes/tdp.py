"""``tdp``: time-domain passivity at both ports of the delayed two-port (thesis Sec. 4.6).

A passivity observer (PO) at each port books the energy that crosses it; a passivity
controller (PC) removes exactly what the observer says the channel would otherwise
produce. As in the PO/PC of Ryu, Hannaford, Artigas and Preusche for two-ports with
time-varying delay, each side sends its cumulative *input* energy and the other side
compares it with its own cumulative *output* energy. The force feedback is not
filtered: the controllers alone keep the channel passive.

Port powers
-----------
Positive into the two-port, from the power variables of (4.39):

- master port, at master step k (period dt_m): the feedback force against the master
  velocity::

      p_m = k_f F_e^d . v_m  [+ D_m |v_m|^2]

  ``F_e^d`` is the force this port returns (what (4.5) applies, after the PC) and
  ``v_m`` the master's *mean* velocity over the step, predicted from the master
  impedance (4.5) that the robust local controller enforces (``M_m``, ``D_m``,
  ``K_m`` of ``[impedance]``) with the handle force ``F_h`` held::

      v_m = x_m' + dt_m / (2 M_m) (F_h - D_m x_m' - K_m x_m - k_f F_e^d)

  so that ``p_m dt_m`` is the work of the held force over the step, also when a
  large force sample reverses the master within it (sampling x_m' at the start of
  the step misses that work and lets the channel push energy into the operator);
- slave port, at slave step k (period dt_s): the measured contact force against the
  motion of the reference the slave tracks::

      p_s = -k_p F_e . x_m^d'  [+ D_s |x_s' - k_p v_r|^2]

  ``x_m^d'`` is the reference's displacement over the step divided by dt_s: its
  mean velocity within the step, ``v_r = x_m^d' + a_m^d dt_s / 2`` with ``a_m^d``
  rebuilt by (4.12), plus the jump of the delivered master position at the step
  start (a varying delay moves the reference by more or less than the master moved,
  which is how a time-varying delay produces energy).

The bracketed terms are the local dampers of (4.39) (``local_dissipation = true``).
They are off by default: in the Sec. 4.6 scenario with K_e = 6e5 N/m an impact lasts
less than one 4 ms slave period, the force samples alias (tens to hundreds of N
against a 3.5 N mean), and the sampled damper terms credit the observers with energy
the contact never returned: the contact then chatters through the whole hold (seeds
1-3: 278-300 contact transitions, the last ones after 6.8 s, against 54-76, none
after 2.4 s, without them). The channel-only observers are the classic, more
conservative form.

Each step's energy ``p dt`` goes to the port's cumulative input energy ``E_in`` if
positive, to its output energy ``E_out`` if negative (4.38)-(4.39). Both are
monotone and travel in every packet (scalar fields ``E_in``, ``E_out`` of the master
and the slave messages). At the slave port a positive step energy is credited one
step late, with the smaller of the powers at the step's start and end contact
forces: when the slave leaves the wall within the step (the reference pulled back
faster than the contact lasts), the start sample would credit energy the contact
never returned, and the master would spend it on the next aliased force sample.

Observers and controllers
-------------------------
(4.40) at the master, (4.41) at the slave::

    W_m = E_in,s^d - E_out,m >= 0,        W_s = E_in,m^d - E_out,s >= 0

``E_in^d`` is the peer's input energy in the newest delivered packet; a late or lost
packet only makes it smaller (it is monotone), so the check only gets more
conservative. Both together give (4.39) >= 0. When a step's power would drive its
observer negative, the port's controller dissipates exactly the deficit, and books
it in ``E_diss``:

- master (velocity in, force out): the force fed back is scaled,
  ``F_e^d <- (1 - alpha) F_e^d``, with the smallest ``alpha`` in [0, 1] that keeps
  ``W_m >= 0`` (the largest feasible scaling ``g = 1 - alpha``: a root of the step's
  power, quadratic in g through v_m; with an empty observer and a still master
  holding a contact both 0 and a root just below 1 qualify, and the root is taken, so
  the operator feels the contact). ``E_diss`` books the power of the removed force
  against the master's motion, ``-alpha k_f F_e^d . v_m`` (>= 0 when the controller
  acts): a still master costs nothing, however long it holds;
- slave (force in, motion out): the reference is slowed along the force (parallel
  passivity controller), ``x_m^d' <- x_m^d' - b F_e`` with the smallest ``b >= 0``
  that keeps ``W_s >= 0``; logged as ``beta``, the fraction of the reference motion
  along F_e removed, in [0, 1]. The offset ``e`` this integrates is taken off the
  position too, ``x_m^d <- x_m^d - e``, and ``F_h^d`` is shifted by ``D_m e' + K_m e``
  so that (4.12) still rebuilds the master's own acceleration.

Guards: each controller only takes the channel's output towards zero (no force
feedback; a reference standing still along F_e), which never asks the actuators for
more than the unmodified command and always suffices: with monotone energies the
observer is non-negative before the step, and zero output makes the step's power
non-negative. So no damping or force bound is needed and no controller gain is
unbounded. The slave controller acts on any non-zero force (it scales the reference
along the unit force direction, so the division by |F_e|^2 cancels): a contact's
first sub-mN sample is paid for too. At the master a force below ``force_threshold``
is simply dropped. An observer that is negative (only by rounding) is not paid back,
but no step may make it worse.

Caps on the fed-back force
--------------------------
Two caps at the master only ever lower the scaling g (so every step stays as passive
as the observer demands):

- ``inelastic_stop`` [true]: the force may at most stop the master within the step,
  ``F . v_end(g) >= 0`` with ``v_end`` the step's end velocity under (4.5) (with
  credit, a still master may end it moving back at the damped return rate of
  "Hold", ``F^ . v_end(g) >= -v_ret``). The power
  constraint alone bounds the *mean* velocity, so a large force sample against a
  master moving into it (an aliased impact sample of tens of N) may reverse it,
  an elastic bounce that costs no energy but kicks the master back; in the Sec. 4.6
  runs at K_e = 6e5 N/m these kicks made the slave lose contact through the hold
  (seeds 3, 5, 7-9).
- ``force_cap_tau`` [0.05 s]: the rendered force is capped by a first-order low-pass
  of the received one (its projection on it), so single aliased samples are clipped
  while a settled force passes whole.

Hold
----
A master standing still against a contact with an empty observer (4.40) gets the
largest feasible force: the one that keeps it still, equal to the operator's push
``F_h``. Rendering more pushes the master back, ``k_f F_e^d . v_m < 0``: output
energy that needs credit, ``E_in,s^d``, and the slave port only books input energy
when its reference retreats against the contact force, ``-k_p F_e . x_m^d' > 0`` in
(4.39). With a still master that never happens, so alone the controllers freeze the
hold where the approach left it: the master deep in the wall (the slave controller
held the reference back meanwhile), the operator's push small. In the Sec. 4.6 runs
(20-200 ms variable delay) that gave hold fidelities (F_fb / F_e) of 0.36, 0.76 at
K_e = 6000 N/m and 0.14, 0.04 at 6e5 N/m (seeds 1, 2). Two passive steps start the
exchange of energy that lifts it:

- **hold step (slave).** While the master renders less than ``1 - hold_band`` of
  the contact force, ``d = F_e^ . ((1 - hold_band) F_lp - F_ed^d) > 0`` (``F_ed^d``
  the rendered force in the master's packet, ``F_lp`` a low-pass of ``F_e`` with
  time constant ``hold_filter_tau``), and the slave controller does not act, the
  reference retreats along the force::

      e' = min(d / (k_p K_s hold_tau), hold_max_rate) F_e / |F_e|

  (``K_s`` of ``[impedance]``: the slave's force then moves towards the rendered one
  with time constant ``hold_tau``, bounded by a slow rate, far below the contact's
  bandwidth at 6e5 N/m). Its port power is ``-k_p F_e . (x_m^d' - e') =
  -k_p F_e . x_m^d' + k_p |F_e| |e'|``: it only adds ``k_p F_e . e' >= 0`` to (4.39),
  so it never takes (4.41) below zero and needs no credit. The energy is booked as
  the slave's input energy (credited one step late like any other, logged as
  ``E_hold``), and through ``E_in,s`` it becomes the master's credit in (4.40). It is
  energy the contact really does on the port (the slave spring relaxes against the
  wall). The band stops it once the master renders most of the force, so it does
  not ratchet the contact force down against the fluctuations of a rendered force
  that follows the slave's a round trip late; the low-pass and the slow rate keep
  it from acting in phase with the ringing of a stiff, lightly damped contact
  (which it would pump: the 6000 N/m wall rings at 28 Hz with damping ratio 0.09).
  While it is on, the drift compensation waits for free motion (in contact it
  would push the reference back in, against the hold step, with whatever energy
  the observer had to spare in that step, and ring the wall).
- **damped return (master).** The inelastic stop lets the force end the step with
  the master moving back at ``v_ret`` instead of at rest: ``F^ . v_end(g) >=
  -v_ret``, with::

      v_ret = min(W_m / (return_tau |F|), return_max_rate,
                  F^ . (F_lp - F_free) / return_damping) - max(F^ . v_m, 0)   (>= 0)

  ``W_m`` the observer (4.40), ``F_lp`` the low-pass of the received force (the
  force cap's), ``F_free = F_h - D_m x_m' - K_m x_m`` the force that holds the
  master still. So the master spends its credit over ``return_tau`` at most, and
  returns like a damper of ``return_damping`` (5x D_m) driven by the force's excess
  over the operator's push, taken from the low-passed force: a rendered force that
  followed each sample would feed the contact's fluctuations back at unit gain
  through (4.12) (the slave rebuilds the master's acceleration, M_s = M_m) and the
  contact would chatter. A master moving into the force is still stopped
  inelastically (no bounce off an impact sample). The cap only lowers ``g``; the
  power constraint (4.40) still holds at every step, so the return never spends
  more than the observer holds.

The master moving back pulls the slave's reference back too, ``x_m^d' < 0``: the
slave books ``-k_p F_e . x_m^d' > 0``, more than the master spent as long as
``k_f F_ed <= k_p F_e``, and the return finances itself until the operator's push
meets the rendered force. (4.39) holds throughout, as does each of (4.40), (4.41)
at every step, and ``E_diss`` still counts only what the controllers took out.
Measured (lockstep Sec. 4.6, hold 3.5-7 s, seeds 1, 2): fidelity 0.997, 0.998 at
K_e = 6000 N/m (contact force 1.77, 2.00 N, spread 0.006, 0.007 N) and 0.996,
0.991 at 6e5 N/m (2.83, 3.17 N, spread 0.013, 0.041 N; seeds 1-9 all hold, spread
at most 0.093 N); llewellyn renders 1.00 of 3.51 and 3.53 N. In the default
matrix (seed 1, 48 tdp cells: 4 delays x 4 losses x 3 walls) every tdp cell is
stable, with hold fidelity 0.91-1.00 (0.01-1.00 before). TDP still lowers the
force feedback (Fig. 4.5), mostly by pressing less: the reference offset ``e``
that the slave controller and the hold step leave (11-50 mm) is paid back by the
drift compensation after the release.

Drift compensation
------------------
The slave controller and the hold step leave the slave's reference offset by ``e``
from the delayed master position. On a step where neither acts, the slave port
moves the reference back, ``e' = -lambda min(drift_gain |e|, drift_max_rate) e/|e|``, with the largest
``lambda`` in [0, 1] that keeps ``W_s >= 0``: it spends only the energy the observer
has to spare, computed from the same port power (thesis Sec. 4.6: possible because
the impedances are known). In free motion, where F_e = 0, it costs nothing and the
offset decays with time constant ``1 / drift_gain``; the energy spent is logged as
``E_drift``.

Watchdog
--------
While the peer is silent the node fades the returned force or blends the returned
reference towards a standing one; the ports book the values they returned. Both
fallbacks are passive and only take the port power towards zero: the booked output
energy stays an upper bound, while the booked input energy (the peer's credit) may
exceed the true one by what the fade removed.

Config keys (``[scheme]``, defaults in brackets): ``force_threshold`` [1e-3 N],
``drift_compensation`` [true], ``drift_gain`` [2.0 1/s], ``drift_max_rate``
[0.05 m/s], ``local_dissipation`` [false], ``inelastic_stop`` [true],
``force_cap_tau`` [0.05 s]; the hold (see "Hold"): ``hold_matching`` [true],
``hold_tau`` [0.5 s], ``hold_band`` [0.2, in [0, 1)], ``hold_max_rate``
[0.002 m/s], ``hold_filter_tau`` [0.1 s], ``return_tau`` [0.1 s; 0 = no return],
``return_max_rate`` [0.02 m/s], ``return_damping`` [100 Ns/m].

Logged on ``/scheme`` by each port: ``E_in``, ``E_out`` (own, [J]), ``E_obs`` (the
observer (4.40)/(4.41)), ``E_diss`` (dissipated by its controller), ``E_nc`` (the
delayed estimate of (4.39): own net energy plus the peer's last reported one),
``peer_E_in``; ``alpha`` (master) or ``beta``, ``E_drift``, ``E_hold`` (input
energy the hold step earned) and ``drift`` (|e| [m]) (slave).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from teleop.channel.schemes.base import (
    MasterPort,
    MasterView,
    Scheme,
    SlavePort,
    SlaveReference,
    SlaveView,
)
from teleop.common.errors import ConfigError, MessageError
from teleop.common.validate import boolean, number
from teleop.common.wire.messages import Message

__all__ = ["ENERGY_FIELDS", "EnergyLedger", "TdpMasterPort", "TdpParams", "TdpScheme", "TdpSlavePort"]

#: forces below this [N] are taken as zero (no division by them)
_TINY = 1e-12

#: energy fields each packet carries, in both directions [J]
ENERGY_FIELDS = ("E_in", "E_out")


@dataclass(frozen=True)
class TdpParams:
    """Parameters of both ports.

    Attributes:
        Mm: master mass M_m [kg].
        Dm: master damping D_m [Ns/m].
        Km: master stiffness K_m [N/m].
        Ds: slave damping D_s [Ns/m].
        kp: position scaling k_p.
        kf: force scaling k_f.
        force_threshold: below this |F_e| [N] the master controller drops the force
            and the slave controller does not act, instead of dividing by it.
        drift_compensation: move the slave reference back with spare energy.
        drift_gain: rate of the drift compensation [1/s].
        drift_max_rate: bound on the compensation's reference velocity [m/s].
        local_dissipation: count the D_m, D_s terms of (4.39) in the port powers.
        inelastic_stop: the master controller never feeds back more force than stops
            the master within the step (no elastic bounce off the force samples).
        force_cap_tau: time constant [s] of the low-pass that caps the fed-back force
            (spikes are clipped to it; 0 = no cap).
        Ks: slave stiffness K_s [N/m] (the hold step's force-to-position gain).
        hold_matching: the slave's hold step (module docstring, "Hold").
        hold_tau: its time constant [s].
        hold_band: the fraction of the contact force the master may render less
            before the hold step acts, in [0, 1).
        hold_max_rate: bound on its reference velocity [m/s].
        hold_filter_tau: time constant [s] of the low-pass of F_e it reads (0 = none).
        return_tau: the master spends its observer over at least this [s] on a
            return (0 = no return: the plain inelastic stop).
        return_max_rate: bound on the return velocity [m/s].
        return_damping: the return's damper [Ns/m] on the force excess.
    """

    Mm: float
    Dm: float
    Km: float
    Ds: float
    kp: float
    kf: float
    Ks: float
    force_threshold: float = 1e-3
    drift_compensation: bool = True
    drift_gain: float = 2.0
    drift_max_rate: float = 0.05
    local_dissipation: bool = False
    inelastic_stop: bool = True
    force_cap_tau: float = 0.05
    hold_matching: bool = True
    hold_tau: float = 0.5
    hold_band: float = 0.2
    hold_max_rate: float = 0.002
    return_tau: float = 0.1
    return_max_rate: float = 0.02
    return_damping: float = 100.0
    hold_filter_tau: float = 0.1


class EnergyLedger:
    """One port's cumulative energies and its view of the peer's (4.38)-(4.41).

    Attributes:
        E_in: own cumulative input energy [J] (monotone).
        E_out: own cumulative output energy [J] (monotone).
        peer_in: the peer's input energy in the newest delivered packet [J].
        peer_out: the peer's output energy in the newest delivered packet [J].
        E_diss: energy dissipated by this port's controller [J] (monotone).
    """

    def __init__(self) -> None:
        self.E_in = 0.0
        self.E_out = 0.0
        self.peer_in = 0.0
        self.peer_out = 0.0
        self.E_diss = 0.0
        self._checked: tuple[int, float, float] | None = None

    def __repr__(self) -> str:
        return (f"EnergyLedger(E_in={self.E_in:.6g}, E_out={self.E_out:.6g}, "
                f"peer_in={self.peer_in:.6g}, E_diss={self.E_diss:.6g})")

    @property
    def observer(self) -> float:
        """The passivity observer ``E_in,peer^d - E_out`` [J] of (4.40)/(4.41)."""
        return self.peer_in - self.E_out

    @property
    def net(self) -> float:
        """Delayed estimate of (4.39): own net energy plus the peer's reported one [J]."""
        return (self.E_in - self.E_out) + (self.peer_in - self.peer_out)

    def book(self, power: float, dt: float) -> None:
        """Adds one step's energy ``power * dt`` [W, s] to E_in or E_out."""
        if power >= 0.0:
            self.E_in += power * dt
        else:
            self.E_out -= power * dt

    def check(self, msg: Message) -> None:
        """Rejects a packet whose energies are negative or go backwards.

        A packet is compared with the valid packet of highest sequence number seen so
        far: a newer one may not report less energy, an older (late) one not more.
        A rejected packet changes nothing here, and is never delivered.

        Raises:
            MessageError: reason ``"energy"``.
        """
        e_in, e_out = float(msg.data["E_in"]), float(msg.data["E_out"])
        if e_in < 0.0 or e_out < 0.0:
            raise MessageError("energy", f"negative cumulative energy E_in={e_in!r}, E_out={e_out!r}")
        last = self._checked
        if last is not None:
            seq, l_in, l_out = last
            if msg.seq > seq and (e_in < l_in or e_out < l_out):
                raise MessageError(
                    "energy",
                    f"cumulative energy decreased: seq {msg.seq} has E_in={e_in!r}, E_out={e_out!r} "
                    f"after seq {seq} with E_in={l_in!r}, E_out={l_out!r}",
                )
            if msg.seq <= seq:
                if e_in > l_in or e_out > l_out:
                    raise MessageError(
                        "energy",
                        f"older packet seq {msg.seq} reports more energy (E_in={e_in!r}, "
                        f"E_out={e_out!r}) than seq {seq} (E_in={l_in!r}, E_out={l_out!r})",
                    )
                return
        self._checked = (msg.seq, e_in, e_out)

    def receive(self, msg: Message) -> None:
        """Takes the peer's energies from a delivered packet (never backwards)."""
        self.peer_in = max(self.peer_in, float(msg.data["E_in"]))
        self.peer_out = max(self.peer_out, float(msg.data["E_out"]))

    def outgoing(self) -> dict[str, float]:
        """The energy fields of the next packet."""
        return {"E_in": self.E_in, "E_out": self.E_out}

    def internals(self) -> dict[str, float]:
        """The ledger's numbers logged on ``/scheme`` by either port."""
        return {"E_in": self.E_in, "E_out": self.E_out, "E_obs": self.observer, "E_diss": self.E_diss,
                "E_nc": self.net, "peer_E_in": self.peer_in}


class _LedgerPort:
    """What both TDP ports do with their :class:`EnergyLedger`: send its energies and
    validate the peer's."""

    ledger: EnergyLedger

    def outgoing(self, view: Any) -> dict[str, float]:
        return self.ledger.outgoing()

    def check(self, msg: Message) -> None:
        self.ledger.check(msg)


def _smallest_positive_root(c2: float, c1: float, need: float) -> float:
    """Smallest x > 0 with ``c2 x^2 + c1 x = need``, for ``c2 >= 0`` and ``need > 0``.

    Returns ``inf`` when there is none (``c2 = 0`` and ``c1 <= 0``).
    """
    if c2 <= 0.0:
        return need / c1 if c1 > 0.0 else math.inf
    disc = math.sqrt(c1 * c1 + 4.0 * c2 * need)
    if c1 > 0.0:  # the cancellation-free form of (disc - c1) / (2 c2)
        return 2.0 * need / (c1 + disc)
    return (disc - c1) / (2.0 * c2)


def _crossing(q2: float, q1: float, slack: float) -> float:
    """The largest ``l`` in [0, 1] with ``q2 l^2 + q1 l + slack >= 0``, when ``slack >= 0``
    and ``q2 + q1 + slack < 0`` (non-negative at 0, negative at 1).

    The feasible set is an interval from 0: for a concave step power (``q2 < 0``) it
    ends at the larger root, for a convex one at the smaller. Taking the *largest*
    feasible scaling matters when the observer is empty and the unscaled step power
    a hair below zero (a still master holding a balanced contact): then both 0 and a
    root just below 1 are roots, and 0 would cut the whole force feedback.
    """
    if q2 == 0.0:
        return min(1.0, max(0.0, -slack / q1))
    disc = math.sqrt(max(q1 * q1 - 4.0 * q2 * slack, 0.0))
    den = -q1 + disc if q1 <= 0.0 else -q1 - disc  # both roots, cancellation-free
    roots = (2.0 * slack / den if den != 0.0 else math.inf, den / (2.0 * q2))
    inside = [r for r in roots if 0.0 <= r <= 1.0]
    if not inside:
        return 0.0
    return max(inside) if q2 < 0.0 else min(inside)


class TdpMasterPort(_LedgerPort, MasterPort):
    """Master port: observer (4.40) and force-scaling controller on F_e^d.

    Args:
        params: the scheme's parameters.
        dof: number of axes.
        dt: master period [s].
    """

    internal_fields = ("E_in", "E_out", "E_obs", "E_diss", "E_nc", "peer_E_in", "alpha")

    def __init__(self, params: TdpParams, dof: int, dt: float) -> None:
        self.p = params
        self.dt = dt
        self.ledger = EnergyLedger()
        self._Dl = params.Dm if params.local_dissipation else 0.0
        self._zero = np.zeros(dof)
        self.alpha = 0.0
        self._u = np.zeros(dof)  # the step's free mean velocity, set by power()
        self._s = 0.0
        self._F_lp = np.zeros(dof)  # low-pass of the received force (force_cap_tau)
        self._lp = 1.0 - math.exp(-dt / params.force_cap_tau) if params.force_cap_tau > 0.0 else 1.0

    def __repr__(self) -> str:
        return f"TdpMasterPort({self.ledger!r})"

    def power(self, F: np.ndarray, view: MasterView, dt: float) -> tuple[float, float, float]:
        """Coefficients of the step's port power in the feedback scale g [W]:
        ``p_m(g F) = q2 g^2 + q1 g + q0``."""
        p, kf, Dl = self.p, self.p.kf, self._Dl
        # mean velocity over the step under feedback g F: v_m = u - s g F
        u = view.v + (0.5 * dt / p.Mm) * (view.F_h - p.Dm * view.v - p.Km * view.x)
        s = 0.5 * dt * kf / p.Mm
        self._u, self._s = u, s
        F2 = float(F @ F)
        return s * F2 * (Dl * s - kf), float(F @ u) * (kf - 2.0 * Dl * s), Dl * float(u @ u)

    def feedback(self, msg: Message | None, fresh: bool, view: MasterView, dt: float) -> np.ndarray:
        led = self.ledger
        if msg is None:
            F = self._zero
        else:
            led.receive(msg)
            F = msg.data["F_e"]
        q2, q1, q0 = self.power(F, view, dt)
        c = -max(led.observer, 0.0) / dt  # the step's power may not fall below this [W]
        P1 = q2 + q1 + q0
        g = 1.0
        if P1 < c:
            if math.sqrt(float(F @ F)) <= self.p.force_threshold:
                g = 0.0
            else:
                g = _crossing(q2, q1, q0 - c)
        g = self._caps(F, view, g, (q2, q1, q0), c)
        P = (q2 * g + q1) * g + q0
        led.book(P, dt)
        if g < 1.0:
            # what the controller really takes out: the power of the force it removed,
            # (1 - g) k_f F_e^d, against the master's motion v_m(g) over the step (zero
            # while a still master holds a contact; not the counterfactual P(1) - P(g))
            v = self._u - self._s * g * F
            led.E_diss += max(-(1.0 - g) * self.p.kf * float(F @ v), 0.0) * dt
        self.alpha = 1.0 - g
        return F if g == 1.0 else g * F

    def _caps(self, F: np.ndarray, view: MasterView, g: float, q: tuple[float, float, float],
              c: float) -> float:
        """The two caps on the feedback scale (each only lowers it, so the step stays
        passive): an inelastic stop and the low-pass spike cap (module docstring)."""
        p = self.p
        if p.force_cap_tau > 0.0:
            self._F_lp = self._F_lp + self._lp * (F - self._F_lp)
        F2 = float(F @ F)
        if g <= 0.0 or F2 <= _TINY:
            return g
        caps = []
        if p.inelastic_stop:  # k_f g F may at most stop the master: F . v_end(g) >= -|F| v_ret
            v_end = 2.0 * self._u - view.v
            v_ret = 0.0
            if p.return_tau > 0.0:
                Fn = math.sqrt(F2)
                free = view.F_h - p.Dm * view.v - p.Km * view.x  # what holds the master still
                excess = max(float(F @ (self._F_lp - free)) / Fn, 0.0)
                v_ret = min(max(self.ledger.observer, 0.0) / (p.return_tau * Fn), p.return_max_rate,
                            excess / p.return_damping)
                # a master moving into the force is still stopped inelastically first
                v_ret = max(v_ret - max(float(F @ view.v) / Fn, 0.0), 0.0)
            caps.append((float(F @ v_end) + math.sqrt(F2) * v_ret) / (2.0 * self._s * F2))
        if p.force_cap_tau > 0.0:
            caps.append(float(F @ self._F_lp) / F2)
        q2, q1, q0 = q
        for cap in caps:
            cap = min(1.0, max(0.0, cap))
            if cap < g and (q2 * cap + q1) * cap + q0 >= c:
                g = cap
        return g

    def internals(self) -> dict[str, float]:
        return {**self.ledger.internals(), "alpha": self.alpha}


class TdpSlavePort(_LedgerPort, SlavePort):
    """Slave port: observer (4.41), parallel controller and drift compensation on x_m^d.

    Args:
        params: the scheme's parameters.
        dof: number of axes.
        dt: slave period [s].

    Attributes:
        offset: the reference offset e [m] (master units), shape (dof,).
    """

    internal_fields = ("E_in", "E_out", "E_obs", "E_diss", "E_nc", "E_drift", "E_hold", "peer_E_in", "beta",
                       "drift")

    def __init__(self, params: TdpParams, dof: int, dt: float) -> None:
        self.p = params
        self.dt = dt
        self.ledger = EnergyLedger()
        self._Dl = params.Ds if params.local_dissipation else 0.0
        self.offset = np.zeros(dof)
        self.E_drift = 0.0
        self.E_hold = 0.0
        self._F_lp = np.zeros(dof)  # low-pass of the contact force (hold_filter_tau)
        self._lp = 1.0 - math.exp(-dt / params.hold_filter_tau) if params.hold_filter_tau > 0.0 else 1.0
        self.beta = 0.0
        self._x_end: np.ndarray | None = None
        self._pending: tuple[np.ndarray, np.ndarray, float] | None = None

    def __repr__(self) -> str:
        return f"TdpSlavePort(drift={float(np.linalg.norm(self.offset)):.3g} m, {self.ledger!r})"

    def reference(self, msg: Message, fresh: bool, view: SlaveView, dt: float) -> SlaveReference:
        p, led, kp, Dl = self.p, self.ledger, self.p.kp, self._Dl
        led.receive(msg)
        d = msg.data
        x_md, v_md, F_hd, F_edd = d["x_m"], d["v_m"], d["F_h"], d["F_ed"]
        a_md = -(p.Dm * v_md + p.Km * x_md - F_hd + p.kf * F_edd) / p.Mm  # (4.12)
        v_in = v_md + (0.5 * dt) * a_md  # mean reference velocity within the step
        jump = 0.0 if self._x_end is None else x_md - self._x_end
        self._x_end = x_md + v_in * dt  # where the unmodified reference ends the step
        v_ch = v_in + jump / dt  # the reference's whole motion this step, per dt
        F = view.F_e
        self._credit(F, dt)
        Fn = math.sqrt(float(F @ F))
        self._F_lp = self._F_lp + self._lp * (F - self._F_lp)  # the hold step sees the settled force
        deficit = ((1.0 - p.hold_band) * float(F @ self._F_lp) - float(F @ F_edd)) / Fn if Fn > _TINY else 0.0
        a = view.v - kp * v_in  # x~' under the unmodified reference
        Fa, Fv, F2 = float(F @ a), float(F @ v_ch), float(F @ F)

        def power(edot: np.ndarray) -> float:
            t = a + kp * edot
            return Dl * float(t @ t) - kp * (Fv - float(F @ edot))

        p0 = Dl * float(a @ a) - kp * Fv
        c = -max(led.observer, 0.0) / dt  # the step's power may not fall below this [W]
        edot = np.zeros_like(x_md)
        beta = 0.0
        if p0 < c and Fv > 0.0 and F2 > _TINY * _TINY:
            # slow the reference along F_e; stopping it along F_e (b = Fv / F2) always suffices.
            # Any force, however small (a contact's first sub-mN sample too): beta is
            # (c - p0) / (k_p Fv) when D_l = 0, no division by |F_e|^2 is left.
            b = _smallest_positive_root(Dl * kp * kp * F2, kp * (2.0 * Dl * Fa + F2), c - p0)
            beta = min(1.0, b * F2 / Fv)
            edot = (beta * Fv / F2) * F
            pw = power(edot)
            led.E_diss += max(pw - p0, 0.0) * dt
        elif p.hold_matching and Fn > max(p.force_threshold, _TINY) and deficit > 0.0:
            rate = min(deficit / (kp * p.Ks * p.hold_tau), p.hold_max_rate)
            edot = (rate / Fn) * F
            pw = power(edot)
            self.E_hold += max(pw - p0, 0.0) * dt
        elif p.drift_compensation and self.offset.any() and not (p.hold_matching and Fn > p.force_threshold):
            e_norm = float(np.linalg.norm(self.offset))
            rate = min(p.drift_gain * e_norm, p.drift_max_rate, e_norm / dt)
            full = (-rate / e_norm) * self.offset
            q2 = Dl * kp * kp * float(full @ full)
            q1 = 2.0 * Dl * kp * float(a @ full) + kp * float(F @ full)
            lam = 1.0 if q2 + q1 + p0 - c >= 0.0 else _crossing(q2, q1, p0 - c)
            edot = lam * full
            pw = power(edot)
            self.E_drift += max(p0 - pw, 0.0) * dt
        else:
            pw = p0
        self.beta = beta
        if pw < 0.0:
            led.book(pw, dt)
        self._pending = (v_ch - edot, a + kp * edot, pw) if pw > 0.0 else None
        e = self.offset
        self.offset = e + edot * dt
        return SlaveReference(x_md - e, v_md - edot, F_hd - p.Dm * edot - p.Km * e, F_edd)

    def _credit(self, F_end: np.ndarray, dt: float) -> None:
        """Books the last step's input energy, with the smaller of the powers at its
        start and end forces (a contact that ends within the step returns nothing)."""
        if self._pending is None:
            return
        motion, damper, p_start = self._pending
        p_end = self._Dl * float(damper @ damper) - self.p.kp * float(F_end @ motion)
        self.ledger.book(max(0.0, min(p_start, p_end)), dt)
        self._pending = None

    def internals(self) -> dict[str, float]:
        return {**self.ledger.internals(), "E_drift": self.E_drift, "E_hold": self.E_hold, "beta": self.beta,
                "drift": float(np.linalg.norm(self.offset))}


_KEYS = ("force_threshold", "drift_compensation", "drift_gain", "drift_max_rate", "local_dissipation",
         "inelastic_stop", "force_cap_tau", "hold_matching", "hold_tau", "hold_max_rate", "return_tau",
         "return_max_rate", "return_damping", "hold_band", "hold_filter_tau")


class TdpScheme(Scheme):
    """Time-domain passivity: observers and controllers at both ports, energies in
    every packet.

    Attributes:
        params: the ports' parameters (impedance from ``[impedance]``).
    """

    name = "tdp"
    master_fields = ENERGY_FIELDS
    slave_fields = ENERGY_FIELDS

    def __init__(self, params: TdpParams) -> None:
        self.params = params

    @classmethod
    def from_config(cls, table: Mapping[str, Any], scenario: Any) -> TdpScheme:
        """Builds the scheme from ``[scheme]`` and the scenario's ``[impedance]``.

        Raises:
            ConfigError: an unknown key or a bad value, naming ``scheme.<key>``.
        """
        extra = sorted(set(table) - {"name", *_KEYS})
        if extra:
            raise ConfigError(f"scheme.{extra[0]}", f"unknown key for scheme 'tdp'; known: {', '.join(_KEYS)}")
        kw: dict[str, Any] = {}
        for key in ("force_threshold", "force_cap_tau", "return_tau", "return_max_rate", "hold_filter_tau"):
            if key in table:
                kw[key] = number(table[key], f"scheme.{key}", lo=0.0)
        if "hold_band" in table:
            kw["hold_band"] = number(table["hold_band"], "scheme.hold_band", lo=0.0, hi=1.0, hi_open=True)
        for key in ("drift_gain", "drift_max_rate", "hold_tau", "hold_max_rate", "return_damping"):
            if key in table:
                kw[key] = number(table[key], f"scheme.{key}", lo=0.0, lo_open=True, allow_inf=True)
        for key in ("drift_compensation", "local_dissipation", "inelastic_stop", "hold_matching"):
            if key in table:
                kw[key] = boolean(table[key], f"scheme.{key}")
        imp = scenario.impedance
        return cls(TdpParams(Mm=imp.Mm, Dm=imp.Dm, Km=imp.Km, Ds=imp.Ds, kp=imp.kp, kf=imp.kf, Ks=imp.Ks,
                             **kw))

    def describe(self) -> dict[str, Any]:
        return {"name": self.name, **{k: v for k, v in asdict(self.params).items() if k in _KEYS}}

    def master_port(self, dof: int, dt: float) -> MasterPort:
        return TdpMasterPort(self.params, dof, dt)

    def slave_port(self, dof: int, dt: float) -> SlavePort:
        return TdpSlavePort(self.params, dof, dt)
