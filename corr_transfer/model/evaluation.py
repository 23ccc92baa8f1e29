"""Transfer error: condition on one robot, decode the others, compare with the truth.

Measured in normalised units on the phase grid, so robots with metres and radians
count alike. This is what training selects its model by.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch

from corr_transfer.model.batches import DemonstrationTensors
from corr_transfer.model.device import device_of
from corr_transfer.model.network import CorrespondenceNetwork

if TYPE_CHECKING:
    from corr_transfer.model.correspondence import CorrespondenceModel


def evenly_spaced(grid_size: int, count: int) -> torch.Tensor:
    """`count` grid indices from the first to the last phase."""
    return torch.as_tensor(np.unique(np.linspace(0, grid_size - 1, max(count, 1)).round().astype(int)))


@torch.inference_mode()
def transfer_error_matrix(network: CorrespondenceNetwork, data: DemonstrationTensors, observations: int) -> np.ndarray:
    """(R, R) mean squared error of target robot (column) given source robot (row).

    The diagonal is reconstruction of the source itself.
    """
    was_training = network.training
    network.eval()
    device = device_of(network)
    idx = evenly_spaced(data.grid_size, observations)
    phases = data.phases.unsqueeze(0).expand(data.count, -1).to(device)
    mask = torch.ones(data.count, len(idx), device=device)
    robots = network.robot_count
    errors = np.zeros((robots, robots))
    for s in range(robots):
        obs = torch.cat([data.phases[idx].expand(data.count, -1).unsqueeze(-1), data.states[s][:, idx]], dim=-1)
        latent = network.encode(s, obs.to(device), mask)
        for t in range(robots):
            mean, _ = network.decode(t, latent, phases)
            errors[s, t] = float((mean.cpu() - data.states[t]).square().mean())
    network.train(was_training)
    return errors


def mean_transfer_error(errors: np.ndarray) -> float:
    """Mean over all source -> other-target pairs (the diagonal left out)."""
    off = ~np.eye(len(errors), dtype=bool)
    return float(errors[off].mean())


def state_scales(demos: list, names: list[str], grid: np.ndarray, floor: float = 1e-3) -> dict[str, np.ndarray]:
    """Per robot, each dimension's std over the demonstrations' states on `grid` (at least `floor`):
    a fixed unit to compare models whatever normalisation each trained with."""
    scales = {}
    for name in names:
        states = np.stack([d.trajectories[name].at_phases(grid) for d in demos])
        scales[name] = np.maximum(states.reshape(-1, states.shape[-1]).std(axis=0), floor)
    return scales


# The share of a Gaussian's mass within two standard deviations: what a calibrated 2-std band holds.
TWO_SIGMA_SHARE = 0.9545


@dataclass(frozen=True)
class HeldOutScores:
    """A model's transfer on held-out demonstrations: the squared error and how its std fits the errors."""

    error: float  # mean over source -> other-target pairs of the squared error in units of `scales`
    # Per target robot: the factor its predicted std must be multiplied by for TWO_SIGMA_SHARE of the
    # held-out points (phases, dimensions, sources) to lie within 2 std (1: calibrated; above: overconfident).
    std_scale: dict[str, float]


def held_out_scores(
    model: CorrespondenceModel, demos: list, scales: dict[str, np.ndarray], observations: int, grid: np.ndarray
) -> HeldOutScores:
    """Transfer from each robot in turn, with `observations` evenly spaced observations of it, to every other
    robot on `grid`, for each of `demos`. Errors are in units of `scales` (state_scales of the training
    demonstrations). `model` is a CorrespondenceModel or anything with its `predict_many`."""
    names = model.robots.names
    seen = grid[evenly_spaced(len(grid), observations).numpy()]
    truth = {n: np.stack([d.trajectories[n].at_phases(grid) for d in demos]) for n in names}
    errors: list[float] = []
    z: dict[str, list] = {n: [] for n in names}
    for source in names:
        conditions = [{source: (seen, d.trajectories[source].at_phases(seen))} for d in demos]
        targets = [n for n in names if n != source]
        decoded = model.predict_many(conditions, grid, robots=targets)
        for t in targets:
            mean, std = (np.stack([d[t][k] for d in decoded]) for k in (0, 1))
            errors.append(float((((mean - truth[t]) / scales[t]) ** 2).mean()))
            kept = std > 0  # a dimension held constant can come with a zero std: it says nothing of the rest
            z[t].append(np.abs(mean - truth[t])[kept] / std[kept])
    std_scale = {}
    for name, parts in z.items():
        values = np.concatenate(parts) if parts else np.empty(0)
        if values.size:
            std_scale[name] = float(np.quantile(values, TWO_SIGMA_SHARE) / 2.0)
    return HeldOutScores(float(np.mean(errors)), std_scale)


def scaled_transfer_error(
    model: CorrespondenceModel, demos: list, scales: dict[str, np.ndarray], observations: int, grid: np.ndarray
) -> float:
    """held_out_scores' squared error alone."""
    return held_out_scores(model, demos, scales, observations, grid).error
