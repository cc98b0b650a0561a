"""Tests of teleop.common.analysis.transparency: thesis Sec. 4.5, (4.33)-(4.37)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import signal
from teleop.common.analysis.llewellyn import ImpedanceParams, hybrid_matrix
from teleop.common.analysis.transparency import (
    force_fidelity,
    force_fidelity_rigid,
    force_filter,
    master_impedance,
    slave_impedance,
    spring_damper_impedance,
    transmitted_impedance,
    transmitted_impedance_free,
    transmitted_impedance_rigid,
)
from teleop.common.errors import AnalysisError

P = ImpedanceParams(Mm=0.2, Dm=20.0, Km=3.0, Ms=0.2, Ds=6.0, Ks=40.0, kp=1.5, kf=0.8, tau=0.0189)
W = np.geomspace(1e-2, 1e4, 1500)
RT = 0.4


def test_rational_parts_match_scipy_signal() -> None:
    for got, (b, a) in [
        (master_impedance(P, W), ([P.Mm, P.Dm, P.Km], [1, 0])),
        (slave_impedance(P, W), ([P.Ms, P.Ds, P.Ks], [1, 0])),
        (force_filter(P, W), ([1], [P.tau**2, 2 * P.tau, 1])),
        (spring_damper_impedance(600.0, 50.0, W), ([50.0, 600.0], [1, 0])),
    ]:
        np.testing.assert_allclose(got, signal.freqs(b, a, worN=W)[1], rtol=1e-12)
    np.testing.assert_allclose(force_filter(P.replace(tau=0.0), W), 1.0)


@pytest.mark.parametrize("tau", [0.0, 0.0189])
def test_transmitted_impedance_equals_terminated_two_port(tau: float) -> None:
    """Z_t (4.33) equals h11 - h12 h21 Z_e / (1 + h22 Z_e) from H (4.20)-(4.21), F_e = Z_e x_s'."""
    p = P.replace(tau=tau)
    ze = spring_damper_impedance(6000.0, 50.0, W)
    H = hybrid_matrix(p, W, RT)
    h11, h12, h21, h22 = H[:, 0, 0], H[:, 0, 1], H[:, 1, 0], H[:, 1, 1]
    expected = h11 - h12 * h21 * ze / (1 + h22 * ze)
    np.testing.assert_allclose(transmitted_impedance(p, W, ze, RT), expected, rtol=1e-10)


def test_limits_4_34_4_35() -> None:
    np.testing.assert_allclose(transmitted_impedance(P, W, 0.0, RT), transmitted_impedance_free(P, W))
    np.testing.assert_allclose(transmitted_impedance_free(P, W), master_impedance(P, W))
    np.testing.assert_allclose(transmitted_impedance(P, W, 1e12, RT),
                               transmitted_impedance_rigid(P, W, RT), rtol=1e-6)
    np.testing.assert_allclose(force_fidelity(P, W, 1e12, RT, forward_delay=0.1),
                               force_fidelity_rigid(P, W, RT, forward_delay=0.1), rtol=1e-6)


def _solve_two_port(p: ImpedanceParams, ze: np.ndarray, d1: float, d2: float) -> np.ndarray:
    """F_h / F_e by solving (4.18)-(4.19) (with the filter) for x_m' = 1 at each w."""
    s = 1j * W
    zm, zs, filt = master_impedance(p, W), slave_impedance(p, W), force_filter(p, W)
    out = np.empty(W.shape, dtype=complex)
    for i in range(W.size):
        # unknowns [x_s', F_e, F_h]
        A = np.array([[zs[i], 1.0, 0.0],                       # (4.19)
                      [-ze[i], 1.0, 0.0],                      # F_e = Z_e x_s'
                      [0.0, -p.kf * np.exp(-s[i] * d2) * filt[i], 1.0]])  # (4.18)
        b = np.array([p.kp * np.exp(-s[i] * d1) * zs[i], 0.0, zm[i]])
        xs, fe, fh = np.linalg.solve(A, b)
        out[i] = fh / fe
    return out


@pytest.mark.parametrize("d1", [0.05, 0.2, 0.35])
def test_force_fidelity_solves_the_two_port(d1: float) -> None:
    ze = spring_damper_impedance(600.0, 50.0, W)
    expected = _solve_two_port(P, ze, d1, RT - d1)
    np.testing.assert_allclose(force_fidelity(P, W, ze, RT, forward_delay=d1), expected, rtol=1e-9)


def test_force_fidelity_magnitude_depends_on_round_trip_only() -> None:
    ze = spring_damper_impedance(600.0, 50.0, W)
    a = np.abs(force_fidelity(P, W, ze, RT, forward_delay=0.05))
    b = np.abs(force_fidelity(P, W, ze, RT, forward_delay=0.3))
    np.testing.assert_allclose(a, b, rtol=1e-10)


def test_filter_leaves_master_impedance_at_high_frequency() -> None:
    """Sec. 4.5: after the filter poles the displayed impedance is the master's."""
    w = np.geomspace(1e4, 1e5, 50)
    rigid = transmitted_impedance_rigid(P, w, RT)
    np.testing.assert_allclose(np.abs(rigid), np.abs(master_impedance(P, w)), rtol=0.05)


def test_bad_inputs() -> None:
    with pytest.raises(AnalysisError) as info:
        spring_damper_impedance(0.0, 0.0, W)
    assert info.value.parameter == "Ke"
    with pytest.raises(AnalysisError) as info:
        spring_damper_impedance(-1.0, 1.0, W)
    assert info.value.parameter == "Ke"
    with pytest.raises(AnalysisError) as info:
        force_fidelity(P, W, 0.0, RT)
    assert info.value.parameter == "environment"
    with pytest.raises(AnalysisError) as info:
        transmitted_impedance(P, W, np.inf, RT)
    assert info.value.parameter == "environment"
    with pytest.raises(AnalysisError) as info:
        master_impedance(P, [0.0, 1.0])
    assert info.value.parameter == "omega"
