"""The oracle bounds of common/intent/oracle.py: the predictor floor is the Bayes risk it
claims (checked by Monte Carlo against an independent posterior-mean predictor), and the
bounds hold against the shipped networks."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from teleop.common.intent.data import DataSpec, IntentData, generate
from teleop.common.intent.minjerk import min_jerk
from teleop.common.intent.oracle import direct_reach_accuracy, oracle_accuracy, oracle_classifier, oracle_predictor_floor


def _reaches_to_g1(n: int, seed: int) -> IntentData:
    """n direct reaches with the same start and duration, ends drawn around G1."""
    spec = DataSpec(n_direct=n, n_change=0)
    rng = np.random.default_rng(seed)
    x0, T, dt = np.array([0.7, 0.6, 0.9]), 2.4, 1.0 / spec.rate_hz
    t = np.arange(round(T / dt) + 1) * dt
    g = np.asarray(spec.goals[0])
    pc, vc, info = [], [], []
    for _ in range(n):
        e = g + rng.normal(0.0, spec.goal_sigma, 3)
        q = min_jerk(x0, e, T)
        pc.append(q.position(t))
        vc.append(q.velocity(t))
        info.append({"start": x0.tolist(), "duration": T, "classes": [1], "ends": [e.tolist()]})
    pc, vc = np.array(pc), np.array(vc)
    pos = pc + rng.normal(0.0, spec.noise_pos, pc.shape)
    vel = vc + rng.normal(0.0, spec.noise_vel, vc.shape)
    return IntentData(pos, vel, pc, vc, np.ones(pc.shape[:2], dtype=np.int8), np.full(n, t.size, dtype=np.int32),
                      spec, seed, info)


def test_predictor_floor_is_the_bayes_risk_of_the_posterior_mean() -> None:
    """For reaches to a known goal the floor is exact: an independently written posterior-mean
    predictor (least squares with the N(G1, sigma^2) prior) reaches it, within MC error."""
    d = _reaches_to_g1(600, seed=5)
    span = np.ones(6) * 2.0  # normalised = physical units
    floor = oracle_predictor_floor(d, span)
    sp, sv, s2 = d.spec.noise_pos, d.spec.noise_vel, d.spec.goal_sigma**2
    x0, T = np.asarray(d.info[0]["start"]), d.info[0]["duration"]
    n = int(d.length[0])
    t = np.arange(n) / d.spec.rate_hz
    s = t / T
    a = 10 * s**3 - 15 * s**4 + 6 * s**5
    b = (30 * s**2 - 60 * s**3 + 30 * s**4) / T
    g = np.asarray(d.spec.goals[0])
    err = []
    for i in range(len(d)):
        for k in range(n - 1):
            # rows: position and velocity samples 0..k as linear functions of the end point
            A = np.concatenate([a[: k + 1] / sp, b[: k + 1] / sv])
            y = np.concatenate([(d.pos[i, : k + 1] - x0 * (1 - a[: k + 1, None])) / sp,
                                (d.vel[i, : k + 1] + x0 * b[: k + 1, None]) / sv])
            prec = A @ A + 1.0 / s2
            e_post = (A @ y + g / s2) / prec
            pred_p = x0 * (1 - a[k + 1]) + e_post * a[k + 1]
            pred_v = (e_post - x0) * b[k + 1]
            err.append(np.concatenate([pred_p - d.pos_clean[i, k + 1], pred_v - d.vel_clean[i, k + 1]]) ** 2)
    mc = float(np.mean(err))
    assert floor["direct"] == pytest.approx(floor["per_element"])
    assert mc == pytest.approx(floor["per_element"], rel=0.1)
    assert floor["per_element"] > 0


def test_oracle_bounds_hold_against_the_shipped_networks() -> None:
    torch = pytest.importorskip("torch", reason="the 'intent' extra (torch) is not installed")
    from teleop.common.intent.models import load_models
    from teleop.common.intent.pipeline import classifier_logp, predictor_mse
    from teleop.common.intent.train import accuracy

    torch.set_num_threads(1)
    data = generate(DataSpec(n_direct=60, n_change=60), 314159)
    models = load_models()
    lp = oracle_classifier(data)
    m = data.label >= 0
    assert np.allclose(np.exp(lp[m]).sum(axis=1), 1.0)
    # after a change the old class is excluded
    ch = [i for i, inf in enumerate(data.info) if len(inf["classes"]) == 2]
    assert all(np.isneginf(lp[i, data.info[i]["change_step"], data.info[i]["classes"][0]]) for i in ch)
    bound = oracle_accuracy(data)
    lstm = classifier_logp(models, "lstm", data)
    assert accuracy(lstm, data.label) <= bound < 1.0
    # direct reaches: the posterior told x0 only (duration summed out) beats the network, and
    # the oracle that is also told the duration does better still
    direct = direct_reach_accuracy(data, lstm)
    assert direct["samples"] == int(data.length[:60].sum())
    assert direct["network"] <= direct["bayes_x0_known"] <= accuracy(lp[:60], data.label[:60])
    norm = models["predictor"].normaliser
    floor = oracle_predictor_floor(data, norm.hi - norm.lo)
    assert 0 < floor["per_element"] <= predictor_mse(models["predictor"], data)
    assert floor["direct"] < floor["with_change"]


def test_older_sets_without_first_leg_records_give_none() -> None:
    data = generate(DataSpec(n_direct=2, n_change=2), 1)
    for inf in data.info:
        inf.pop("first_leg_duration", None)
    assert oracle_accuracy(data) is None and oracle_predictor_floor(data, np.ones(6)) is None
    direct = generate(replace(DataSpec(), n_direct=3, n_change=0), 2)
    assert oracle_accuracy(direct) is not None
