"""A fixed-output estimator with the :class:`~.models.IntentEstimator` interface (no torch):
for tests of the assistance and for benchmarking the loop without networks."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["FixedEstimate", "StubEstimate"]


@dataclass
class StubEstimate:
    probabilities: np.ndarray
    predicted_position: np.ndarray
    predicted_velocity: np.ndarray


class FixedEstimate:
    """Always the same goal probabilities; predicts no motion."""

    def __init__(self, probabilities: np.ndarray) -> None:
        self.p = np.asarray(probabilities, dtype=float)
        self.resets = 0

    def reset(self) -> None:
        self.resets += 1

    def step(self, pos: np.ndarray, vel: np.ndarray) -> StubEstimate:
        return StubEstimate(self.p.copy(), np.asarray(pos, dtype=float).copy(), np.asarray(vel, dtype=float).copy())
