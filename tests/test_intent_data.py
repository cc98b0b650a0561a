"""Minimum-jerk generator (6.1) and the synthetic intention data of Sec. 6.2.1."""

from __future__ import annotations

import numpy as np
import pytest

from teleop.common.errors import ConfigError
from teleop.common.intent.data import DataSpec, generate, generate_pair, load_data
from teleop.common.intent.minjerk import Quintic, jerk_cost, min_jerk


def test_min_jerk_boundary_conditions() -> None:
    x0, xf = np.array([0.1, 0.9, 0.4]), np.array([0.7, 0.2, 0.5])
    v0, a0 = np.array([0.2, -0.1, 0.05]), np.array([-0.3, 0.4, 0.0])
    q = min_jerk(x0, xf, 2.5, v0, a0)
    t = np.array([0.0, 2.5])
    np.testing.assert_allclose(q.position(t), [x0, xf], atol=1e-12)
    np.testing.assert_allclose(q.velocity(t), [v0, np.zeros(3)], atol=1e-12)
    np.testing.assert_allclose(q.acceleration(t), [a0, np.zeros(3)], atol=1e-11)
    # From rest: the classic 10 s^3 - 15 s^4 + 6 s^5 profile.
    r = min_jerk(x0, xf, 4.0)
    s = 0.3
    np.testing.assert_allclose(r.position(np.array([4.0 * s]))[0], x0 + (xf - x0) * (10 * s**3 - 15 * s**4 + 6 * s**5))


def test_min_jerk_is_jerk_optimal() -> None:
    """Any admissible perturbation (zero value, slope, curvature at both ends) raises (6.1)."""
    rng = np.random.default_rng(3)
    q = min_jerk(np.zeros(2), np.array([0.5, -0.3]), 2.0, np.array([0.1, 0.0]), np.array([0.0, 0.2]))
    c0 = jerk_cost(q)
    T = q.duration
    # t^3 (T - t)^3 vanishes with its first two derivatives at 0 and T; times t^k stays admissible.
    for k in range(4):
        eta = np.zeros((10, 2))
        b = np.polynomial.polynomial.polymul([0, 0, 0, 1], np.polynomial.polynomial.polypow([T, -1], 3))
        b = np.polynomial.polynomial.polymul(b, [0] * k + [1])
        eta[: b.size] = np.outer(b, rng.normal(size=2)) * 1e-2
        coeffs = np.zeros((10, 2))
        coeffs[:6] = q.coeffs
        for eps in (1.0, -1.0, 0.1):
            pert = _Poly(coeffs + eps * eta, T)
            np.testing.assert_allclose(pert.position(np.array([0.0, T])), q.position(np.array([0.0, T])), atol=1e-9)
            assert _cost(pert) > c0
    # And the cost equals the analytic value for a rest-to-rest reach: 720 D^2 / T^5.
    r = min_jerk(np.zeros(1), np.ones(1), 2.0)
    assert jerk_cost(r) == pytest.approx(720 / 2.0**5, rel=1e-6)


class _Poly:
    def __init__(self, c: np.ndarray, T: float) -> None:
        self.c, self.T = c, T

    def position(self, t: np.ndarray) -> np.ndarray:
        return np.stack([np.polynomial.polynomial.polyval(t, self.c[:, j]) for j in range(self.c.shape[1])], -1)

    def jerk(self, t: np.ndarray) -> np.ndarray:
        d = [np.polynomial.polynomial.polyder(self.c[:, j], 3) for j in range(self.c.shape[1])]
        return np.stack([np.polynomial.polynomial.polyval(t, dj) for dj in d], -1)


def _cost(p: _Poly) -> float:
    from scipy.integrate import simpson

    t = np.linspace(0, p.T, 4001)
    return float(simpson(np.sum(p.jerk(t) ** 2, axis=1), x=t))


SMALL = DataSpec(n_direct=40, n_change=40)


def test_data_is_seeded_and_independent() -> None:
    a1, b1 = generate_pair(SMALL, 7)
    a2, _ = generate_pair(SMALL, 7)
    np.testing.assert_array_equal(a1.pos, a2.pos)
    np.testing.assert_array_equal(a1.label, a2.label)
    assert not np.allclose(a1.pos[:, :5], b1.pos[:, :5])
    assert not np.array_equal(generate(SMALL, 8).pos, generate(SMALL, 9).pos)


def test_data_content_follows_the_spec() -> None:
    d = generate(DataSpec(n_direct=200, n_change=200), 11)
    dt = 1 / d.spec.rate_hz
    durations = (d.length - 1) * dt
    assert durations.min() >= 1.0 - dt / 2 and durations.max() <= 10.0 + dt / 2
    # Noise: measured minus clean has the specified std on real samples.
    m = d.mask
    assert np.std((d.pos - d.pos_clean)[m]) == pytest.approx(0.001, rel=0.05)
    assert np.std((d.vel - d.vel_clean)[m]) == pytest.approx(0.003, rel=0.05)
    goals = d.goals
    for i, inf in enumerate(d.info):
        n = d.length[i]
        np.testing.assert_allclose(d.pos_clean[i, 0], inf["start"], atol=1e-6)
        np.testing.assert_allclose(d.vel_clean[i, 0], 0.0, atol=1e-12)  # starts at rest
        last = inf["classes"][-1]
        end = d.pos_clean[i, n - 1]
        if last > 0:
            assert np.linalg.norm(end - goals[last - 1]) < 0.03 * 5
        else:
            assert np.min(np.linalg.norm(goals - np.array(inf["ends"][-1]), axis=1)) > 0.09
        # Labels switch exactly at the decision instant.
        if len(inf["classes"]) == 2:
            k = inf["change_step"]
            assert set(d.label[i, :k]) == {inf["classes"][0]} and set(d.label[i, k:n]) == {inf["classes"][1]}
        else:
            assert set(d.label[i, :n]) == {inf["classes"][0]}
        assert np.all(d.label[i, n:] == -1)
    # Classes are equally likely at the start of a reach.
    counts = np.bincount([inf["classes"][0] for inf in d.info], minlength=4)
    assert counts.min() > 60


def test_data_round_trip(tmp_path) -> None:
    d = generate(SMALL, 5)
    d.save(tmp_path, "val")
    e = load_data(tmp_path / "val.npz")
    assert e.spec == d.spec and e.info == d.info
    for k in ("pos", "vel", "pos_clean", "vel_clean", "label", "length"):
        np.testing.assert_array_equal(getattr(e, k), getattr(d, k))
    with pytest.raises(ConfigError, match="data"):
        load_data(tmp_path / "missing.npz")


def test_bad_spec_names_the_key() -> None:
    with pytest.raises(ConfigError, match="duration"):
        DataSpec(duration=(5.0, 1.0))
    assert isinstance(min_jerk(np.zeros(3), np.ones(3), 1.0), Quintic)
