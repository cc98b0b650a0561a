"""Tests of teleop.channel.delay: statistics, determinism, validation, cost."""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from teleop.channel.delay import (
    DELAY_MODELS,
    ConstantDelay,
    DelayModel,
    JitterDelay,
    TraceDelay,
    VariableDelay,
    make_delay_model,
)
from teleop.common.errors import ConfigError

#: Thesis Sec. 4.6: variable delay between 20 ms and 200 ms each way.
THESIS = {"kind": "variable", "d_min": 0.02, "d_max": 0.2, "rate": 0.5}

TRACE_TEXT = """# t [s], delay [s]
t,delay
0.0, 0.05
1.0, 0.15   # ramp up
3.0, 0.10
4.0, 0.05
"""


@pytest.fixture
def trace_dir(tmp_path: Path) -> Path:
    (tmp_path / "trace.csv").write_text(TRACE_TEXT)
    return tmp_path


def delays(model: DelayModel, t: np.ndarray) -> np.ndarray:
    """Delays of packets 0, 1, ... sent at times ``t`` [s]."""
    return np.array([model.delay(i, float(x)) for i, x in enumerate(t)])


# ---------------------------------------------------------------------------- constant


def test_constant_is_exact() -> None:
    m = make_delay_model({"kind": "constant", "d": 0.05}, seed=0)
    assert isinstance(m, ConstantDelay)
    assert {m.delay(s, t) for s, t in [(0, 0.0), (7, 3.5), (10**9, -1.0)]} == {0.05}
    assert m.bounds == (0.05, 0.05)
    assert m.keeps_order
    assert repr(m) == "ConstantDelay(d=0.05)"


# ---------------------------------------------------------------------------- variable


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("t0", [0.0, 123456.789], ids=["t0=0", "t0=large"])
def test_random_walk_bounded_rate_limited_sweeping_ordered(seed: int, t0: float) -> None:
    m = make_delay_model(THESIS, seed=seed)
    dt = 1e-3
    t = t0 + np.arange(0.0, 60.0, dt)  # 6 epochs, so epoch joins are crossed
    d = delays(m, t)
    assert d.min() >= 0.02 and d.max() <= 0.2
    slope = np.abs(np.diff(d)) / np.diff(t)
    assert slope.max() <= 0.5 * (1 + 1e-6) + 1e-9
    assert (d.max() - d.min()) / (0.2 - 0.02) >= 0.8
    # It sweeps, not hovers: even each 10 s window spans most of the range.
    windows = d.reshape(6, -1)
    assert ((windows.max(axis=1) - windows.min(axis=1)) / 0.18).min() >= 0.6
    assert np.all(np.diff(t + d) > 0.0)
    assert m.keeps_order and m.bounds == (0.02, 0.2)


def test_random_walk_is_continuous_across_epochs() -> None:
    m = make_delay_model(THESIS, seed=5)
    epoch = m._epoch_len
    for e in range(1, 6):
        before, after = m.delay(0, e * epoch - 1e-9), m.delay(1, e * epoch + 1e-9)
        assert abs(after - before) <= 1e-8


def test_random_walk_holds_and_min_rate() -> None:
    params = {**THESIS, "min_rate": 0.4, "hold_max": 0.5}
    m = make_delay_model(params, seed=3)
    t = np.arange(0.0, 30.0, 1e-3)
    d = delays(m, t)
    slope = np.abs(np.diff(d)) / 1e-3
    moving = slope[slope > 1e-9]
    # Holds exist (flat stretches), ramps obey rate; the slowest ramps are the
    # epochs' closing segments, the only ones allowed below min_rate.
    assert (slope <= 1e-9).mean() > 0.2
    assert moving.max() <= 0.5 * (1 + 1e-6) + 1e-9
    assert np.median(moving) >= 0.4 * (1 - 1e-6)
    assert "min_rate=0.4" in repr(m) and "hold_max=0.5" in repr(m)


def test_variable_negative_time_clamps_to_zero() -> None:
    for params in (THESIS, {**THESIS, "profile": "sine", "period": 2.0}):
        m = make_delay_model(params, seed=1)
        assert m.delay(0, -5.0) == m.delay(1, 0.0)


def test_degenerate_range_is_constant() -> None:
    m = make_delay_model({**THESIS, "d_min": 0.1, "d_max": 0.1}, seed=1)
    assert {m.delay(i, 0.37 * i) for i in range(100)} == {0.1}


def test_sine_matches_formula() -> None:
    params = {**THESIS, "profile": "sine", "period": 4.0, "phase": 0.3}
    m = make_delay_model(params, seed=0)
    t = np.linspace(0.0, 20.0, 2001)
    expected = 0.11 + 0.09 * np.sin(2 * np.pi * t / 4.0 + 0.3)
    np.testing.assert_allclose(delays(m, t), expected, rtol=0, atol=1e-15)
    assert np.all(np.diff(t + delays(m, t)) > 0)
    assert delays(m, t).min() >= 0.02 and delays(m, t).max() <= 0.2
    assert "period=4.0" in repr(m) and "phase=0.3" in repr(m)


@settings(max_examples=25, deadline=None)
@given(
    d_min=st.floats(0.0, 0.5),
    span=st.floats(0.0, 0.5),
    rate=st.floats(0.01, 0.99),
    seed=st.integers(0, 2**32),
    t0=st.floats(0.0, 1e5),
)
def test_random_walk_invariants_for_any_parameters(
    d_min: float, span: float, rate: float, seed: int, t0: float
) -> None:
    m = VariableDelay(d_min=d_min, d_max=d_min + span, rate=rate, seed=seed)
    t = t0 + np.arange(0.0, 25.0, 5e-3)
    d = delays(m, t)
    assert d.min() >= d_min and d.max() <= d_min + span
    assert (np.abs(np.diff(d)) <= rate * np.diff(t) * (1 + 1e-6) + 1e-9).all()
    assert np.all(np.diff(t + d) > 0)


# ------------------------------------------------------------------------------ jitter


def test_uniform_jitter_statistics_and_overtaking() -> None:
    m = make_delay_model({"kind": "jitter", "base": 0.02, "spread": 0.05}, seed=4)
    n = 100_000
    t = np.arange(n) * 1e-3  # 1 kHz
    d = delays(m, t)
    assert d.min() >= 0.02 and d.max() <= 0.07
    sigma = 0.05 / math.sqrt(12 * n)
    assert abs(d.mean() - 0.045) < 5 * sigma
    arrival = t + d
    overtaken = np.sum(arrival[:-1] > arrival[1:])
    assert overtaken > 0.1 * n
    assert not m.keeps_order and m.bounds == (0.02, 0.07)


def test_exponential_jitter_is_truncated_with_the_truncated_mean() -> None:
    mean, top, base = 0.02, 0.05, 0.01
    m = make_delay_model(
        {"kind": "jitter", "base": base, "distribution": "exponential", "mean": mean, "max": top},
        seed=9,
    )
    n = 100_000
    x = delays(m, np.zeros(n)) - base
    assert x.min() >= 0 and x.max() <= top + 1e-15
    q = math.exp(-top / mean)
    expected = mean - top * q / (1 - q)
    assert abs(x.mean() - expected) < 5 * mean / math.sqrt(n)
    assert x.max() > 0.95 * top  # the tail reaches the truncation
    assert m.bounds == (base, base + top) and not m.keeps_order


def test_untruncated_exponential_has_infinite_bound() -> None:
    m = JitterDelay(distribution="exponential", mean=0.01, max=math.inf, seed=1)
    x = delays(m, np.zeros(50_000))
    assert m.bounds == (0.0, math.inf)
    assert abs(x.mean() - 0.01) < 5 * 0.01 / math.sqrt(50_000)


def test_zero_spread_jitter_keeps_order() -> None:
    m = make_delay_model({"kind": "jitter", "base": 0.03, "spread": 0.0}, seed=1)
    assert m.keeps_order and m.delay(5, 0.0) == 0.03


# ------------------------------------------------------------------------------- trace


def test_trace_exact_at_rows_interpolated_between_held_beyond(trace_dir: Path) -> None:
    m = make_delay_model({"kind": "trace", "path": "trace.csv"}, seed=0, base_dir=trace_dir)
    assert isinstance(m, TraceDelay)
    for t, d in [(0.0, 0.05), (1.0, 0.15), (3.0, 0.10), (4.0, 0.05)]:
        assert m.delay(0, t) == d
    assert m.delay(0, 0.5) == pytest.approx(0.10, abs=1e-15)
    assert m.delay(0, 2.0) == pytest.approx(0.125, abs=1e-15)
    assert m.delay(0, 3.25) == pytest.approx(0.0875, abs=1e-15)
    assert m.delay(0, -2.0) == 0.05 and m.delay(0, 100.0) == 0.05
    assert m.bounds == (0.05, 0.15)
    assert m.keeps_order
    assert "trace.csv" in repr(m) and "rows=4" in repr(m) and "sha256=" in repr(m)


def test_trace_repeat_wraps_time(trace_dir: Path) -> None:
    m = make_delay_model(
        {"kind": "trace", "path": "trace.csv", "repeat": True}, seed=0, base_dir=trace_dir
    )
    for t in (0.5, 2.0, 3.25):
        assert m.delay(0, t + 4.0 * 3) == pytest.approx(m.delay(0, t), abs=1e-12)
        assert m.delay(0, t - 4.0) == pytest.approx(m.delay(0, t), abs=1e-12)


def test_trace_absolute_path_and_order_flag(tmp_path: Path) -> None:
    f = tmp_path / "drop.csv"
    f.write_text("0,0.5\n0.1,0.1\n")  # slope -4: later packets overtake
    m = make_delay_model({"kind": "trace", "path": str(f)}, seed=0)
    assert not m.keeps_order
    g = tmp_path / "up.csv"
    g.write_text("0,0.1\n1,0.2\n")
    up = make_delay_model({"kind": "trace", "path": str(g), "repeat": True}, seed=0)
    assert not up.keeps_order  # the wrap steps the delay down from 0.2 to 0.1
    assert make_delay_model({"kind": "trace", "path": str(g)}, seed=0).keeps_order


# ------------------------------------------------------------------------- determinism

RANDOM_MODELS = {
    "variable": THESIS,
    "variable_hold": {**THESIS, "hold_max": 0.3},
    "jitter_uniform": {"kind": "jitter", "base": 0.01, "spread": 0.05},
    "jitter_exponential": {
        "kind": "jitter",
        "distribution": "exponential",
        "mean": 0.02,
        "max": 0.1,
    },
}
ALL_MODELS = {
    **RANDOM_MODELS,
    "constant": {"kind": "constant", "d": 0.07},
    "sine": {**THESIS, "profile": "sine", "period": 3.0},
    "trace": {"kind": "trace", "path": "trace.csv", "repeat": True},
}


def test_every_registered_kind_is_covered() -> None:
    assert sorted(DELAY_MODELS) == ["constant", "jitter", "trace", "variable"]
    assert {p["kind"] for p in ALL_MODELS.values()} == set(DELAY_MODELS)


@pytest.mark.parametrize("name", sorted(ALL_MODELS))
def test_same_seed_same_values_in_any_query_order(name: str, trace_dir: Path) -> None:
    params = ALL_MODELS[name]
    n = 5000
    seqs = np.arange(n)
    times = 25.0 * seqs / n  # covers several random-walk epochs and jitter blocks
    ref = make_delay_model(params, seed=11, base_dir=trace_dir)
    in_order = [ref.delay(int(s), float(t)) for s, t in zip(seqs, times, strict=True)]
    again = make_delay_model(params, seed=11, base_dir=trace_dir)
    assert [again.delay(int(s), float(t)) for s, t in zip(seqs, times, strict=True)] == in_order
    shuffled = make_delay_model(params, seed=11, base_dir=trace_dir)
    order = np.random.default_rng(0).permutation(n)
    got = {int(k): shuffled.delay(int(seqs[k]), float(times[k])) for k in order}
    assert [got[k] for k in range(n)] == in_order
    skipping = make_delay_model(params, seed=11, base_dir=trace_dir)
    for k in range(0, n, 97):
        assert skipping.delay(int(seqs[k]), float(times[k])) == in_order[k]
    assert repr(again) == repr(ref)


@pytest.mark.parametrize("name", sorted(RANDOM_MODELS))
def test_different_seed_different_values(name: str) -> None:
    a = make_delay_model(RANDOM_MODELS[name], seed=1)
    b = make_delay_model(RANDOM_MODELS[name], seed=2)
    t = np.arange(2000) * 5e-3
    assert not np.array_equal(delays(a, t), delays(b, t))
    assert repr(a) != repr(b)


def test_evicted_blocks_regenerate_identically() -> None:
    m = make_delay_model(RANDOM_MODELS["jitter_uniform"], seed=3)
    first = [m.delay(s, 0.0) for s in range(10)]
    for s in range(0, 200_000, 1000):  # far beyond the block cache
        m.delay(s, 0.0)
    assert [m.delay(s, 0.0) for s in range(10)] == first


def test_bad_time_and_seq_arguments_raise() -> None:
    walk = make_delay_model(THESIS, seed=1)
    with pytest.raises(ValueError, match="finite"):
        walk.delay(0, math.nan)
    with pytest.raises(ValueError, match="finite"):
        walk.delay(0, math.inf)
    with pytest.raises(ValueError, match="seq"):
        make_delay_model(RANDOM_MODELS["jitter_uniform"], seed=1).delay(-1, 0.0)
    with pytest.raises(TypeError):
        make_delay_model(THESIS, seed=True)  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        make_delay_model(THESIS, seed=-1)


# -------------------------------------------------------------------------- validation

BAD_CONFIGS: list[tuple[str, dict, str, str]] = [
    # (case, params, expected key, expected message fragment)
    ("not a table", [1, 2], "ch.delay", "table"),  # type: ignore[list-item]
    ("missing kind", {"d": 0.1}, "ch.delay.kind", "missing"),
    (
        "unknown kind",
        {"kind": "x"},
        "ch.delay.kind",
        "unknown delay model 'x'; known: constant, jitter, trace, variable",
    ),
    ("unknown key", {"kind": "constant", "d": 0.1, "dd": 1}, "ch.delay.dd", "unknown key"),
    ("missing d", {"kind": "constant"}, "ch.delay.d", "missing"),
    ("bool for float", {"kind": "constant", "d": True}, "ch.delay.d", "number"),
    ("string for float", {"kind": "constant", "d": "0.1"}, "ch.delay.d", "number"),
    ("negative d", {"kind": "constant", "d": -0.01}, "ch.delay.d", ">= 0"),
    ("nan d", {"kind": "constant", "d": math.nan}, "ch.delay.d", "finite"),
    ("inf d", {"kind": "constant", "d": math.inf}, "ch.delay.d", "finite"),
    ("d_min > d_max", {**THESIS, "d_min": 0.3}, "ch.delay.d_max", ">= d_min"),
    ("negative d_min", {**THESIS, "d_min": -0.1}, "ch.delay.d_min", ">= 0"),
    ("missing d_max", {"kind": "variable", "d_min": 0.1}, "ch.delay.d_max", "missing"),
    ("rate = 1", {**THESIS, "rate": 1.0}, "ch.delay.rate", "< 1"),
    ("rate > 1", {**THESIS, "rate": 1.5}, "ch.delay.rate", "< 1"),
    ("rate = 0", {**THESIS, "rate": 0}, "ch.delay.rate", "> 0"),
    ("bool rate", {**THESIS, "rate": False}, "ch.delay.rate", "number"),
    ("unknown profile", {**THESIS, "profile": "square"}, "ch.delay.profile", "random_walk, sine"),
    ("min_rate > rate", {**THESIS, "min_rate": 0.6}, "ch.delay.min_rate", "<= rate"),
    ("negative hold", {**THESIS, "hold_max": -1.0}, "ch.delay.hold_max", ">= 0"),
    ("period on walk", {**THESIS, "period": 2.0}, "ch.delay.period", "profile"),
    ("sine without period", {**THESIS, "profile": "sine"}, "ch.delay.period", "missing"),
    (
        "sine too fast",
        {**THESIS, "profile": "sine", "period": 1.0},
        "ch.delay.period",
        "exceeds rate",
    ),
    (
        "hold on sine",
        {**THESIS, "profile": "sine", "period": 9.0, "hold_max": 1.0},
        "ch.delay.hold_max",
        "profile",
    ),
    ("negative base", {"kind": "jitter", "base": -0.1, "spread": 0.1}, "ch.delay.base", ">= 0"),
    ("missing spread", {"kind": "jitter", "base": 0.1}, "ch.delay.spread", "missing"),
    ("negative spread", {"kind": "jitter", "spread": -0.1}, "ch.delay.spread", ">= 0"),
    (
        "mean on uniform",
        {"kind": "jitter", "spread": 0.1, "mean": 0.1},
        "ch.delay.mean",
        "distribution",
    ),
    (
        "unknown distribution",
        {"kind": "jitter", "distribution": "pareto"},
        "ch.delay.distribution",
        "uniform, exponential",
    ),
    (
        "missing max",
        {"kind": "jitter", "distribution": "exponential", "mean": 0.1},
        "ch.delay.max",
        "missing",
    ),
    (
        "zero mean",
        {"kind": "jitter", "distribution": "exponential", "mean": 0.0, "max": 1.0},
        "ch.delay.mean",
        "> 0",
    ),
    ("missing trace", {"kind": "trace", "path": "nope.csv"}, "ch.delay.path", "cannot read"),
    ("path not a string", {"kind": "trace", "path": 3}, "ch.delay.path", "string"),
    (
        "repeat not bool",
        {"kind": "trace", "path": "trace.csv", "repeat": 1},
        "ch.delay.repeat",
        "true or false",
    ),
]


@pytest.mark.parametrize(
    ("case", "params", "key", "fragment"), BAD_CONFIGS, ids=[c[0] for c in BAD_CONFIGS]
)
def test_bad_config_names_the_key(
    case: str, params: dict, key: str, fragment: str, trace_dir: Path
) -> None:
    with pytest.raises(ConfigError) as info:
        make_delay_model(params, seed=0, key="ch.delay", base_dir=trace_dir)
    assert info.value.key == key
    assert fragment in str(info.value)


BAD_TRACES: list[tuple[str, str, str]] = [
    # (case, file text, message fragment incl. the offending line number)
    ("empty", "# only a comment\n\n", "no data rows"),
    ("header only", "t,delay\n", "no data rows"),
    ("three fields", "0,0.1\n1,0.1,7\n", "line 2: expected 't,delay'"),
    ("not a number", "t,delay\n0,0.1\n1,abc\n", "line 3: expected 't,delay'"),
    ("non-monotone t", "0,0.1\n2,0.1\n1,0.1\n", "line 3: t = 1 does not increase"),
    ("repeated t", "0,0.1\n0,0.2\n", "line 2: t = 0 does not increase"),
    ("negative delay", "0,0.1\n1,-0.1\n", "line 2: delay must be >= 0"),
    ("nan", "0,nan\n", "line 1: values must be finite"),
    ("second header", "t,delay\n0,0.1\nt,delay\n", "line 3: expected"),
]


@pytest.mark.parametrize(("case", "text", "fragment"), BAD_TRACES, ids=[c[0] for c in BAD_TRACES])
def test_malformed_trace_names_path_and_line(
    case: str, text: str, fragment: str, tmp_path: Path
) -> None:
    (tmp_path / "bad.csv").write_text(text)
    with pytest.raises(ConfigError) as info:
        make_delay_model(
            {"kind": "trace", "path": "bad.csv"}, seed=0, key="ch.delay", base_dir=tmp_path
        )
    assert info.value.key == "ch.delay.path"
    assert fragment in str(info.value)


def test_one_row_trace_cannot_repeat(tmp_path: Path) -> None:
    (tmp_path / "one.csv").write_text("0,0.1\n")
    assert (
        make_delay_model({"kind": "trace", "path": "one.csv"}, seed=0, base_dir=tmp_path).delay(
            0, 9.0
        )
        == 0.1
    )
    with pytest.raises(ConfigError) as info:
        make_delay_model(
            {"kind": "trace", "path": "one.csv", "repeat": True}, seed=0, base_dir=tmp_path
        )
    assert info.value.key == "delay.repeat"


def test_integers_are_accepted_as_seconds() -> None:
    m = make_delay_model({"kind": "variable", "d_min": 0, "d_max": 1, "rate": 0.5}, seed=0)
    assert m.bounds == (0.0, 1.0) and isinstance(m.delay(0, 1.0), float)


# -------------------------------------------------------------------------------- cost


@pytest.mark.parametrize("name", sorted(ALL_MODELS))
def test_ten_thousand_calls_are_cheap(name: str, trace_dir: Path) -> None:
    m = make_delay_model(ALL_MODELS[name], seed=0, base_dir=trace_dir)
    start = time.perf_counter()
    for s in range(10_000):
        m.delay(s, s * 1e-3)
    assert time.perf_counter() - start < 0.5
