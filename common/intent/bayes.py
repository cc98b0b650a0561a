"""Bayesian goal inference of the thesis's ref. [123] (Dragan and Srinivasa), the baseline.

P(G | xi_{S->Q}) ∝ P(G) exp(-C(xi_{S->Q}) - V_G(Q)) / exp(-V_G(S)),

with C the sum of squared velocities along the path and V_G its optimum to G, which
for a straight reach over a unit horizon is beta ||G - x||^2. C(xi_{S->Q}) is the same
for every goal and cancels in the normalisation. [123] has no "other point" class; we
give G0 the hypothesis "the goal is where the user is now" (V_{G0}(Q) = 0,
V_{G0}(S) = beta ||Q - S||^2), so G0 wins when the motion heads for no predefined goal.
beta [1/m^2] is fitted on a training set (:func:`fit_beta`).
"""

from __future__ import annotations

import numpy as np

__all__ = ["bayes_log_posterior", "fit_beta"]


def bayes_log_posterior(pos: np.ndarray, goals: np.ndarray, beta: float, prior: np.ndarray | None = None) -> np.ndarray:
    """Log goal probabilities (G0, G1..Gn) for each sample of trajectories.

    Args:
        pos: positions, shape (N, T, 3) (S = the first sample of each).
        goals: shape (n, 3).
        beta: cost scale [1/m^2].
    Returns:
        shape (N, T, n + 1).
    """
    pos = np.asarray(pos, dtype=float)
    S = pos[:, :1, :]
    dS = np.sum((goals[None, None] - S[:, :, None]) ** 2, axis=-1)  # (N, 1, n)
    dQ = np.sum((goals[None, None] - pos[:, :, None]) ** 2, axis=-1)  # (N, T, n)
    score_g = beta * (dS - dQ)
    score_0 = beta * np.sum((pos - S) ** 2, axis=-1)[..., None]
    score = np.concatenate([score_0, score_g], axis=-1)
    if prior is not None:
        score = score + np.log(prior)
    score -= score.max(axis=-1, keepdims=True)
    return score - np.log(np.exp(score).sum(axis=-1, keepdims=True))


def fit_beta(pos: np.ndarray, labels: np.ndarray, goals: np.ndarray, grid: np.ndarray | None = None) -> float:
    """The beta of the grid with the smallest cross entropy (6.4) on labelled data."""
    grid = np.geomspace(0.1, 1000.0, 41) if grid is None else grid
    m = labels >= 0
    best, best_beta = np.inf, float(grid[0])
    for b in grid:
        lp = bayes_log_posterior(pos, goals, float(b))
        ce = -np.mean(np.take_along_axis(lp, np.where(m, labels, 0)[..., None].astype(int), -1)[..., 0][m])
        if ce < best:
            best, best_beta = ce, float(b)
    return best_beta
