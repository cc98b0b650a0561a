"""Issue 4, closed loop: a `teleop tune` tuning for a 0.4 s round trip, in lockstep with
the skeleton's stations over the variable 20-200 ms delay (0.4 s worst round trip).

Measured (10 s runs, hold window 3-7 s): the tuned loop holds contact with a force
envelope below 1e-3 for Ke = 1e2 ... 1e6 N/m; with the slave impedance x3 (Sec. 4.7's
second experiment) it violates (4.29)-(4.30) and oscillates: envelope 0.7 at
Ke = 1e4 and 0.23 at 1e6 with a compliant grip (K_h = 100, D_h = 2), against < 1e-3.
"""

from __future__ import annotations

import pytest
from _support import make_scenario
from teleop.channel.schemes import make_scheme
from teleop.common.analysis.llewellyn_tuning import TuningProblem, tune
from teleop.common.analysis.metrics import run_metrics
from teleop.common.errors import ConfigError
from teleop.runner import run_inprocess

GRIP = ["master.operator.stiffness=100", "master.operator.damping=2"]


@pytest.fixture(scope="module")
def tuning():
    return tune(TuningProblem(round_trip_delay=0.4, Dm_max=20.0, Ms_min=0.2)).params


def overrides(p, scale: float = 1.0) -> list[str]:
    return [f"impedance.Mm={p.Mm}", f"impedance.Dm={p.Dm}", f"impedance.Km={p.Km}",
            f"impedance.Ms={p.Ms * scale}", f"impedance.Ds={p.Ds * scale}", f"impedance.Ks={p.Ks * scale}",
            f"impedance.kp={p.kp}", f"impedance.kf={p.kf}", f"scheme.tau={p.tau}", *GRIP]


def metrics(ov: list[str], Ke: float) -> dict:
    sc = make_scenario(*ov, f"slave.environment.stiffness={Ke}", "slave.environment.damping=50")
    r = run_inprocess(sc)
    return run_metrics(sc, r.master.recorder.columns("/master/state"), r.slave.recorder.columns("/slave/state"))


@pytest.mark.parametrize("Ke", [1e2, 1e3, 1e4, 1e5, 1e6])
def test_tuned_loop_stable_from_soft_to_rigid(tuning, Ke: float) -> None:
    m = metrics(overrides(tuning), Ke)
    assert m["stable"], m
    assert m["contact_losses"] == 0 and m["force_envelope"] < 1e-2
    assert m["hold_force_mean"] > 1.0


def test_slave_impedance_times_three_is_refused_then_oscillates(tuning) -> None:
    ov = overrides(tuning, 3.0)
    with pytest.raises(ConfigError) as info:  # the start-up check refuses it ...
        make_scenario(*ov)
    assert "not absolutely stable" in str(info.value)
    allowed = [*ov, "scenario.allow_unstable=true"]  # ... unless told explicitly
    sc = make_scenario(*allowed)
    assert not make_scheme(sc).certificate.ok
    for Ke in (1e4, 1e6):
        tuned = metrics(overrides(tuning), Ke)
        tripled = metrics(allowed, Ke)
        assert tripled["force_envelope"] > 0.1, tripled
        assert tripled["force_envelope"] > 50 * max(tuned["force_envelope"], 1e-4)


def test_the_tuning_toml_snippet_is_a_scenario(tuning, tmp_path) -> None:
    # `teleop tune` writes [impedance] + [scheme]: a partial scenario the stations load.
    from teleop.common.runtime.scenario import load_scenario
    from teleop.tune import tuning_toml_text

    f = tmp_path / "tuning.toml"
    f.write_text(tuning_toml_text(tuning, 0.4))
    sc = load_scenario(f)
    assert sc.impedance.Ds == tuning.Ds and sc.scheme["tau"] == tuning.tau
    assert make_scheme(sc).certificate.ok
    # made for 0.4 s but run over a 2 x 0.3 s channel: refused at start-up
    with pytest.raises(ConfigError, match="0.6 s round trip"):
        load_scenario(f, ['channel.master_to_slave.delay={kind="constant", d=0.3}',
                          'channel.slave_to_master.delay={kind="constant", d=0.3}'])
