"""Bounds from an oracle that knows more than any network: how good can a causal
classifier or predictor be on a generated set (Sec. 6.2.1)?

The oracle is told, for each trajectory, every generation parameter except the end
points it is heading for: the start x0, the durations (the whole reach T, and for a goal
change the first reach's planned duration T1 and the decision instant tc), and, after a
change, the first end point and class. It sees the same noisy samples as the networks,
up to the current one. Given that, a minimum-jerk reach (6.1) is linear in its end
point e: per axis

    p_j = x0 (1 - phi(s_j)) + e phi(s_j) + n_p,   v_j = (e - x0) phi'(s_j) / T + n_v,

(after a change the same with the state at tc in place of the rest start), so the
likelihood of e is Gaussian, N(e_hat, 1/P), with the precision P = sum phi^2 / sigma_p^2
+ sum (phi' / T)^2 / sigma_v^2 of the samples so far. Its exact posteriors follow:

- **classification** (:func:`oracle_classifier`): p(G_i | samples) with the generator's
  priors (a goal's end N(G_i, sigma^2 I); G0 uniform on the cube outside the 3 sigma
  balls; after a change, the other classes equally likely). Knowing more can only help
  a Bayes decision, so its accuracy is an upper bound on the accuracy of any classifier
  that sees the samples alone (up to the Monte-Carlo error of the G0 integral).
- **prediction** (:func:`oracle_predictor_floor`): the posterior variance of the
  noise-free state one sample (200 ms) ahead, also told the current class; at the sample
  before a change the new end point has had no sample yet, so its variance is the
  spread of the new goal's prior. The mean over samples is a lower bound on the
  validation MSE (6.2) of any predictor of the noise-free target from the samples.

- **an achievable reference** (:func:`direct_reach_accuracy`): on the direct reaches,
  the Bayes posterior told only x0 (which the first sample measures to 1 mm), with the
  duration summed over its prior: what a classifier of the samples can nearly reach there.

The oracles need ``first_leg_duration`` in the trajectory records (sets written since it was
added); they return None for older sets.
"""

from __future__ import annotations

import numpy as np
from scipy.special import log_ndtr, logsumexp, ndtr
from scipy.stats import ncx2

from .data import IntentData
from .minjerk import min_jerk

__all__ = ["oracle_classifier", "oracle_accuracy", "oracle_predictor_floor", "direct_reach_posterior", "direct_reach_accuracy"]


def _phi(s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rest-to-rest minimum-jerk blend and its derivative in s (clipped to [0, 1])."""
    s = np.clip(s, 0.0, 1.0)
    return 10 * s**3 - 15 * s**4 + 6 * s**5, (30 * s**2 - 60 * s**3 + 30 * s**4) * (s < 1.0)


def _legs(data: IntentData, i: int) -> list[dict] | None:
    """Per leg of trajectory i: its sample range, class, and the affine maps
    pos = hp + e * a, vel = hv + e * b (per sample, per axis) from its end point e."""
    inf = data.info[i]
    if len(inf["classes"]) == 2 and "first_leg_duration" not in inf:
        return None
    n = int(data.length[i])
    t = np.arange(n) / data.spec.rate_hz
    x0 = np.asarray(inf["start"], dtype=float)
    T = float(inf["duration"])
    if len(inf["classes"]) == 1:
        a, b = _phi(t / T)
        b = b / T
        return [{"k": (0, n), "cls": inf["classes"][0], "prev": None,
                 "hp": x0[None, :] * (1 - a[:, None]), "hv": -x0[None, :] * b[:, None], "a": a, "b": b}]
    T1, tc, ks = float(inf["first_leg_duration"]), float(inf["change_time"]), int(inf["change_step"])
    a1, b1 = _phi(t[:ks] / T1)
    b1 = b1 / T1
    e1 = np.asarray(inf["ends"][0], dtype=float)
    q1 = min_jerk(x0, e1, T1)
    tcv = np.array([tc])
    h = min_jerk(q1.position(tcv)[0], np.zeros(3), T - tc, q1.velocity(tcv)[0], q1.acceleration(tcv)[0])
    tau = t[ks:] - tc
    a2, b2 = _phi(tau / (T - tc))
    b2 = b2 / (T - tc)
    return [
        {"k": (0, ks), "cls": inf["classes"][0], "prev": None,
         "hp": x0[None, :] * (1 - a1[:, None]), "hv": -x0[None, :] * b1[:, None], "a": a1, "b": b1},
        {"k": (ks, n), "cls": inf["classes"][1], "prev": inf["classes"][0],
         "hp": h.position(tau), "hv": h.velocity(tau), "a": a2, "b": b2},
    ]


def _likelihood(data: IntentData, i: int, leg: dict) -> tuple[np.ndarray, np.ndarray]:
    """Running e_hat (m, 3) and precision P (m,) of a leg's end point after each of its samples."""
    k0, k1 = leg["k"]
    sp, sv = data.spec.noise_pos, data.spec.noise_vel
    rp = data.pos[i, k0:k1] - leg["hp"]
    rv = data.vel[i, k0:k1] - leg["hv"]
    a, b = leg["a"][:, None], leg["b"][:, None]
    P = np.cumsum(leg["a"] ** 2 / sp**2 + leg["b"] ** 2 / sv**2)
    num = np.cumsum(a * rp / sp**2 + b * rv / sv**2, axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        e_hat = np.where(P[:, None] > 0, num / P[:, None], 0.5)
    return e_hat, P


def _g0_log_evidence(data: IntentData, e_hat: np.ndarray, var: np.ndarray) -> np.ndarray:
    """log of int N(e_hat; e, var I) p_G0(e) de: the cube minus the 3-sigma balls, uniform."""
    lo, hi = data.spec.workspace
    goals, r = data.goals, 3 * data.spec.goal_sigma
    s = np.sqrt(var)[:, None]
    box = np.prod(ndtr((hi - e_hat) / s) - ndtr((lo - e_hat) / s), axis=1)
    balls = sum(ncx2.cdf(r**2 / var, 3, np.sum((e_hat - g) ** 2, axis=1) / var) for g in goals)
    volume = (hi - lo) ** 3 - len(goals) * 4 / 3 * np.pi * r**3
    return np.log(np.maximum(box - balls, 1e-300)) - np.log(volume)


def oracle_classifier(data: IntentData) -> np.ndarray | None:
    """The oracle's log posterior of the goal classes, shape (N, T, classes) (-inf padding)."""
    nc = data.spec.n_classes
    out = np.full(data.label.shape + (nc,), -np.inf)
    sig2 = data.spec.goal_sigma**2
    for i in range(len(data)):
        legs = _legs(data, i)
        if legs is None:
            return None
        for leg in legs:
            k0, k1 = leg["k"]
            if k1 <= k0:
                continue
            e_hat, P = _likelihood(data, i, leg)
            lp = np.zeros((k1 - k0, nc))
            seen = P > 0
            var = 1.0 / np.where(seen, P, 1.0)
            for c in range(1, nc):
                v = var + sig2
                lp[:, c] = -0.5 * np.sum((e_hat - data.goals[c - 1]) ** 2, axis=1) / v - 1.5 * np.log(2 * np.pi * v)
            lp[:, 0] = _g0_log_evidence(data, e_hat, var)
            lp[~seen] = 0.0  # no information yet: the prior alone
            if leg["prev"] is not None:
                lp[:, leg["prev"]] = -np.inf  # the new goal differs from the old one
            out[i, k0:k1] = lp - logsumexp(lp, axis=1, keepdims=True)
    return out


def oracle_accuracy(data: IntentData) -> float | None:
    """Expected accuracy of the oracle's Bayes decision (ties share the credit)."""
    lp = oracle_classifier(data)
    if lp is None:
        return None
    m = data.label >= 0
    lp, y = lp[m], data.label[m].astype(int)
    best = lp.max(axis=1, keepdims=True)
    top = np.isclose(lp, best, rtol=0, atol=1e-12)
    return float(np.mean(top[np.arange(y.size), y] / top.sum(axis=1)))


def _prior_moments(data: IntentData, c: int, rng: np.random.Generator, n: int = 20000) -> tuple[np.ndarray, np.ndarray]:
    """Mean and per-axis variance of a class's end point (Monte Carlo for G0)."""
    if c > 0:
        return data.goals[c - 1], np.full(3, data.spec.goal_sigma**2)
    lo, hi = data.spec.workspace
    p = rng.uniform(lo, hi, (n, 3))
    p = p[np.min(np.linalg.norm(p[:, None] - data.goals[None], axis=2), axis=1) > 3 * data.spec.goal_sigma]
    return p.mean(axis=0), p.var(axis=0)


def _new_goal_var(data: IntentData, prev: int, rng: np.random.Generator) -> np.ndarray:
    """Per-axis variance of the new end point given the old class (equal mixture of the others)."""
    moments = [_prior_moments(data, c, rng) for c in range(data.spec.n_classes) if c != prev]
    means = np.array([m for m, _ in moments])
    return np.mean([v for _, v in moments], axis=0) + means.var(axis=0)


def _g0_posterior_var(data: IntentData, e_hat: np.ndarray, P: float, rng: np.random.Generator, draws: int) -> np.ndarray:
    """Per-axis posterior variance of a G0 end point: the allowed region times N(e_hat, 1/P),
    importance-sampled from the likelihood when it is narrow and from the prior otherwise."""
    lo, hi = data.spec.workspace
    sd = 1.0 / np.sqrt(P) if P > 0 else np.inf
    if sd < 0.05 * (hi - lo):
        e = e_hat + rng.normal(0.0, sd, (draws, 3))
        w = np.all((e >= lo) & (e <= hi), axis=1).astype(float)
    else:
        e = rng.uniform(lo, hi, (4 * draws, 3))
        w = np.exp(-0.5 * np.sum((e - e_hat) ** 2, axis=1) / sd**2) if np.isfinite(sd) else np.ones(len(e))
    w *= np.min(np.linalg.norm(e[:, None] - data.goals[None], axis=2), axis=1) > 3 * data.spec.goal_sigma
    if w.sum() <= 0:
        return np.full(3, min(sd**2, 1.0))
    w = w / w.sum()
    mean = w @ e
    return w @ (e - mean) ** 2


def oracle_predictor_floor(data: IntentData, span: np.ndarray, seed: int = 0, draws: int = 400) -> dict | None:
    """Lower bound of the predictor's validation MSE (6.2) in normalised units.

    ``span``: hi - lo of the predictor's min-max normaliser (6 features). Returns the mean
    over samples and outputs, split into reaches without and with a goal change, and the
    share of the bound from the one sample per change whose target lies past tc.
    """
    rng = np.random.default_rng(seed)
    scale2 = (np.asarray(span, dtype=float) / 2.0) ** 2
    sig2 = data.spec.goal_sigma**2
    lo, hi = data.spec.workspace
    rows: list[np.ndarray] = []
    change_rows: list[bool] = []
    at_change = 0.0
    for i in range(len(data)):
        legs = _legs(data, i)
        if legs is None:
            return None
        n = int(data.length[i])
        if n < 2:
            continue
        err = np.zeros((n - 1, 6))  # target = sample k + 1
        for leg in legs:
            k0, k1 = leg["k"]
            if k1 <= k0:
                continue
            e_hat, P = _likelihood(data, i, leg)
            if leg["cls"] > 0:  # Gaussian prior x Gaussian likelihood
                var = np.repeat((1.0 / (P + 1.0 / sig2))[:, None], 3, axis=1)
            else:  # uniform prior on the allowed region: importance-sampled posterior variance
                var = np.array([_g0_posterior_var(data, e_hat[j], P[j], rng, draws) for j in range(k1 - k0)])
            # the target of sample k (k0 <= k < k1 - 1) is sample k + 1 of the same leg
            kk = np.arange(k0, min(k1, n) - 1)
            j = kk - k0
            err[kk, :3] = var[j] * leg["a"][j + 1, None] ** 2
            err[kk, 3:] = var[j] * leg["b"][j + 1, None] ** 2
            if leg["prev"] is not None and k0 >= 1:  # the sample before the change: a new, unseen end point
                v2 = _new_goal_var(data, leg["prev"], rng)
                err[k0 - 1, :3] = v2 * leg["a"][0] ** 2
                err[k0 - 1, 3:] = v2 * leg["b"][0] ** 2
                at_change += float(np.sum(err[k0 - 1] / scale2))
        rows.append(err / scale2)
        change_rows.append(len(legs) == 2)
    if not rows:
        return None
    e_all = np.concatenate(rows)
    flags = np.concatenate([np.full(r.shape[0], c) for r, c in zip(rows, change_rows)])
    total = float(e_all.sum())
    return {
        "per_element": float(e_all.mean()),
        "direct": float(e_all[~flags].mean()) if (~flags).any() else None,
        "with_change": float(e_all[flags].mean()) if flags.any() else None,
        "position": float(e_all[:, :3].mean()),
        "velocity": float(e_all[:, 3:].mean()),
        "share_at_change_step": at_change / total if total > 0 else 0.0,
    }


def direct_reach_posterior(data: IntentData) -> dict[int, np.ndarray] | None:
    """Achievable reference for the direct reaches: the Bayes posterior told only the start x0.

    The duration T is unknown and summed over the generator's grid (uniform in
    ``duration``, on the 5 Hz grid, and at least the time elapsed); the end point is
    integrated out as in :func:`oracle_classifier`. x0 is the one parameter it is told: the
    first sample measures it to the position noise, so this is what a classifier of the
    samples alone can nearly reach on reaches without a change. Returns {trajectory index:
    log posterior (n, classes)} for the direct reaches.
    """
    spec = data.spec
    sp, sv, sig2, nc = spec.noise_pos, spec.noise_vel, spec.goal_sigma**2, spec.n_classes
    dt = 1.0 / spec.rate_hz
    grid = np.arange(max(round(spec.duration[0] / dt), 1), round(spec.duration[1] / dt) + 1) * dt
    w = np.ones(grid.size)
    if grid.size > 1:
        w[0] = w[-1] = 0.5  # the ends of the uniform range round to them half as often
    out: dict[int, np.ndarray] = {}
    for i, inf in enumerate(data.info):
        if len(inf["classes"]) != 1:
            continue
        n = int(data.length[i])
        t = np.arange(n) * dt
        x0 = np.asarray(inf["start"], dtype=float)
        a, b = _phi(t[None, :] / grid[:, None])
        b = b / grid[:, None]
        rp, rv = data.pos[i, :n] - x0, data.vel[i, :n]  # = (e - x0) a + noise, (e - x0) b + noise
        P = np.cumsum(a**2 / sp**2 + b**2 / sv**2, axis=1)
        num = np.cumsum(a[..., None] * rp[None] / sp**2 + b[..., None] * rv[None] / sv**2, axis=1)
        S = np.cumsum(np.sum(rp**2, axis=1) / sp**2 + np.sum(rv**2, axis=1) / sv**2)
        Ps = np.where(P > 0, P, 1.0)
        d_hat = num / Ps[..., None]
        sse = S[None] - np.sum(num * d_hat, axis=2)
        e_hat, var = d_hat + x0, 1.0 / Ps
        lev = np.zeros(P.shape + (nc,))
        for c in range(1, nc):
            v = var + sig2
            lev[..., c] = -0.5 * np.sum((e_hat - data.goals[c - 1]) ** 2, axis=2) / v - 1.5 * np.log(2 * np.pi * v)
        lev[..., 0] = _g0_log_evidence(data, e_hat.reshape(-1, 3), var.reshape(-1)).reshape(P.shape)
        lev += (-0.5 * sse + 1.5 * np.log(2 * np.pi * var))[..., None]
        lev[P <= 0] = 0.0
        lw = np.where(grid[:, None] >= t[None, :] - 1e-9, np.log(w)[:, None], -np.inf)
        post = logsumexp(lev + lw[..., None], axis=0)
        out[i] = post - logsumexp(post, axis=1, keepdims=True)
    return out


def direct_reach_accuracy(data: IntentData, logp: np.ndarray | None = None) -> dict | None:
    """Accuracy of :func:`direct_reach_posterior` on the direct reaches, and of ``logp``
    (a network's log probabilities, (N, T, classes)) on the same samples."""
    post = direct_reach_posterior(data)
    if not post:
        return None
    idx = sorted(post)
    ok = np.concatenate([np.argmax(post[i], axis=1) == data.label[i, : int(data.length[i])] for i in idx])
    res = {"bayes_x0_known": float(ok.mean()), "samples": int(ok.size)}
    if logp is not None:
        okn = np.concatenate([np.argmax(logp[i, : int(data.length[i])], axis=1) == data.label[i, : int(data.length[i])]
                              for i in idx])
        res["network"] = float(okn.mean())
    return res
