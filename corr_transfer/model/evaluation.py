"""Transfer error: condition on one robot, decode the others, compare with the truth.

Measured in normalised units on the phase grid, so robots with metres and radians
count alike. This is what training selects its model by.
"""

from __future__ import annotations

import numpy as np
import torch

from corr_transfer.model.batches import DemonstrationTensors
from corr_transfer.model.network import CorrespondenceNetwork


def evenly_spaced(grid_size: int, count: int) -> torch.Tensor:
    """`count` grid indices from the first to the last phase."""
    return torch.as_tensor(np.unique(np.linspace(0, grid_size - 1, max(count, 1)).round().astype(int)))


@torch.inference_mode()
def transfer_error_matrix(network: CorrespondenceNetwork, data: DemonstrationTensors,
                          observations: int) -> np.ndarray:
    """(R, R) mean squared error of target robot (column) given source robot (row).

    The diagonal is reconstruction of the source itself.
    """
    was_training = network.training
    network.eval()
    idx = evenly_spaced(data.grid_size, observations)
    phases = data.phases.unsqueeze(0).expand(data.count, -1)
    mask = torch.ones(data.count, len(idx))
    robots = network.robot_count
    errors = np.zeros((robots, robots))
    for s in range(robots):
        obs = torch.cat([data.phases[idx].expand(data.count, -1).unsqueeze(-1), data.states[s][:, idx]], dim=-1)
        latent = network.encode(s, obs, mask)
        for t in range(robots):
            mean, _ = network.decode(t, latent, phases)
            errors[s, t] = float((mean - data.states[t]).square().mean())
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


def scaled_transfer_error(model, demos: list, scales: dict[str, np.ndarray], observations: int,
                          grid: np.ndarray) -> float:
    """Mean over source -> other-target pairs of the squared error on `grid`, each dimension in units of
    `scales` (state_scales of the training demonstrations), with `observations` evenly spaced observations
    of the source. `model` is a CorrespondenceModel or anything with its `latents` and `decode`."""
    names = model.robots.names
    seen = grid[evenly_spaced(len(grid), observations).numpy()]
    truth = {n: np.stack([d.trajectories[n].at_phases(grid) for d in demos]) for n in names}
    errors = []
    for source in names:
        conditions = [{source: (seen, d.trajectories[source].at_phases(seen))} for d in demos]
        targets = [n for n in names if n != source]
        decoded = model.decode(model.latents(conditions), grid, targets)
        errors += [float((((decoded[t][0] - truth[t]) / scales[t]) ** 2).mean()) for t in targets]
    return float(np.mean(errors))
