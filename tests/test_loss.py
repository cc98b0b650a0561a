"""Tests of teleop.channel.loss: statistics, determinism, validation, cost."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from teleop.channel.loss import (
    LOSS_MODELS,
    BernoulliLoss,
    GilbertElliottLoss,
    NoLoss,
    make_loss_model,
)
from teleop.common.errors import ConfigError

N = 100_000


def flags(model, n: int = N) -> np.ndarray:
    """Loss flags of packets 0 .. n-1, queried in order."""
    return np.fromiter((model.lost(s) for s in range(n)), dtype=bool, count=n)


def bursts(lost: np.ndarray) -> np.ndarray:
    """Lengths of the runs of consecutive lost packets."""
    edges = np.diff(np.r_[0, lost.astype(np.int8), 0])
    return np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)


def chain_sigma(pi_bad: float, lam: float, n: int) -> float:
    """Std. dev. of the mean of a stationary two-state chain's indicator over n steps.

    ``lam = 1 - p_gb - p_bg`` is the chain's second eigenvalue; the asymptotic
    variance of the sample mean is ``pi (1 - pi) (1 + lam) / ((1 - lam) n)``.
    """
    return math.sqrt(pi_bad * (1 - pi_bad) * (1 + lam) / ((1 - lam) * n))


def test_none_never_loses() -> None:
    m = make_loss_model({"kind": "none"}, seed=0)
    assert isinstance(m, NoLoss)
    assert not flags(m, 10_000).any()
    assert m.expected_rate == 0.0 and repr(m) == "NoLoss()"


@pytest.mark.parametrize("p", [0.0, 0.01, 0.1, 0.5, 0.9])
def test_bernoulli_rate_within_binomial_bound(p: float) -> None:
    m = make_loss_model({"kind": "bernoulli", "p": p}, seed=7)
    assert isinstance(m, BernoulliLoss) and m.expected_rate == p
    rate = flags(m).mean()
    assert abs(rate - p) <= 5 * math.sqrt(p * (1 - p) / N)
    if p == 0.0:
        assert rate == 0.0


def test_bernoulli_losses_are_independent() -> None:
    lost = flags(make_loss_model({"kind": "bernoulli", "p": 0.2}, seed=3))
    both = np.mean(lost[1:] & lost[:-1])  # P(lost twice in a row) = p^2
    assert abs(both - 0.04) <= 5 * math.sqrt(0.04 * 0.96 / N)


@pytest.mark.parametrize(("p_gb", "p_bg"), [(0.01, 0.25), (0.05, 0.5), (0.002, 0.1), (0.3, 1.0)])
def test_gilbert_elliott_rate_and_mean_burst(p_gb: float, p_bg: float) -> None:
    m = make_loss_model({"kind": "gilbert_elliott", "p_gb": p_gb, "p_bg": p_bg}, seed=5)
    assert isinstance(m, GilbertElliottLoss)
    pi_bad = p_gb / (p_gb + p_bg)
    assert m.expected_rate == pytest.approx(pi_bad, rel=1e-12)
    lost = flags(m)
    assert abs(lost.mean() - pi_bad) <= 5 * chain_sigma(pi_bad, 1 - p_gb - p_bg, N)
    runs = bursts(lost)
    # Bursts are geometric with mean 1 / p_bg and std. dev. sqrt(1 - p_bg) / p_bg.
    assert (
        abs(runs.mean() - 1 / p_bg) <= 5 * math.sqrt(1 - p_bg) / p_bg / math.sqrt(len(runs)) + 1e-12
    )
    # Bursty, unlike Bernoulli at the same rate: a loss follows a loss w.p. 1 - p_bg.
    after_loss = lost[1:][lost[:-1]].mean()
    assert after_loss == pytest.approx(
        1 - p_bg, abs=5 * math.sqrt(p_bg * (1 - p_bg) / lost.sum()) + 1e-12
    )


def test_gilbert_elliott_with_partial_losses() -> None:
    params = {
        "kind": "gilbert_elliott",
        "p_gb": 0.02,
        "p_bg": 0.1,
        "loss_good": 0.05,
        "loss_bad": 0.7,
    }
    m = make_loss_model(params, seed=2)
    pi_bad = 0.02 / 0.12
    expected = (1 - pi_bad) * 0.05 + pi_bad * 0.7
    assert m.expected_rate == pytest.approx(expected, rel=1e-12)
    # The loss indicator mixes the chain's state (variance as above, scaled by the
    # loss-probability gap) with independent per-packet draws.
    sigma = math.hypot(
        0.65 * chain_sigma(pi_bad, 0.88, N), math.sqrt(expected * (1 - expected) / N)
    )
    assert abs(flags(m).mean() - expected) <= 5 * sigma


def test_gilbert_elliott_without_bad_state_never_loses() -> None:
    m = make_loss_model({"kind": "gilbert_elliott", "p_gb": 0.0, "p_bg": 0.5}, seed=1)
    assert m.expected_rate == 0.0
    assert not flags(m, 20_000).any()


def test_gilbert_elliott_chain_continues_across_blocks() -> None:
    # The chain is generated block by block; a burst must run on over a block
    # boundary exactly as inside a block: P(lost | previous lost) = 1 - p_bg.
    m = make_loss_model({"kind": "gilbert_elliott", "p_gb": 0.1, "p_bg": 0.1}, seed=8)
    block = 1024  # teleop.channel.delay._BLOCK
    pairs = np.array([(m.lost(b * block - 1), m.lost(b * block)) for b in range(1, 2001)])
    after_loss = pairs[pairs[:, 0], 1]
    assert abs(after_loss.mean() - 0.9) <= 5 * math.sqrt(0.09 / len(after_loss))


def test_gilbert_elliott_starts_stationary() -> None:
    # Over many seeds the first packet is lost with probability pi_bad.
    params = {"kind": "gilbert_elliott", "p_gb": 0.1, "p_bg": 0.1}
    first = np.mean([make_loss_model(params, seed=s).lost(0) for s in range(2000)])
    assert abs(first - 0.5) <= 5 * math.sqrt(0.25 / 2000)


# ------------------------------------------------------------------------- determinism

RANDOM_MODELS = {
    "bernoulli": {"kind": "bernoulli", "p": 0.3},
    "gilbert_elliott": {"kind": "gilbert_elliott", "p_gb": 0.05, "p_bg": 0.3},
    "gilbert_elliott_partial": {
        "kind": "gilbert_elliott",
        "p_gb": 0.05,
        "p_bg": 0.3,
        "loss_good": 0.1,
        "loss_bad": 0.8,
    },
}
ALL_MODELS = {**RANDOM_MODELS, "none": {"kind": "none"}}


def test_every_registered_kind_is_covered() -> None:
    assert sorted(LOSS_MODELS) == ["bernoulli", "gilbert_elliott", "none"]
    assert {p["kind"] for p in ALL_MODELS.values()} == set(LOSS_MODELS)


@pytest.mark.parametrize("name", sorted(ALL_MODELS))
def test_same_seed_same_flags_in_any_query_order(name: str) -> None:
    params = ALL_MODELS[name]
    n = 30_000  # many blocks, more than the cache keeps
    in_order = flags(make_loss_model(params, seed=11), n)
    assert np.array_equal(flags(make_loss_model(params, seed=11), n), in_order)
    # Shuffled over a few blocks (reordering as a network does it; the first query
    # may land in a later block than the chain has reached).
    shuffled = make_loss_model(params, seed=11)
    window = 6000
    got = np.empty(window, dtype=bool)
    for s in np.random.default_rng(0).permutation(window):
        got[s] = shuffled.lost(int(s))
    assert np.array_equal(got, in_order[:window])
    skipping = make_loss_model(params, seed=11)
    for s in range(n - 1, -1, -613):  # backwards and sparse: first call jumps to the end
        assert skipping.lost(s) == in_order[s]
    assert repr(skipping) == repr(make_loss_model(params, seed=11))


@pytest.mark.parametrize("name", sorted(RANDOM_MODELS))
def test_evicted_blocks_regenerate_identically(name: str) -> None:
    m = make_loss_model(RANDOM_MODELS[name], seed=4)
    first = [m.lost(s) for s in range(3000)]
    for s in range(0, 300_000, 5000):  # far beyond the block cache
        m.lost(s)
    assert [m.lost(s) for s in range(3000)] == first


@pytest.mark.parametrize("name", sorted(RANDOM_MODELS))
def test_different_seed_different_flags(name: str) -> None:
    a = flags(make_loss_model(RANDOM_MODELS[name], seed=1), 5000)
    b = flags(make_loss_model(RANDOM_MODELS[name], seed=2), 5000)
    assert not np.array_equal(a, b)
    assert repr(make_loss_model(RANDOM_MODELS[name], seed=1)) != repr(
        make_loss_model(RANDOM_MODELS[name], seed=2)
    )


def test_negative_seq_and_bad_seed_raise() -> None:
    for name in RANDOM_MODELS:
        with pytest.raises(ValueError, match="seq"):
            make_loss_model(RANDOM_MODELS[name], seed=0).lost(-1)
    with pytest.raises(TypeError):
        make_loss_model({"kind": "bernoulli", "p": 0.1}, seed=1.5)  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        make_loss_model({"kind": "bernoulli", "p": 0.1}, seed=-3)


# -------------------------------------------------------------------------- validation

BAD_CONFIGS: list[tuple[str, object, str, str]] = [
    # (case, params, expected key, expected message fragment)
    ("not a table", "bernoulli", "ch.loss", "table"),
    ("missing kind", {"p": 0.1}, "ch.loss.kind", "missing"),
    (
        "unknown kind",
        {"kind": "burst"},
        "ch.loss.kind",
        "unknown loss model 'burst'; known: bernoulli, gilbert_elliott, none",
    ),
    ("kind not a string", {"kind": 1}, "ch.loss.kind", "unknown loss model"),
    ("key on none", {"kind": "none", "p": 0.1}, "ch.loss.p", "unknown key"),
    ("unknown key", {"kind": "bernoulli", "p": 0.1, "q": 0.2}, "ch.loss.q", "unknown key"),
    ("missing p", {"kind": "bernoulli"}, "ch.loss.p", "missing"),
    ("bool p", {"kind": "bernoulli", "p": True}, "ch.loss.p", "number"),
    ("p = 1", {"kind": "bernoulli", "p": 1.0}, "ch.loss.p", "< 1"),
    ("p < 0", {"kind": "bernoulli", "p": -0.1}, "ch.loss.p", ">= 0"),
    ("p nan", {"kind": "bernoulli", "p": math.nan}, "ch.loss.p", "finite"),
    ("missing p_bg", {"kind": "gilbert_elliott", "p_gb": 0.1}, "ch.loss.p_bg", "missing"),
    ("p_gb > 1", {"kind": "gilbert_elliott", "p_gb": 1.2, "p_bg": 0.1}, "ch.loss.p_gb", "<= 1"),
    ("p_bg = 0", {"kind": "gilbert_elliott", "p_gb": 0.1, "p_bg": 0.0}, "ch.loss.p_bg", "> 0"),
    (
        "bool p_bg",
        {"kind": "gilbert_elliott", "p_gb": 0.1, "p_bg": False},
        "ch.loss.p_bg",
        "number",
    ),
    (
        "loss_good = 1",
        {"kind": "gilbert_elliott", "p_gb": 0.1, "p_bg": 0.1, "loss_good": 1.0},
        "ch.loss.loss_good",
        "< 1",
    ),
    (
        "loss_bad > 1",
        {"kind": "gilbert_elliott", "p_gb": 0.1, "p_bg": 0.1, "loss_bad": 2},
        "ch.loss.loss_bad",
        "<= 1",
    ),
    (
        "string loss_bad",
        {"kind": "gilbert_elliott", "p_gb": 0.1, "p_bg": 0.1, "loss_bad": "1"},
        "ch.loss.loss_bad",
        "number",
    ),
]


@pytest.mark.parametrize(
    ("case", "params", "key", "fragment"), BAD_CONFIGS, ids=[c[0] for c in BAD_CONFIGS]
)
def test_bad_config_names_the_key(case: str, params: object, key: str, fragment: str) -> None:
    with pytest.raises(ConfigError) as info:
        make_loss_model(params, seed=0, key="ch.loss")  # type: ignore[arg-type]
    assert info.value.key == key
    assert fragment in str(info.value)


def test_default_key_prefix() -> None:
    with pytest.raises(ConfigError) as info:
        make_loss_model({"kind": "bernoulli", "p": 2.0}, seed=0)
    assert info.value.key == "loss.p"


# -------------------------------------------------------------------------------- cost


@pytest.mark.parametrize("name", sorted(ALL_MODELS))
def test_ten_thousand_calls_are_cheap(name: str) -> None:
    m = make_loss_model(ALL_MODELS[name], seed=0)
    start = time.perf_counter()
    for s in range(10_000):
        m.lost(s)
    assert time.perf_counter() - start < 0.5
