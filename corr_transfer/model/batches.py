"""Training tensors and batch sampling.

Every robot of every demonstration is resampled onto one phase grid, so a batch is
gathered by indexing: for each sample a demonstration, a variable number of
observation phases (masked up to `max_observations`), and several target phases,
shared by all robots as in the paper (one task instance, one set of times).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from corr_transfer.data.demonstration import Demonstration
from corr_transfer.model.normalization import Normalizer


@dataclass
class Batch:
    obs: list[torch.Tensor]  # per robot (B, O, 1 + D_r): rows of (phase, normalised state)
    masks: list[torch.Tensor]  # per robot (B, O)
    target_phases: torch.Tensor  # (B, K)
    targets: list[torch.Tensor]  # per robot (B, K, D_r)

    @property
    def size(self) -> int:
        return int(self.target_phases.shape[0])


class DemonstrationTensors:
    """Normalised demonstrations on a common phase grid, ready to batch."""

    def __init__(self, demos: list[Demonstration], robots: list[str], normalizers: list[Normalizer],
                 grid_size: int):
        if not demos:
            raise ValueError("no demonstrations to train on")
        self.robots = robots
        self.phases = torch.linspace(0.0, 1.0, grid_size)
        grid = self.phases.double().numpy()
        per_robot = zip(*(demo.resampled(robots, grid) for demo in demos))
        # states[r]: (N, G, D_r) float32
        self.states = [torch.tensor(norm.normalize(np.stack(arrays)), dtype=torch.float32)
                       for arrays, norm in zip(per_robot, normalizers)]

    @property
    def count(self) -> int:
        return int(self.states[0].shape[0])

    @property
    def grid_size(self) -> int:
        return int(self.phases.shape[0])

    def sample(self, batch_size: int, max_observations: int, targets: int,
               generator: torch.Generator) -> Batch:
        demo = torch.randint(self.count, (batch_size,), generator=generator)
        n_obs = torch.randint(1, max_observations + 1, (batch_size,), generator=generator)
        obs_idx = torch.randint(self.grid_size, (batch_size, max_observations), generator=generator)
        tgt_idx = torch.randint(self.grid_size, (batch_size, targets), generator=generator)
        mask = (torch.arange(max_observations).unsqueeze(0) < n_obs.unsqueeze(1)).float()
        obs_t = self.phases[obs_idx].unsqueeze(-1)
        rows = demo.unsqueeze(1)
        obs = [torch.cat([obs_t, s[rows, obs_idx]], dim=-1) for s in self.states]
        return Batch(obs=obs, masks=[mask] * len(self.states), target_phases=self.phases[tgt_idx],
                     targets=[s[rows, tgt_idx] for s in self.states])
