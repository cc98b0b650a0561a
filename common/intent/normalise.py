"""Min-max normalisation to [-1, 1] per feature (the networks' 'normalised' units)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Normaliser"]


@dataclass(frozen=True)
class Normaliser:
    """x_n = 2 (x - lo) / (hi - lo) - 1 per feature; shape (F,) each."""

    lo: np.ndarray
    hi: np.ndarray

    @classmethod
    def fit(cls, x: np.ndarray) -> "Normaliser":
        """From samples of shape (..., F)."""
        x = np.asarray(x, dtype=float).reshape(-1, np.shape(x)[-1])
        lo, hi = x.min(axis=0), x.max(axis=0)
        hi = np.where(hi - lo < 1e-12, lo + 1.0, hi)
        return cls(lo, hi)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return 2.0 * (np.asarray(x, dtype=float) - self.lo) / (self.hi - self.lo) - 1.0

    def inverse(self, xn: np.ndarray) -> np.ndarray:
        return (np.asarray(xn, dtype=float) + 1.0) / 2.0 * (self.hi - self.lo) + self.lo

    def to_dict(self) -> dict:
        return {"kind": "minmax[-1,1]", "lo": self.lo.tolist(), "hi": self.hi.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> "Normaliser":
        return cls(np.asarray(d["lo"], dtype=float), np.asarray(d["hi"], dtype=float))
