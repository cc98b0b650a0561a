"""Transparency (2.24)-(2.25) and the small-gain condition (2.28)-(2.32), checked in closed loop."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from teleop.common.analysis.small_gain import TeleoperatorModel, small_gain_margin, transmitted_impedance
from teleop.common.runtime.scenario import load_scenario
from teleop.common.errors import AnalysisError
from teleop.runner import run_inprocess

WALL = Path(__file__).resolve().parents[1] / "deploy" / "scenarios" / "sec2_5_1_wall.toml"


def test_transmitted_impedance_limits() -> None:
    m = TeleoperatorModel(Mm=0.5, Dm=150, Ms=1.0, Ds=126.5, Ks=1000.0)
    w = np.logspace(-1, 3, 50)
    s = 1j * w
    np.testing.assert_allclose(transmitted_impedance(m, w, 0.0), m.Zm(s))              # (2.25b)
    np.testing.assert_allclose(transmitted_impedance(m, w, np.inf), m.Zm(s) + m.C(s))  # (2.25a)
    stiff = transmitted_impedance(m, w, 1e9 * (1 + 1 / s))
    np.testing.assert_allclose(stiff, m.Zm(s) + m.C(s), rtol=1e-5)


def test_small_gain_expansion_2_30() -> None:
    m = TeleoperatorModel(0.5, 20, 1.0, 126.5, 1000.0, Mh=0.1, Dh=30, Kh=300)
    w = np.logspace(-1, 3, 200)
    lhs = m.Ds**2 + m.Ks**2 / w**2
    rhs = (m.Dm + m.Dh) ** 2 + ((m.Mm + m.Mh) * w - m.Kh / w) ** 2
    r = small_gain_margin(m, omega=w)
    assert r.satisfied == bool(np.all(lhs < rhs))
    np.testing.assert_allclose(r.margin, np.sqrt(rhs / lhs).min(), rtol=1e-12)
    assert not r.low_frequency and not r.damping_rule
    with pytest.raises(AnalysisError):
        TeleoperatorModel(0.5, 20, 0.0, 1, 1)


def _contact_oscillation(overrides: list[str]) -> tuple[float, float]:
    """Master velocity rms and force-feedback std while held against the wall (3.5-4.5 s)."""
    sc = load_scenario(WALL, ["scenario.clock=lockstep", "scenario.duration=4.5", *overrides])
    run = run_inprocess(sc)
    m = run.master.recorder.columns("/master/state")
    sel = (m["t"] > 3.5) & (m["t"] < 4.5)
    return float(np.sqrt(np.mean(m["v_m"][sel, 0] ** 2))), float(np.std(m["F_fb"][sel, 0]))


def test_violating_pair_oscillates_satisfying_pair_does_not() -> None:
    """(2.29) with the wall scenario's gains: a soft grip and a light master damping violate
    it (D_s k_p k_f = 126.5 > D_m + D_h = 50) and the contact oscillates; the file's
    tuning satisfies it and the contact is still."""
    bad = ["impedance.Dm=20.0", "master.operator.damping=30.0", "master.operator.stiffness=300.0"]
    sc_bad = load_scenario(WALL, bad)
    sc_good = load_scenario(WALL)
    r_bad = small_gain_margin(TeleoperatorModel.from_scenario(sc_bad))
    r_good = small_gain_margin(TeleoperatorModel.from_scenario(sc_good))
    assert not r_bad.satisfied and r_good.satisfied, (r_bad, r_good)
    v_bad, f_bad = _contact_oscillation(bad)
    v_good, f_good = _contact_oscillation([])
    assert v_bad > 0.02 and f_bad > 1.0       # a sustained oscillation (cm/s, N)
    assert v_good < 1e-3 and f_good < 0.05    # at rest against the wall


def test_tune_small_gain_cli(tmp_path, capsys) -> None:
    from teleop.cli import main

    assert main(["tune", "--small-gain", str(WALL)]) == 0
    assert "(2.29) |C| < |Z_h + Z_m| for all w: holds" in capsys.readouterr().out
    bad = tmp_path / "bad.toml"
    text = WALL.read_text().replace("Dm = 150.0", "Dm = 20.0").replace("stiffness = 1500.0", "stiffness = 300.0")
    bad.write_text(text)
    assert main(["tune", "--small-gain", str(bad)]) == 1
    assert "FAILS" in capsys.readouterr().out
    assert main(["tune", "--small-gain", str(tmp_path / "missing.toml")]) == 2
