"""Tests of teleop.common.analysis.llewellyn: Llewellyn absolute stability, thesis Sec. 4.4."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import brentq
from teleop.common.analysis.llewellyn import (
    ImpedanceParams,
    certificate,
    check_params,
    critical_filter_constant,
    critical_stiffness,
    crossing_frequency,
    filtered_lower_envelope,
    frequency_grid,
    hybrid_matrix,
    llewellyn_from_hybrid,
    llewellyn_lambda,
    lower_envelope,
    tail_frequency,
)
from teleop.common.errors import AnalysisError

RT = 0.4  # round-trip delay of Sec. 4.6 and 4.7 [s]
SEC46 = ImpedanceParams(Mm=0.2, Dm=20.0, Km=0.0, Ms=0.2, Ds=6.0, Ks=40.0, kp=1.0, kf=1.0,
                        tau=0.0189)
SEC47 = ImpedanceParams(Mm=3.0, Dm=10.0, Km=0.0, Ms=3.0, Ds=10.0, Ks=8.33, kp=1.0, kf=1.0,
                        tau=0.3464)
FIG41 = ImpedanceParams(Mm=0.5, Dm=50.0, Km=0.0, Ms=0.5, Ds=39.0, Ks=759.0, kp=1.0, kf=1.0,
                        tau=0.5 / math.sqrt(50.0 * 39.0))


def dense_grid(d: float, w_max: float = 2000.0) -> np.ndarray:
    """An independent grid: log below 1 rad/s, 100 points per delay period above."""
    step = 2 * math.pi / (d * 100) if d > 0 else 0.5
    return np.concatenate([np.geomspace(1e-3, 1.0, 300), np.arange(1.0, w_max, step)])


# ----------------------------------------------------- two independent paths agree


@pytest.mark.parametrize("params", [SEC46, SEC46.replace(tau=0.0), SEC47, SEC47.scaled_slave(3),
                                    FIG41, SEC46.replace(Km=5.0, kp=2.0, kf=0.3)],
                         ids=["4.6", "4.6-unfiltered", "4.7", "4.7-x3", "fig4.1", "scaled"])
@pytest.mark.parametrize("forward", [None, 0.05, 0.35])
def test_closed_form_lambda_equals_hybrid_matrix(params: ImpedanceParams, forward) -> None:
    """(4.22)/(4.28) equal 2 Re h11 Re h22 - Re(h12 h21) - |h12 h21| from H(jw)."""
    w = dense_grid(RT)
    H = hybrid_matrix(params, w, RT, forward_delay=forward)
    re11, re22, lam_h = llewellyn_from_hybrid(H)
    lam = llewellyn_lambda(params, w, RT)
    np.testing.assert_allclose(lam, lam_h, rtol=0, atol=1e-12 * max(1.0, params.Dm / params.Ds))
    np.testing.assert_allclose(re11, params.Dm)  # Re(h11) = D_m (Sec. 4.4)
    assert np.all(re22 > 0)


@settings(max_examples=60, deadline=None)
@given(
    Dm=st.floats(0.1, 100), Ms=st.floats(0.01, 10), Ds=st.floats(0.1, 100),
    Ks=st.floats(0, 1000), k=st.floats(0.1, 3), tau=st.floats(0, 1), d=st.floats(0, 1),
)
def test_closed_form_matches_hybrid_random(Dm, Ms, Ds, Ks, k, tau, d) -> None:
    p = ImpedanceParams(Mm=1.0, Dm=Dm, Km=0.0, Ms=Ms, Ds=Ds, Ks=Ks, kp=k, kf=1.0, tau=tau)
    w = np.geomspace(1e-3, 1e4, 3000)
    lam_h = llewellyn_from_hybrid(hybrid_matrix(p, w, d))[2]
    scale = max(1.0, 2 * Dm / Ds, k)
    np.testing.assert_allclose(llewellyn_lambda(p, w, d), lam_h, rtol=0, atol=1e-11 * scale)


def test_unfiltered_is_4_22_literally() -> None:
    w = dense_grid(RT)
    p = SEC46
    first = 2 * p.Dm * p.Ds * w**2 / (p.Ds**2 * w**2 + (p.Ms * w**2 - p.Ks) ** 2)
    expected = first + p.kp * p.kf * (np.cos(RT * w) - 1)
    np.testing.assert_allclose(llewellyn_lambda(p, w, RT, filtered=False), expected, atol=1e-13)


def test_lambda_depends_on_round_trip_only() -> None:
    w = dense_grid(RT)
    a = llewellyn_from_hybrid(hybrid_matrix(SEC46, w, RT, forward_delay=0.02))[2]
    b = llewellyn_from_hybrid(hybrid_matrix(SEC46, w, RT, forward_delay=0.38))[2]
    np.testing.assert_allclose(a, b, atol=1e-12)


# ------------------------------------------------ low and high frequency bounds


@pytest.mark.parametrize("params", [SEC46, SEC47, SEC46.replace(tau=0.0), FIG41])
def test_second_derivative_at_origin_is_4_23(params: ImpedanceParams) -> None:
    """Finite differences of Lambda at w = 0 give (4.23) with d_rt -> d_rt + 2 tau."""
    h = 1e-3 / (RT + 2 * params.tau)
    w = np.array([h, 2 * h])
    lam = llewellyn_lambda(params, w, RT)
    # Lambda is even with Lambda(0) = 0: Lambda(h) = c h^2 / 2 + O(h^4); Richardson.
    second = (16 * lam[0] - lam[1]) / (12 * h * h) * 2
    k = params.kp * params.kf
    expected = 4 * params.Dm * params.Ds / params.Ks**2 - k * (RT + 2 * params.tau) ** 2
    assert second == pytest.approx(expected, rel=1e-5, abs=1e-9)
    # and K_c,tau is where (4.23) vanishes
    kct = critical_stiffness(params, RT)
    assert 4 * params.Dm * params.Ds / kct**2 == pytest.approx(k * (RT + 2 * params.tau) ** 2)


def test_sec_4_6_numbers() -> None:
    """Sec. 4.6: tau = 0.0189 s satisfies (4.30), Ks = 40 N/m satisfies (4.29)."""
    p = SEC46
    tau_c = 0.2 * math.sqrt(1.0 / (20.0 * 6.0))  # (4.30): Ms sqrt(kp kf/(Dm Ds)) ~ 0.01826 s
    k_ct = 2 * math.sqrt(20.0 * 6.0 / 1.0) / (2 * 0.0189 + 0.4)  # (4.29) ~ 50.04 N/m
    k_c = 2 * math.sqrt(20.0 * 6.0 / (1.0 * 0.4**2))  # (4.24) ~ 54.77 N/m
    assert critical_filter_constant(p) == pytest.approx(tau_c, rel=1e-14)
    assert critical_stiffness(p, RT) == pytest.approx(k_ct, rel=1e-14)
    assert critical_stiffness(p, RT, tau=0.0) == pytest.approx(k_c, rel=1e-14)
    assert 0.0189 >= tau_c and 40.0 < k_ct

    cert = certificate(p, RT)
    assert cert.ok, cert.describe()
    assert cert.lambda_min >= 0.0
    assert cert.lambda_min_unfiltered < -1.9  # the delay term reaches -2 kp kf
    assert cert.tau_c == pytest.approx(tau_c) and cert.K_c_tau == pytest.approx(k_ct)
    # the same grid without the filter
    w = frequency_grid(p, RT)
    assert np.min(llewellyn_lambda(p, w, RT)) >= 0.0
    assert np.min(llewellyn_lambda(p, w, RT, filtered=False)) < 0.0
    unfiltered = certificate(p.replace(tau=0.0), RT)
    assert not unfiltered.ok
    assert {c.name for c in unfiltered.failures} == {"lambda", "filter"}


def test_sec_4_7_numbers() -> None:
    """Sec. 4.7: Mm = Ms = 3, Dm = Ds = 10, Ks = 8.33, tau = 0.3464, 0.4 s round trip."""
    p = SEC47
    tau_c = 3.0 * math.sqrt(1.0 / (10.0 * 10.0))  # = 0.3 s
    k_ct = 2 * math.sqrt(10.0 * 10.0) / (2 * 0.3464 + 0.4)  # ~ 18.30 N/m
    assert critical_filter_constant(p) == pytest.approx(tau_c, rel=1e-14)
    assert critical_stiffness(p, RT) == pytest.approx(k_ct, rel=1e-14)
    assert 0.3464 >= tau_c and 8.33 < k_ct
    cert = certificate(p, RT)
    assert cert.ok, cert.describe()
    assert cert.lambda_min >= 0.0 and cert.lambda_min_unfiltered < -1.9
    # Dm = kp kf Ds: the envelope (4.25) only touches zero, at w = sqrt(Ks/Ms).
    assert crossing_frequency(p) == pytest.approx(math.sqrt(8.33 / 3.0))


def test_sec_4_7_slave_times_three_fails_the_filter_condition() -> None:
    """Sec. 4.7's second experiment: slave impedance x3 violates the tuning."""
    bad = SEC47.scaled_slave(3.0)
    cert = certificate(bad, RT)
    assert not cert.ok
    names = {c.name for c in cert.failures}
    assert "filter" in names and "lambda" in names
    tau_c = 9.0 * math.sqrt(1.0 / (10.0 * 30.0))
    assert cert.tau_ratio == pytest.approx(0.3464 / tau_c)
    filt = next(c for c in cert.failures if c.name == "filter")
    assert f"{100 * (1 - 0.3464 / tau_c):.3g} %" in filt.message
    assert cert.lambda_min < 0.0


def test_stiffness_violation_is_reported_with_amount() -> None:
    k_ct = critical_stiffness(SEC46, RT)
    cert = certificate(SEC46.replace(Ks=1.2 * k_ct), RT)
    stiff = next(c for c in cert.failures if c.name == "stiffness")
    assert "by 20 %" in stiff.message
    assert "lambda" in {c.name for c in cert.failures}  # Lambda < 0 near w = 0 too
    assert 0.0 < cert.omega_first_negative < math.sqrt(cert.params.Ks / cert.params.Ms)
    # margin < 1 tightens only the stiffness condition
    strict = certificate(SEC46, RT, margin=0.5)
    assert [c.name for c in strict.failures] == ["stiffness"]


@pytest.mark.parametrize("params", [SEC46, FIG41, SEC46.replace(Ks=0.0),
                                    SEC46.replace(kp=2.0, kf=0.5, Ds=3.0)])
def test_w0_is_the_high_frequency_zero_of_the_envelope(params: ImpedanceParams) -> None:
    """(4.26) equals the largest zero of (4.25), found numerically with brentq."""
    env = lambda w: float(lower_envelope(params, np.array([w]))[0])  # noqa: E731
    # the envelope peaks at the slave natural frequency (2 Dm/Ds - 2 kp kf > 0 here)
    peak = math.sqrt(params.Ks / params.Ms) if params.Ks > 0 else 1e-6
    assert env(peak) > 0
    root = brentq(env, peak, 1e6, xtol=1e-12, rtol=1e-14)
    assert crossing_frequency(params) == pytest.approx(root, rel=1e-10)
    # Lambda is above its envelope and meets it where cos(d w) = -1 above w_0
    w = dense_grid(RT, 5 * root)
    assert np.all(llewellyn_lambda(params, w, RT, filtered=False)
                  >= lower_envelope(params, w) - 1e-12)
    w_touch = (2 * np.arange(200) + 1) * math.pi / RT
    w_touch = w_touch[w_touch > root * 1.01]
    assert np.all(llewellyn_lambda(params, w_touch, RT, filtered=False) < 0)


def test_w0_is_zero_without_crossing() -> None:
    p = SEC46.replace(Ds=25.0)  # Dm < kp kf Ds: the envelope is negative everywhere
    assert crossing_frequency(p) == 0.0
    w = np.geomspace(1e-2, 1e4, 2000)
    assert np.all(lower_envelope(p, w) < 0)


@pytest.mark.parametrize("params", [SEC46, SEC47, FIG41])
def test_tail_frequency_bounds_the_filtered_envelope(params: ImpedanceParams) -> None:
    tail = tail_frequency(params, RT)
    assert math.isfinite(tail)
    w = np.geomspace(tail * (1 + 1e-9), tail * 1e4, 3000)
    assert np.all(filtered_lower_envelope(params, w) >= -1e-12)
    if tail > 0:
        assert filtered_lower_envelope(params, np.array([tail * 0.99]))[0] < 0
    assert tail_frequency(params.replace(tau=0.9 * critical_filter_constant(params)), RT) == math.inf


def test_tau_equal_tau_c_decays_at_the_same_rate() -> None:
    """(4.30): at tau = tau_c both terms of (4.28) decay like 1/w^2 with equal weight."""
    p = SEC46.replace(tau=critical_filter_constant(SEC46))
    w = np.array([1e5, 1e6])
    slave = w**2 * (filtered_lower_envelope(p, w) + 2 / (1 + (w * p.tau) ** 2))
    delay = w**2 * 2 / (1 + (w * p.tau) ** 2)
    np.testing.assert_allclose(slave, delay, rtol=1e-6)


def test_grid_resolves_the_delay_oscillation() -> None:
    p = SEC46
    w = frequency_grid(p, RT)
    period = 2 * math.pi / (RT + 2 * p.tau)
    high = w[w > 1.0]
    assert np.max(np.diff(high)) <= period / 40 * (1 + 1e-9)
    assert w[-1] >= 2 * tail_frequency(p, RT)
    assert w[-1] >= 20 * crossing_frequency(p)
    assert np.all(np.diff(w) > 0)


# -------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    "field,value",
    [("Mm", 0.0), ("Dm", -1.0), ("Ms", 0.0), ("Ds", 0.0), ("Ks", -1.0), ("Km", -0.1),
     ("kp", 0.0), ("kf", -2.0), ("tau", -0.01), ("Dm", math.nan), ("Ms", math.inf),
     ("Ks", "40"), ("Ds", True)],
)
def test_bad_params_raise_naming_the_parameter(field: str, value) -> None:
    kwargs = SEC46.as_dict()
    kwargs[field] = value
    with pytest.raises(AnalysisError) as info:
        ImpedanceParams(**kwargs)
    assert info.value.parameter == field
    assert str(info.value).startswith(f"{field}: ")


def test_bad_delay_raises() -> None:
    with pytest.raises(AnalysisError) as info:
        certificate(SEC46, -0.1)
    assert info.value.parameter == "round_trip_delay"
    with pytest.raises(AnalysisError) as info:
        certificate(SEC46, RT, margin=0.0)
    assert info.value.parameter == "margin"
    with pytest.raises(AnalysisError) as info:
        hybrid_matrix(SEC46, [1.0], RT, forward_delay=0.5)
    assert info.value.parameter == "forward_delay"


def test_from_mapping_names_missing_and_bad_keys() -> None:
    good = {"Mm": 1, "Dm": 2, "Ms": 1, "Ds": 1, "Ks": 0}
    p = ImpedanceParams.from_mapping(good, prefix="stations.")
    assert (p.Km, p.kp, p.kf, p.tau) == (0.0, 1.0, 1.0, 0.0)
    with pytest.raises(AnalysisError) as info:
        ImpedanceParams.from_mapping({k: v for k, v in good.items() if k != "Ds"}, prefix="stations.")
    assert info.value.parameter == "stations.Ds"
    with pytest.raises(AnalysisError) as info:
        ImpedanceParams.from_mapping({**good, "Ms": -1}, prefix="stations.")
    assert info.value.parameter == "stations.Ms"


# ------------------------------------------------------------------ certificate


def test_certificate_contents_and_json() -> None:
    cert = check_params(SEC46, RT)
    assert cert == certificate(SEC46, RT, margin=1.0)
    assert [c.name for c in cert.conditions] == [
        "poles", "imaginary_poles", "re_h11", "re_h22", "lambda", "stiffness", "filter"]
    assert cert.stiffness_ratio == pytest.approx(40.0 / critical_stiffness(SEC46, RT))
    data = json.loads(json.dumps(cert.to_dict(), allow_nan=False))
    assert data["ok"] is True and data["failures"] == []
    text = cert.describe()
    assert "SAFE" in text and "(4.29)" in text and "(4.30)" in text
    bad = certificate(SEC47.scaled_slave(3.0), RT)
    json.dumps(bad.to_dict(), allow_nan=False)
    assert "UNSAFE" in bad.describe() and "FAIL filter (4.30)" in bad.describe()


def test_no_delay_no_filter_is_absolutely_stable() -> None:
    cert = certificate(SEC46.replace(tau=0.0), 0.0)
    assert cert.ok, cert.describe()
    assert cert.K_c == math.inf
