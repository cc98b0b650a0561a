"""Tests of teleop.common.analysis.llewellyn_tuning: the tuning problem (4.31)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from teleop.common.analysis.llewellyn import (
    ImpedanceParams,
    critical_filter_constant,
    critical_stiffness,
    crossing_frequency,
)
from teleop.common.analysis.llewellyn_tuning import TuningProblem, tune
from teleop.common.errors import AnalysisError

SEC46_BOUNDS = dict(round_trip_delay=0.4, Dm_max=20.0, Ms_min=0.2)


@pytest.fixture(scope="module")
def sec46():
    return tune(TuningProblem(**SEC46_BOUNDS))


def _assert_feasible(res, pb: TuningProblem) -> None:
    p = res.params
    assert 0 < p.Dm <= pb.Dm_max
    assert p.Ms >= pb.Ms_min
    assert p.Ds == pytest.approx(2 * math.sqrt(p.Ms * p.Ks), rel=1e-12)  # (4.31g)
    assert p.tau == pytest.approx(critical_filter_constant(p), rel=1e-12)  # (4.31f)
    assert p.Ks <= pb.margin * critical_stiffness(p, pb.round_trip_delay) * (1 + 1e-9)  # (4.31e)
    assert p.Ks >= pb.Ks_min * (1 - 1e-9)
    assert res.certificate.ok, res.certificate.describe()
    assert res.omega_0 == pytest.approx(crossing_frequency(p), rel=1e-12)


def test_solution_satisfies_constraints(sec46) -> None:
    pb = TuningProblem(**SEC46_BOUNDS)
    _assert_feasible(sec46, pb)
    assert set(sec46.active) == {"Dm_max", "Ms_min", "stiffness"}


def _random_feasible_w0(pb: TuningProblem, rng: np.random.Generator, n: int) -> np.ndarray:
    """w_0 of ``n`` random points satisfying (4.31b)-(4.31g) (vectorised rejection)."""
    k = pb.kp * pb.kf
    m = 200_000
    Dm = pb.Dm_max * rng.uniform(0.05, 1.0, m)
    Ms = pb.Ms_min * np.exp(rng.uniform(0, np.log(10), m))
    Ds = Dm / k * rng.uniform(0.01, 1.0, m)
    Ks = Ds**2 / (4 * Ms)  # (4.31g)
    tau = Ms * np.sqrt(k / (Dm * Ds))  # (4.31f), (4.30)
    k_ct = 2 * np.sqrt(Dm * Ds / k) / (2 * tau + pb.round_trip_delay)  # (4.29)
    ok = (Ks <= pb.margin * k_ct) & (Ks >= pb.Ks_min)
    idx = np.flatnonzero(ok)[:n]
    assert idx.size == n, "not enough feasible samples"
    return np.array([
        crossing_frequency(ImpedanceParams(Mm=1.0, Dm=Dm[i], Km=0.0, Ms=Ms[i], Ds=Ds[i],
                                           Ks=Ks[i], kp=pb.kp, kf=pb.kf)) for i in idx
    ])


@pytest.mark.parametrize("kwargs", [
    SEC46_BOUNDS,
    dict(round_trip_delay=0.4, Dm_max=10.0, Ms_min=3.0),
    dict(round_trip_delay=0.1, Dm_max=50.0, Ms_min=0.5, kp=2.0, kf=0.5, margin=0.3),
    dict(round_trip_delay=0.4, Dm_max=20.0, Ms_min=0.2, Ks_min=45.0),
], ids=["4.6", "4.7", "scaled", "Ks_min"])
def test_optimum_beats_random_feasible_points(kwargs) -> None:
    pb = TuningProblem(**kwargs)
    res = tune(pb)
    _assert_feasible(res, pb)
    rng = np.random.default_rng(1)
    others = _random_feasible_w0(pb, rng, 300)
    assert res.omega_0 >= others.max() * (1 - 1e-9)


def test_analytic_optimum_when_stiffness_is_slack() -> None:
    """With (4.31e) slack: Dm = Dm_max, Ms = Ms_min, Ds = 3/4 Dm/(kp kf) (derived)."""
    pb = TuningProblem(round_trip_delay=0.05, Dm_max=50.0, Ms_min=0.5)  # Fig. 4.1 bounds
    res = tune(pb)
    p = res.params
    assert "stiffness" not in res.active
    assert p.Dm == 50.0 and p.Ms == 0.5
    assert p.Ds == pytest.approx(0.75 * 50.0, rel=1e-6)
    assert p.Ks == pytest.approx(37.5**2 / 2.0, rel=1e-6)
    # the thesis's Fig. 4.1 tuning (Bm = 50, Ms = .5, Bs = 39, Ks = 759) is within 0.2 %
    fig41 = ImpedanceParams(Mm=0.5, Dm=50.0, Km=0.0, Ms=0.5, Ds=39.0, Ks=759.0)
    assert crossing_frequency(fig41) <= res.omega_0
    assert crossing_frequency(fig41) == pytest.approx(res.omega_0, rel=2e-3)


def test_reproduces_sec_4_6_tau() -> None:
    """Sec. 4.6's tau = 0.0189 s is tau_c of the (4.31) optimum at margin ~ 0.81."""
    res = tune(TuningProblem(**SEC46_BOUNDS, margin=0.81))
    assert round(res.params.tau, 4) == 0.0189
    assert round(res.params.Ds, 1) == 5.6  # thesis reports the rounded Ds = 6, Ks = 40
    assert res.params.Ks == pytest.approx(40.0, rel=0.03)


def test_reproduces_sec_4_7_tau() -> None:
    """Sec. 4.7's tau = 0.3464 s is tau_c of the (4.31) optimum (Ds = 7.5)."""
    res = tune(TuningProblem(round_trip_delay=0.4, Dm_max=10.0, Ms_min=3.0))
    assert round(res.params.tau, 4) == 0.3464
    assert res.params.Ds == pytest.approx(7.5, rel=1e-6)


def test_deterministic(sec46) -> None:
    again = tune(TuningProblem(**SEC46_BOUNDS))
    assert again.params == sec46.params


def test_mm_default_and_passthrough() -> None:
    pb = TuningProblem(**SEC46_BOUNDS)
    assert pb.Mm == 0.2
    res = tune(TuningProblem(**SEC46_BOUNDS, Mm=1.5, Km=3.0))
    assert (res.params.Mm, res.params.Km) == (1.5, 3.0)


@pytest.mark.parametrize("field,value", [
    ("round_trip_delay", -0.1), ("Dm_max", 0.0), ("Ms_min", -1.0), ("kp", 0.0),
    ("kf", math.nan), ("margin", 0.0), ("margin", 1.5), ("Ks_min", -1.0), ("Mm", 0.0),
    ("seed", 1.5),
])
def test_bad_problem_raises_naming_the_parameter(field, value) -> None:
    kwargs = {**SEC46_BOUNDS, field: value}
    with pytest.raises(AnalysisError) as info:
        TuningProblem(**kwargs)
    assert info.value.parameter == field


def test_infeasible_minimum_stiffness() -> None:
    with pytest.raises(AnalysisError) as info:
        tune(TuningProblem(**SEC46_BOUNDS, Ks_min=500.0))
    assert info.value.parameter == "Ks_min"
    assert "at most K_s" in str(info.value)
