"""Per-robot, per-dimension normalisation learned from the training data.

Joint angles in radians and base positions in metres differ in scale; the network
sees zero-mean, unit-variance states so that no robot dominates the loss.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_FLOOR = 1e-6  # a dimension that never varies keeps unit scale instead of exploding


@dataclass
class Normalizer:
    mean: np.ndarray  # (D,)
    std: np.ndarray  # (D,)

    @classmethod
    def fit(cls, samples: np.ndarray) -> Normalizer:
        """Fit on states of shape (..., D)."""
        flat = np.asarray(samples, dtype=np.float64).reshape(-1, samples.shape[-1])
        std = flat.std(axis=0)
        return cls(flat.mean(axis=0), np.where(std < _FLOOR, 1.0, std))

    def normalize(self, states: np.ndarray) -> np.ndarray:
        return (np.asarray(states) - self.mean) / self.std

    def denormalize(self, states: np.ndarray) -> np.ndarray:
        return np.asarray(states) * self.std + self.mean

    def denormalize_std(self, std: np.ndarray) -> np.ndarray:
        return np.asarray(std) * self.std
