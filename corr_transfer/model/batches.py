"""Training tensors and batch sampling.

Every robot of every demonstration is resampled onto one phase grid, so a batch is
gathered by indexing: for each sample a demonstration, a variable number of
observation phases (masked up to `max_observations`), and several target phases,
shared by all robots as in the paper (one task instance, one set of times).

Augmentation (mixup): a sample may be a random convex mixture of several paired
demonstrations, with the same weights for every robot, so that the encoders and
decoders see tasks between the demonstrated ones and the latent learns to
interpolate between tasks instead of memorising the few it was shown.

A mixture of two far-apart demonstrations is no demonstration of any task: the
joint paths of cup places 90 degrees apart, averaged, do not reach the cup between
them, while the average of their source observations can look like a real task's.
Such samples teach the network two answers to one question. With `neighbours` k > 0
a demonstration is only mixed with its k nearest (by the distance between their
normalised trajectories, every robot counted), where mixtures stay close to what a
demonstration of the task between them would do (local mixup).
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
    # Which demonstration each sample is (mixtures: the first part) and how many observations it has:
    # what a residual training needs to condition the head the sample was held out of (model/residual.py).
    demos: torch.Tensor | None = None  # (B,)
    counts: torch.Tensor | None = None  # (B,)
    # Per robot (B, K, D_r), or None: the factor of the decoders' std (the head's std, for a residual network).
    std_factors: list[torch.Tensor] | None = None

    @property
    def size(self) -> int:
        return int(self.target_phases.shape[0])

    def to(self, device: torch.device) -> Batch:
        """The batch on `device` (itself when it is there already)."""
        if self.target_phases.device == device:
            return self
        return Batch(
            [o.to(device) for o in self.obs],
            [m.to(device) for m in self.masks],
            self.target_phases.to(device),
            [t.to(device) for t in self.targets],
            self.demos,
            self.counts,
            None if self.std_factors is None else [f.to(device) for f in self.std_factors],
        )


class DemonstrationTensors:
    """Normalised demonstrations on a common phase grid, ready to batch."""

    def __init__(
        self,
        demos: list[Demonstration],
        robots: list[str],
        normalizers: list[Normalizer],
        grid_size: int,
        neighbours: int = 0,
    ):
        if not demos:
            raise ValueError("no demonstrations to train on")
        self.robots = robots
        self.phases = torch.linspace(0.0, 1.0, grid_size)
        grid = self.phases.double().numpy()
        per_robot = zip(*(demo.resampled(robots, grid) for demo in demos))
        # states[r]: (N, G, D_r) float32
        self.states = [
            torch.tensor(norm.normalize(np.stack(arrays), grid), dtype=torch.float32)
            for arrays, norm in zip(per_robot, normalizers)
        ]
        self.neighbours = self._nearest(neighbours) if neighbours > 0 and self.count > 1 else None

    def _nearest(self, k: int) -> torch.Tensor:
        """(N, k) indices of each demonstration's k nearest others."""
        flat = torch.cat([s.flatten(1) / s[0].numel() ** 0.5 for s in self.states], dim=1).double()
        dist = torch.cdist(flat, flat)
        dist.fill_diagonal_(float("inf"))
        return dist.argsort(dim=1)[:, : min(k, self.count - 1)]

    @property
    def count(self) -> int:
        return int(self.states[0].shape[0])

    @property
    def grid_size(self) -> int:
        return int(self.phases.shape[0])

    def sample(
        self,
        batch_size: int,
        max_observations: int,
        targets: int,
        generator: torch.Generator,
        mixup: float = 0.0,
        mixup_parts: int = 2,
    ) -> Batch:
        """A batch; a share `mixup` of its samples mixes `mixup_parts` demonstrations
        with Dirichlet(1) weights (uniform lambda for two)."""
        demo = torch.randint(self.count, (batch_size,), generator=generator)
        n_obs = torch.randint(1, max_observations + 1, (batch_size,), generator=generator)
        obs_idx = torch.randint(self.grid_size, (batch_size, max_observations), generator=generator)
        tgt_idx = torch.randint(self.grid_size, (batch_size, targets), generator=generator)
        mask = (torch.arange(max_observations).unsqueeze(0) < n_obs.unsqueeze(1)).float()
        obs_t = self.phases[obs_idx].unsqueeze(-1)
        rows = demo.unsqueeze(1)
        obs_states = [s[rows, obs_idx] for s in self.states]
        tgt_states = [s[rows, tgt_idx] for s in self.states]
        if mixup > 0 and mixup_parts > 1:
            if self.neighbours is None:
                others = torch.randint(self.count, (batch_size, mixup_parts - 1), generator=generator)
            else:
                pick = torch.randint(self.neighbours.shape[1], (batch_size, mixup_parts - 1), generator=generator)
                others = self.neighbours[demo.unsqueeze(1), pick]
            w = -torch.log(torch.rand(batch_size, mixup_parts, generator=generator).clamp_min(1e-12))
            w = w / w.sum(dim=1, keepdim=True)
            pure = torch.rand(batch_size, 1, generator=generator) >= mixup
            w = torch.where(
                pure, torch.nn.functional.one_hot(torch.zeros(batch_size, dtype=torch.long), mixup_parts).float(), w
            )
            w = w.unsqueeze(-1).unsqueeze(-1)  # (B, P, 1, 1); part 0 is `demo` itself
            for k in range(mixup_parts - 1):
                ok = others[:, k : k + 1]
                obs_states = [
                    o + w[:, k + 1] * (s[ok, obs_idx] - s[rows, obs_idx]) for o, s in zip(obs_states, self.states)
                ]
                tgt_states = [
                    o + w[:, k + 1] * (s[ok, tgt_idx] - s[rows, tgt_idx]) for o, s in zip(tgt_states, self.states)
                ]
        obs = [torch.cat([obs_t, o], dim=-1) for o in obs_states]
        return Batch(
            obs=obs,
            masks=[mask] * len(self.states),
            target_phases=self.phases[tgt_idx],
            targets=tgt_states,
            demos=demo,
            counts=n_obs,
        )
