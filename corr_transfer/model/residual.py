"""Training the blended CNMP on the linear-Gaussian head's residual (TrainConfig.predictor "head+network").

A head's in-sample residual is about zero (it interpolates the demonstrations it was fitted on), so a
network trained on it would learn nothing it can use on a new task. Each training sample's target is
therefore cross-fitted: the demonstration's states minus what the head fitted WITHOUT that demonstration
predicts from the sample's own observations, blended by the sample's own weights p (as observation
precisions, linear_gaussian.precisions; p one-hot is transfer from that robot). The head's std at the
target phases becomes the factor of the decoders' std, so a decoder whose output layer is zero (how a
residual network starts) predicts the head exactly, mean and std.

The cross-fitted heads keep the full head's basis, alpha and kappa (chosen by leave-one-out on all the
training demonstrations): refitting only mu and the factor costs microseconds, choosing again would cost
seconds per demonstration.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import cast

import numpy as np
import torch

from corr_transfer.model.batches import Batch
from corr_transfer.model.correspondence import STD_AT_ZERO
from corr_transfer.model.linear_gaussian import NOISE_FLOOR, LinearGaussianHead
from corr_transfer.model.network import CorrespondenceNetwork
from corr_transfer.model.normalization import Normalizer

# The residual network's std factor never falls below this (normalised units): where the head is certain
# (an observed robot at its observed phases) a zero factor would make the likelihood infinite.
MIN_FACTOR = 1e-3


class ResidualTargets:
    """Turns a batch of demonstration targets into the cross-fitted head's residuals (module docstring).

    Every sample's observations and targets lie on the training grid, which is the head's, so each cross-fitted
    head's prior is read there once (mean, factor rows and observation noise per robot) and a batch is
    conditioned in a few array operations: one k x k solve per sample."""

    def __init__(
        self,
        head: LinearGaussianHead,
        count: int,
        names: Sequence[str],
        normalizers: Sequence[Normalizer],
        grid_size: int,
    ):
        if len(head.weights) != count:
            raise ValueError(f"the head was fitted on {len(head.weights)} demonstrations, the batches hold {count}")
        if head.grid_size != grid_size:
            raise ValueError(f"the head's grid ({head.grid_size}) is not the training grid ({grid_size})")
        self.names, self.normalizers, self.head = list(names), list(normalizers), head
        grid = np.linspace(0.0, 1.0, grid_size)
        self.grid_size = grid_size
        # per robot: (N, G, D) prior means, (N, G, D, k) factor rows, (N, G, D) observation noise, scaled units
        self.means: list[np.ndarray] = []
        self.rows: list[np.ndarray] = []
        self.noise: list[np.ndarray] = []
        priors = [head.without(i)._prior_factor() for i in range(count)]
        for name in self.names:
            reads = [head._read(mu, factor, name, grid) for mu, factor in priors]
            self.means.append(np.stack([m for m, _ in reads]))
            rows = np.stack([r for _, r in reads])
            self.rows.append(rows)
            prior_var = np.einsum("ngdk,ngdk->ngd", rows, rows)
            self.noise.append(head.residual[name][None, None, :] + head.kappa * prior_var + NOISE_FLOOR)
        self.angles = [list(head.robots[n].kind_spec.angle_dimensions(head.robots[n])) for n in self.names]

    def _index(self, phases: torch.Tensor) -> np.ndarray:
        return np.rint(phases.double().numpy() * (self.grid_size - 1)).astype(int)

    def apply(self, batch: Batch, weights: torch.Tensor) -> Batch:
        """`batch` with every robot's targets replaced by their residual from the cross-fitted head conditioned
        on the sample's observations blended by `weights` (B, R), and the head's std as `std_factors`."""
        if batch.demos is None or batch.counts is None:
            raise ValueError("a residual training needs batches that say which demonstration each sample is")
        demo = batch.demos.numpy()
        mask = batch.masks[0].double().numpy()  # (B, O): the same observation phases for every robot
        seen = self._index(batch.obs[0][..., 0])  # (B, O) grid indices
        at = self._index(batch.target_phases)  # (B, K)
        p = weights.double().numpy()
        precision = p / np.maximum(p.max(axis=1, keepdims=True), 1e-300)  # linear_gaussian.precisions
        k = self.rows[0].shape[-1]
        a = np.broadcast_to(np.eye(k), (len(demo), k, k)).copy()
        b = np.zeros((len(demo), k))
        for r, norm in enumerate(self.normalizers):
            scale = self.head.scales[self.names[r]]
            states = norm.denormalize(batch.obs[r][..., 1:].double().numpy(), batch.obs[r][..., 0].double().numpy())
            prior = self.means[r][demo[:, None], seen]  # (B, O, D)
            if self.angles[r]:
                states = _on_turn_of(states, prior * scale, mask, self.angles[r])
            rows = self.rows[r][demo[:, None], seen]  # (B, O, D, k)
            w = (mask * precision[:, r : r + 1])[..., None] / self.noise[r][demo[:, None], seen]  # (B, O, D)
            a += np.einsum("bodk,bod,bodl->bkl", rows, w, rows)
            b += np.einsum("bodk,bod->bk", rows, w * (states / scale - prior))
        cov = np.linalg.inv(a)
        xi = np.einsum("bkl,bl->bk", cov, b)
        targets, factors = [], []
        for r, norm in enumerate(self.normalizers):
            name = self.names[r]
            scale = self.head.scales[name] * 1.0
            rows = self.rows[r][demo[:, None], at]  # (B, K, D, k)
            mean = (self.means[r][demo[:, None], at] + np.einsum("bkdl,bl->bkd", rows, xi)) * scale
            var = np.einsum("bkdl,blm,bkdm->bkd", rows, cov, rows) + self.head.residual[name]
            std = np.sqrt(np.maximum(var, 0.0)) * scale * self.head.std_scale.get(name, 1.0)
            phases = batch.target_phases.double().numpy()
            truth = norm.denormalize(batch.targets[r].double().numpy(), phases)
            if self.angles[r]:
                truth = _on_turn_of(truth, mean, np.ones(truth.shape[:2]), self.angles[r])
            targets.append(torch.from_numpy(((truth - mean) / norm.std).astype(np.float32)))
            factors.append(torch.from_numpy(np.maximum(std / norm.std / STD_AT_ZERO, MIN_FACTOR).astype(np.float32)))
        return Batch(batch.obs, batch.masks, batch.target_phases, targets, batch.demos, batch.counts, factors)


def _on_turn_of(states: np.ndarray, reference: np.ndarray, mask: np.ndarray, angles: list[int]) -> np.ndarray:
    """Each sample's angles (B, n, D; the dimensions `angles`, a base's heading) moved by the whole turns that
    bring them nearest `reference`'s on average over its real rows (data.states.align_turns, a sample at a time)."""
    out = states.copy()
    for a in angles:
        gap = ((reference[..., a] - states[..., a]) * mask).sum(axis=1) / np.maximum(mask.sum(axis=1), 1.0)
        out[..., a] += (2.0 * math.pi * np.round(gap / (2.0 * math.pi)))[:, None]
    return out


def start_at_zero(network: CorrespondenceNetwork) -> CorrespondenceNetwork:
    """Zero every decoder's output layer, so that the residual network adds nothing at step 0 and its std factor
    is 1: the model starts as the head, exactly (the linear paths start at zero already)."""
    with torch.no_grad():
        for robot in range(network.robot_count):
            last = cast(torch.nn.Linear, network.decoder(robot)[-1])
            last.weight.zero_()
            last.bias.zero_()
    return network
