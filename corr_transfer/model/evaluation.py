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
