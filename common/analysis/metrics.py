"""Metrics of a teleoperation run, from the logged columns (MCAP or memory).

Definitions (all on the wall-normal axis unless said otherwise):

- **hold window**: while the operator's reference stands pressed into the wall, from
  ``settle`` seconds after it got there until the release starts (``press`` script);
  for other scripts the last 30 % of the run.
- **contact losses**: contact -> no-contact transitions of the slave inside the hold
  window.
- **force envelope**: ``(max F_e - min F_e) / mean F_e`` inside the hold window.
- **stable**: no contact loss in the hold window, a force envelope below
  :data:`ENVELOPE_LIMIT`, and every logged value finite. A slowly diverging
  oscillation (the unfiltered Ke = 6000 N/m case of Fig. 4.4) fails through contact
  losses or its growing envelope; a settled contact has an envelope near 0.
- **force fidelity**: mean |F_fb| / mean |F_e| in the hold window (1 is perfect
  force reflection with k_f = 1; TDP lowers it).
- **free-motion tracking error**: RMS of ``x_s - k_p x_m^d`` (the slave against the
  delayed master reference it receives) while not in contact, all axes.
- **drift**: ``|x_s - k_p x_m|`` averaged over the last 0.5 s of the run, when both
  stand still after the contact episode.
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

__all__ = ["ENVELOPE_LIMIT", "dissipated_energy", "hold_window", "run_metrics"]

#: Largest force envelope in the hold window that still counts as stable.
ENVELOPE_LIMIT = 0.5


def hold_window(scenario: Scenario, settle: float = 1.0) -> tuple[float, float]:
    """The hold window [s] of a scenario (see module docstring)."""
    op = scenario.master.operator
    if op.script == "press":
        t1 = op.start_delay + op.approach_time
        t2 = t1 + op.hold_time
        return t1 + settle, min(t2, scenario.scenario.duration)
    T = scenario.scenario.duration
    return 0.7 * T, T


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
    a, b = hold_window(scenario)
    win = (ts >= a) & (ts <= b)
    finite = bool(np.isfinite(slave["x_s"]).all() and np.isfinite(master["x_m"]).all()
                  and np.isfinite(Fe).all())
    out: dict[str, Any] = {"finite": finite, "hold_window": [a, b]}
    if env.kind == "wall" and win.any():
        c = contact[win]
        losses = int(np.sum(c[:-1] & ~c[1:]))
        Fw = Fe[win]
        mean = float(Fw.mean())
        envelope = float((Fw.max() - Fw.min()) / mean) if mean > 1e-9 else float("inf")
        Ffb_m = np.interp(ts[win], tm, master["F_fb"][:, ax])
        fidelity = float(np.mean(np.abs(Ffb_m)) / max(1e-12, np.mean(np.abs(Fw))))
        out.update(contact_losses=losses, force_envelope=envelope, hold_force_mean=mean,
                   force_fidelity=fidelity,
                   stable=bool(finite and losses == 0 and envelope < ENVELOPE_LIMIT))
    else:
        out.update(contact_losses=0, force_envelope=0.0, hold_force_mean=0.0,
                   force_fidelity=float("nan"), stable=finite)
    out["max_contact_force"] = float(np.max(np.abs(Fe))) if len(Fe) else 0.0
    in_c = contact & (np.abs(Fe) > 0)
    out["rms_contact_force"] = float(np.sqrt(np.mean(Fe[in_c] ** 2))) if in_c.any() else 0.0
    free = ~contact
    err = slave["x_s"][free] - slave["x_ref"][free]
    out["free_motion_tracking_rms"] = float(np.sqrt(np.mean(err ** 2))) if err.size else 0.0
    tail = ts >= ts[-1] - 0.5
    xm_at_s = np.stack([np.interp(ts, tm, master["x_m"][:, k]) for k in range(master["x_m"].shape[1])], axis=1)
    out["drift"] = float(np.mean(np.linalg.norm(slave["x_s"][tail] - kp * xm_at_s[tail], axis=1)))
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
