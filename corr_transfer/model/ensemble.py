"""Several trained models of the same robots as one predictor: their predictions averaged.

One training is one sample: another seed, or the same seed on other numeric kernels, trains
another model, and what one misses another may not. Averaging the generated means of a few
such models cancels part of that training noise (experiment C here, seeds 0-2: the base's
direction error 3.27 / 2.96 / 3.91 deg alone, 1.83 deg averaged, on the demo's old test tasks). The standard
deviation combines each model's own spread with the spread between their means.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from corr_transfer.data.trajectory import GeneratedTrajectory
from corr_transfer.model.checkpoint import ModelFileError, load_model
from corr_transfer.model.correspondence import CorrespondenceModel, Observations, generate_trajectories
from corr_transfer.model.device import resolve_device
from corr_transfer.robots import RobotSet


class ModelEnsemble:
    """The average of models trained on the same robot set (the first model's durations)."""

    def __init__(self, members: Sequence[CorrespondenceModel]) -> None:
        if not members:
            raise ValueError("an ensemble needs at least one model")
        robots = members[0].robots
        stranger = first_stranger(members)
        if stranger is not None:
            raise ValueError(f"model {stranger} was trained on another robot set than model 0: they cannot be averaged")
        self.members = list(members)
        self.robots = robots
        self.durations = dict(members[0].durations)
        self.method = f"average of {len(members)} models ({', '.join(sorted({m.method for m in members}))})"
        self.info: dict = {}  # no one training to summarise

    def phase_of(self, source: str, elapsed_seconds: np.ndarray) -> np.ndarray:
        """Phase of observations `elapsed_seconds` after the first, by the source's demonstrated duration."""
        return np.asarray(elapsed_seconds, dtype=np.float64) / self.durations[source]

    def predict(
        self,
        observations: Mapping[str, Observations],
        phases: np.ndarray,
        weights: Mapping[str, float] | None = None,
        robots: Sequence[str] | None = None,
        knots: int = 0,
    ) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Every (named) robot's mean and std (T, D): the members' means averaged; the variance is the
        members' mean variance plus the variance of their means. Several observed robots blend in each
        member by `weights`, and `knots` decode, as CorrespondenceModel.predict."""
        outputs = [m.predict(observations, phases, weights=weights, robots=robots, knots=knots) for m in self.members]
        result = {}
        for name in outputs[0]:
            means = np.stack([o[name][0] for o in outputs])
            stds = np.stack([o[name][1] for o in outputs])
            result[name] = (means.mean(axis=0), np.sqrt((stds**2).mean(axis=0) + means.var(axis=0)))
        return result

    def transfer(
        self, source: str, phases: np.ndarray, states: np.ndarray, points: int = 100
    ) -> dict[str, GeneratedTrajectory]:
        """Trajectories of every robot but `source`, from observations of `source` alone."""
        return generate_trajectories(self, source, phases, states, points)


def load_models(
    paths: Sequence[str | Path], expected_robots: RobotSet | None = None, device: str = "cpu"
) -> CorrespondenceModel | ModelEnsemble:
    """One model file, or the average of several trained on the same robot set (ModelFileError naming
    the file that does not fit), for inference on `device` (one of model.device.DEVICES)."""
    if not paths:
        raise ModelFileError("no model file given")
    where = resolve_device(device)  # before any file is read: a bad device is the first error
    models = [load_model(Path(path), expected_robots=expected_robots).to(where) for path in paths]
    stranger = first_stranger(models)
    if stranger is not None:
        raise ModelFileError(
            f"{paths[stranger]} was trained on another robot set than {paths[0]}: models of "
            "different robots cannot be averaged"
        )
    return models[0] if len(models) == 1 else ModelEnsemble(models)


def first_stranger(models: Sequence[CorrespondenceModel]) -> int | None:
    """The index of the first model trained on another robot set than the first one (None if they agree)."""
    first = models[0].robots.to_dict()
    return next((i for i, model in enumerate(models) if model.robots.to_dict() != first), None)
