"""Metrics of a teleoperation run, from the logged columns (MCAP or memory).

Windows come from the operator script (``press``: rest until ``t0 = start_delay``,
approach until ``t1 = t0 + approach_time``, hold until ``t2 = t1 + hold_time``,
release until ``t3 = t2 + release_time``):

- **hold window**: ``[t1 + 1 s, t2]``, from a second after the
  reference reached its pressed position (the contact) until the release starts.
  A run that ends before ``t2``, a script other than ``press``, or a scenario
  without a wall has no hold window.
- **drift window**: ``[t3 + 0.5 s, T]``, after the release has ended and the
  stations came to rest (``T`` the run's duration); none if the run ends first.

A metric whose window is missing or empty is *unavailable* (``None``), never a
pass: ``stable`` is then ``None`` too, and the matrix does not count the cell
stable.

Definitions (all on the wall-normal axis unless said otherwise):

- **contact losses**: contact -> no-contact transitions of the slave inside the hold
  window.
- **force envelope**: ``(max F_e - min F_e) / mean F_e`` inside the hold window.
- **stable**: no contact loss in the hold window, a force envelope below
  :data:`ENVELOPE_LIMIT`, and every logged value finite (``False`` whenever a value
  is not finite, ``None`` when the hold window is unavailable). A slowly diverging
  oscillation (the unfiltered Ke = 6000 N/m case of Fig. 4.4) fails through contact
  losses or its growing envelope; a settled contact has an envelope near 0.
- **hold fidelity** (``fidelity_hold``, the master-side criterion): mean |F_fb| /
  mean |F_e| in the hold window, the force the operator is given against the one
  the slave feels (1 is perfect force reflection with k_f = 1; TDP lowers it).
  ``force_fidelity`` is the same number (its older name).
- **free-motion tracking error**: RMS of ``x_s - k_p x_m^d`` (the slave against the
  delayed master reference it receives) while not in contact, all axes.
- **drift**: ``|x_s - k_p x_m|`` averaged over the drift window.
- **energy** (4.38): ``E(t) = int F_h x_m' dt - int F_e x_s' dt``; its minimum.
- **dissipation** (:func:`dissipated_energy`): energy the passivity controllers
  dissipated over the run, from their cumulative ``/scheme`` fields; None (n/a)
  for a scheme without one.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from teleop.common.scenario.config import Scenario

__all__ = ["ENVELOPE_LIMIT", "dissipated_energy", "drift_window", "hold_window", "run_metrics"]

#: Largest force envelope in the hold window that still counts as stable.
ENVELOPE_LIMIT = 0.5


def _script_times(scenario: Scenario) -> tuple[float, float, float, float] | None:
    """``(t0, t1, t2, t3)`` of a ``press`` script (see module docstring), else None."""
    op = scenario.master.operator
    if op.script != "press":
        return None
    t0 = op.start_delay
    t1 = t0 + op.approach_time
    t2 = t1 + op.hold_time
    return t0, t1, t2, t2 + op.release_time


def hold_window(scenario: Scenario, settle: float = 1.0) -> tuple[float, float] | None:
    """The hold window [s] of a scenario, or None when it has none (see module
    docstring: not a ``press`` script, no wall, or a run that ends before the
    release starts)."""
    times = _script_times(scenario)
    if times is None or scenario.slave.environment.kind != "wall":
        return None
    _, t1, t2, _ = times
    a = t1 + settle
    if scenario.scenario.duration < t2 or a >= t2:
        return None
    return a, t2


def drift_window(scenario: Scenario, settle: float = 0.5) -> tuple[float, float] | None:
    """The drift window [s]: after the release ended and the stations settled;
    None for a script without a release or a run that ends before."""
    times = _script_times(scenario)
    if times is None:
        return None
    a, T = times[3] + settle, scenario.scenario.duration
    return (a, T) if a < T else None


def _energy(t: np.ndarray, F: np.ndarray, v: np.ndarray) -> np.ndarray:
    p = np.sum(F * v, axis=1)
    dt = np.diff(t, prepend=t[0] - (t[1] - t[0] if len(t) > 1 else 0.0))
    return np.cumsum(p * dt)


def run_metrics(scenario: Scenario, master: Mapping[str, np.ndarray],
                slave: Mapping[str, np.ndarray]) -> dict[str, Any]:
    """Computes the metrics of one run.

    Args:
        scenario: the run's scenario.
        master: ``/master/state`` columns (t, x_m, v_m, F_h, F_fb, x_ref).
        slave: ``/slave/state`` columns (t, x_s, v_s, F_e, x_ref, contact).
    """
    env = scenario.slave.environment
    ax = env.axis if env.kind == "wall" else 0
    kp = scenario.impedance.kp
    ts, tm = slave["t"], master["t"]
    Fe = slave["F_e"][:, ax]
    contact = np.asarray(slave["contact"], dtype=bool)
    finite = bool(np.isfinite(slave["x_s"]).all() and np.isfinite(master["x_m"]).all()
                  and np.isfinite(Fe).all())
    hw = hold_window(scenario)
    win = (ts >= hw[0]) & (ts <= hw[1]) if hw is not None else np.zeros(len(ts), dtype=bool)
    out: dict[str, Any] = {"finite": finite, "hold_window": None if hw is None else list(hw)}
    hold: dict[str, Any] = dict.fromkeys(("contact_losses", "force_envelope", "hold_force_mean",
                                          "fidelity_hold"))
    if win.any():
        c = contact[win]
        losses = int(np.sum(c[:-1] & ~c[1:])) + int(not c[0])
        Fw = Fe[win]
        mean = float(Fw.mean())
        envelope = float((Fw.max() - Fw.min()) / mean) if mean > 1e-9 else float("inf")
        Ffb_m = np.interp(ts[win], tm, master["F_fb"][:, ax])
        fidelity = float(np.mean(np.abs(Ffb_m)) / max(1e-12, np.mean(np.abs(Fw))))
        hold.update(contact_losses=losses, force_envelope=envelope, hold_force_mean=mean,
                    fidelity_hold=fidelity)
        stable: bool | None = bool(finite and losses == 0 and envelope < ENVELOPE_LIMIT)
    else:
        stable = False if not finite else None  # unavailable: never a pass
    out.update(hold, force_fidelity=hold["fidelity_hold"], stable=stable)
    out["max_contact_force"] = float(np.max(np.abs(Fe))) if len(Fe) else 0.0
    in_c = contact & (np.abs(Fe) > 0)
    out["rms_contact_force"] = float(np.sqrt(np.mean(Fe[in_c] ** 2))) if in_c.any() else 0.0
    free = ~contact
    err = slave["x_s"][free] - slave["x_ref"][free]
    out["free_motion_tracking_rms"] = float(np.sqrt(np.mean(err ** 2))) if err.size else None
    dw = drift_window(scenario)
    out["drift_window"] = None if dw is None else list(dw)
    tail = (ts >= dw[0]) & (ts <= dw[1]) if dw is not None else np.zeros(len(ts), dtype=bool)
    if tail.any():
        xm_at_s = np.stack([np.interp(ts[tail], tm, master["x_m"][:, k])
                            for k in range(master["x_m"].shape[1])], axis=1)
        out["drift"] = float(np.mean(np.linalg.norm(slave["x_s"][tail] - kp * xm_at_s, axis=1)))
    else:
        out["drift"] = None
    Em = _energy(tm, master["F_h"], master["v_m"])
    Es = _energy(ts, slave["F_e"], slave["v_s"])
    E = np.interp(ts, tm, Em) - Es
    out["energy_min"] = float(E.min())
    out["energy_final"] = float(E[-1])
    return out


def dissipated_energy(scheme: Mapping[str, Mapping[str, np.ndarray]],
                      fields: Mapping[str, Sequence[str]]) -> float | None:
    """Energy dissipated by a scheme's passivity controllers over a run [J].

    A passivity controller (``tdp``) logs on ``/scheme`` the energy it has
    dissipated so far, a running sum that never decreases; this is the sum over
    both stations of those fields' last values.

    Args:
        scheme: role -> that station's ``/scheme`` columns (may be empty).
        fields: role -> names of its cumulative dissipated-energy fields.

    Returns:
        The total [J], or None when no port has such a field (a scheme without a
        passivity controller: "n/a", not 0).
    """
    total = 0.0
    found = False
    for role, names in fields.items():
        cols = scheme.get(role, {})
        for name in names:
            found = True
            x = np.asarray(cols.get(name, ()), dtype=float)
            if x.size:
                total += float(x[-1])
    return total if found else None
