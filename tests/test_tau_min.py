"""Tests of tau = "auto": the smallest certified filter constant tau_min (issue 11).

(4.29)-(4.30) are necessary, not sufficient; the two sets below come from the issue's
independent checks (true minimum about 1.64 tau_c; no tau at all).
"""

from __future__ import annotations

import pytest
from teleop.channel.schemes import make_scheme
from teleop.cli import main
from teleop.common.analysis.llewellyn import (
    ImpedanceParams,
    certificate,
    critical_filter_constant,
    minimum_filter_constant,
)
from teleop.common.errors import ConfigError
from teleop.common.runtime.scenario import load_scenario

ABOVE = ImpedanceParams(Mm=1.0, Dm=9.0, Km=0.0, Ms=0.1, Ds=10.0, Ks=5.0)  # round trip 0.1 s
NONE = ImpedanceParams(Mm=0.5, Dm=10.0, Km=0.0, Ms=0.1, Ds=9.0, Ks=30.0)  # round trip 0.5 s


def _impedance(p: ImpedanceParams) -> list[str]:
    return [f"impedance.{k}={getattr(p, k)!r}" for k in ("Mm", "Dm", "Km", "Ms", "Ds", "Ks")]


def _delay(one_way: float) -> list[str]:
    return [f'channel.{d}.delay={{kind="constant", d={one_way!r}}}'
            for d in ("master_to_slave", "slave_to_master")]


@pytest.fixture(scope="module")
def above():
    return minimum_filter_constant(ABOVE, 0.1)


def test_tau_min_certifies_and_not_one_percent_below(above) -> None:
    tau_c = critical_filter_constant(ABOVE)
    assert not certificate(ABOVE.replace(tau=tau_c), 0.1).ok  # (4.30) alone is not enough
    assert above.found and above.tau_c == tau_c
    assert above.tau_min / tau_c == pytest.approx(1.64, abs=0.01)  # measured 1.636
    assert certificate(ABOVE.replace(tau=above.tau_min), 0.1).ok
    assert not certificate(ABOVE.replace(tau=0.99 * above.tau_min), 0.1).ok
    assert "1.636 tau_c" in above.reason


def test_none_exists_is_said_plainly() -> None:
    fs = minimum_filter_constant(NONE, 0.5)
    assert not fs.found and fs.tau_min is None
    assert fs.reason.startswith("no filter constant certifies")
    # (4.29) bounds tau from above: past tau_max the stiffness condition fails too
    assert not certificate(NONE.replace(tau=1.01 * fs.tau_max), 0.5).ok
    assert "stiffness" in {f.name for f in certificate(NONE.replace(tau=1.01 * fs.tau_max), 0.5).failures}


def test_tau_max_below_tau_c_is_a_proof_of_none() -> None:
    stiff = NONE.replace(Ks=400.0)  # K_c,tau < Ks already at tau_c
    fs = minimum_filter_constant(stiff, 0.5)
    assert not fs.found and fs.tau_max < fs.tau_c and "no filter constant exists" in fs.reason


def test_sec_4_6_auto_is_tau_c() -> None:
    """Where tau_c certifies (the Sec. 4.6 tuning, 400 ms round trip) auto stays at it."""
    sc = load_scenario(None, ['scheme.tau="auto"'])
    scheme = make_scheme(sc)
    assert scheme.tau == pytest.approx(0.2 / 120 ** 0.5) and scheme.certificate.ok


def test_scheme_auto_uses_tau_min(above) -> None:
    sc = load_scenario(None, [*_impedance(ABOVE), *_delay(0.05), 'scheme.tau="auto"'])
    scheme = make_scheme(sc)
    assert scheme.tau == above.tau_min and scheme.certificate.ok


def test_scheme_auto_refuses_when_none_exists() -> None:
    with pytest.raises(ConfigError) as err:
        load_scenario(None, [*_impedance(NONE), *_delay(0.25), 'scheme.tau="auto"'])
    assert err.value.key == "scheme.tau"
    assert 'tau = "auto": no filter constant certifies for a 0.5 s round trip' in str(err.value)


def test_tune_prints_tau_c_and_tau_min(tmp_path, capsys, above) -> None:
    path = tmp_path / "t.toml"
    path.write_text("[impedance]\nMm = 1.0\nDm = 9.0\nMs = 0.1\nDs = 10.0\nKs = 5.0\n"
                    '[scheme]\nname = "llewellyn"\ntau = 0.0105\nround_trip_delay = 0.1\n')
    assert main(["tune", "--check", str(path)]) == 1
    out = capsys.readouterr().out
    line = next(ln for ln in out.splitlines() if ln.startswith("filter:"))
    assert f"tau_c = {above.tau_c:.6g} s" in line and f"tau_min = {above.tau_min:.6g} s" in line
