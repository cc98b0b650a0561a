"""Thesis Fig. 4.4 in lockstep: Sec. 4.6 tuning, variable 20-200 ms delay each way.

Ke = 600 N/m (De = 50): with and without the force-feedback filter, stable.
Ke = 6000 N/m (De = 50): unfiltered (`none`) turns unstable — force spikes and
repeated loss of contact while the operator holds — and `llewellyn` stays stable.
"Stable" is :func:`teleop.common.analysis.metrics.run_metrics`'s criterion: no contact loss in
the hold window and a force envelope below 0.5 of the mean hold force.

Measured (7 s runs, hold window 2.7-5.2 s, grip K_h = 300, D_h = 10): Ke = 6000
`none`: ~50 contact losses, envelope ~6.7, peak force ~24 N against a 3.5 N hold
force; `llewellyn`: 0 losses, envelope < 1e-3, peak ~7 N (the contact transient).
"""

from __future__ import annotations

import numpy as np
import pytest
from _support import make_scenario
from teleop.channel.schemes.llewellyn import ForceFilter
from teleop.common.analysis.metrics import run_metrics
from teleop.runner import run_inprocess

#: operator grips (K_h [N/m], D_h [Ns/m], M_h [kg]): compliant to firm. A very firm,
#: heavily damped grip (D_h >= 30 Ns/m) damps the unfiltered loop enough to keep it
#: stable, as the thesis notes: instability needs a stiff enough environment *and* a
#: compliant enough grip.
GRIPS = [(100.0, 5.0, 0.0), (300.0, 10.0, 0.0), (1000.0, 20.0, 0.0), (300.0, 2.0, 0.1)]

PRESS = ["scenario.duration=6.5", "master.operator.start_delay=0.2", "master.operator.approach_time=1.5",
         "master.operator.hold_time=3.5", "master.operator.release_time=1.0"]


def run(scheme: str, Ke: float, grip: tuple[float, float, float]) -> dict:
    K, D, M = grip
    sc = make_scenario(*PRESS, f"slave.environment.stiffness={Ke}", "slave.environment.damping=50",
                       f"master.operator.stiffness={K}", f"master.operator.damping={D}",
                       f"master.operator.mass={M}",
                       'scheme={name="none"}' if scheme == "none" else "scheme.tau=0.0189")
    r = run_inprocess(sc)
    return run_metrics(sc, r.master.recorder.columns("/master/state"), r.slave.recorder.columns("/slave/state"))


@pytest.mark.parametrize("grip", GRIPS, ids=lambda g: f"K{g[0]:g}-D{g[1]:g}-M{g[2]:g}")
def test_compliant_environment_both_stable(grip: tuple[float, float, float]) -> None:
    for scheme in ("none", "llewellyn"):
        m = run(scheme, 600.0, grip)
        assert m["stable"], (scheme, m)
        assert m["contact_losses"] == 0 and m["force_envelope"] < 0.05
        assert m["hold_force_mean"] > 1.0  # it really pressed


@pytest.mark.parametrize("grip", GRIPS, ids=lambda g: f"K{g[0]:g}-D{g[1]:g}-M{g[2]:g}")
def test_stiff_environment_unfiltered_unstable_filtered_stable(grip: tuple[float, float, float]) -> None:
    unfiltered = run("none", 6000.0, grip)
    filtered = run("llewellyn", 6000.0, grip)
    assert not unfiltered["stable"]
    assert unfiltered["contact_losses"] >= 10, unfiltered
    assert unfiltered["max_contact_force"] > 3 * filtered["hold_force_mean"]
    assert filtered["stable"], filtered
    assert filtered["contact_losses"] == 0 and filtered["force_envelope"] < 0.05


def test_force_filter_is_the_zoh_discretisation_of_4_27() -> None:
    from scipy.signal import cont2discrete, dlsim, tf2ss

    tau, dt = 0.0189, 1e-3
    f = ForceFilter(tau, dt, 1)
    u = np.r_[np.zeros(5), np.ones(200), -2 * np.ones(200)]
    y = np.array([f.step(np.array([x]))[0] for x in u])
    A, B, C, D = tf2ss([1.0], [tau**2, 2 * tau, 1.0])
    _, y_ref, _ = dlsim(cont2discrete((A, B, C, D), dt, method="zoh"), u)
    np.testing.assert_allclose(y, y_ref.ravel(), atol=1e-12)
    assert ForceFilter(0.0, dt, 1).step(np.array([3.0]))[0] == 3.0
