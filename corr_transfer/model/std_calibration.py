"""A model's predicted std scaled so that held-out demonstrations fall within it as often as it says."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from corr_transfer.data.demonstration import Demonstration
from corr_transfer.model.correspondence import CorrespondenceModel
from corr_transfer.model.evaluation import held_out_scores, state_scales

# A calibration factor outside this range means the std is broken rather than mis-scaled: it is clipped.
STD_SCALE_RANGE = (0.1, 10.0)


def std_calibration(
    model: CorrespondenceModel,
    held_out: list[Demonstration],
    train_demos: list[Demonstration],
    observations: int,
    grid_size: int,
) -> dict[str, float]:
    """Per robot, the factor that puts 95 % of `held_out`'s transferred points within 2 predicted std
    (evaluation.held_out_scores), clipped into STD_SCALE_RANGE."""
    grid = np.linspace(0.0, 1.0, grid_size)
    scores = held_out_scores(model, held_out, state_scales(train_demos, model.robots.names, grid), observations, grid)
    return {name: float(np.clip(value, *STD_SCALE_RANGE)) for name, value in scores.std_scale.items()}


def calibrated(model: CorrespondenceModel, std_scale: dict[str, float]) -> CorrespondenceModel:
    """`model` with each named robot's std multiplied by its factor (others as they were), in place."""
    model.normalizers = [
        replace(norm, std_scale=float(std_scale.get(name, norm.std_scale)))
        for name, norm in zip(model.robots.names, model.normalizers)
    ]
    return model
