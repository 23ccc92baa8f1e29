"""Several trained models of the same robots as one predictor: their predictions averaged.

One training is one sample: another seed, or the same seed on other numeric kernels, trains
another model, and what one misses another may not. Averaging the generated means of a few
such models cancels part of that training noise (experiment C here, seeds 0-2: the base's
direction error 3.27 / 2.96 / 3.91 deg alone, 1.83 deg averaged; README). The standard
deviation combines each model's own spread with the spread between their means.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from corr_transfer.data.trajectory import GeneratedTrajectory
from corr_transfer.model.correspondence import CorrespondenceModel, Observations, generate_trajectories


class ModelEnsemble:
    """The average of models trained on the same robot set (the first model's durations)."""

    def __init__(self, members: Sequence[CorrespondenceModel]) -> None:
        if not members:
            raise ValueError("an ensemble needs at least one model")
        robots = members[0].robots
        for i, model in enumerate(members[1:], 1):
            if model.robots.to_dict() != robots.to_dict():
                raise ValueError(f"model {i} was trained on another robot set than model 0: they cannot be averaged")
        self.members = list(members)
        self.robots = robots
        self.durations = dict(members[0].durations)

    def predict(self, observations: Mapping[str, Observations], phases: np.ndarray,
                robots: Sequence[str] | None = None) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Every (named) robot's mean and std (T, D): the members' means averaged; the variance is the
        members' mean variance plus the variance of their means."""
        outputs = [m.predict(observations, phases, robots=robots) for m in self.members]
        result = {}
        for name in outputs[0]:
            means = np.stack([o[name][0] for o in outputs])
            stds = np.stack([o[name][1] for o in outputs])
            result[name] = (means.mean(axis=0), np.sqrt((stds ** 2).mean(axis=0) + means.var(axis=0)))
        return result

    def transfer(self, source: str, phases: np.ndarray, states: np.ndarray,
                 points: int = 100) -> dict[str, GeneratedTrajectory]:
        """Trajectories of every robot but `source`, from observations of `source` alone."""
        return generate_trajectories(self, source, phases, states, points)
