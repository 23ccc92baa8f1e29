"""The multi-robot CNMP: one encoder and one decoder per robot, joined by a latent.

Encoder E_r maps an observation (t, S_t^r) to a latent; a robot's latents are
averaged over its (masked) observations into L_r: a plain mean as in the paper, or
("weighted") a mean weighted by a learned score per observation. The common latent is
L = sum_r p_r L_r. Decoder Q_r maps (L, t) to the mean and standard deviation of
robot r's state at phase t (t alone as in the paper, or with sin/cos features of t:
phase_encoding). Sizes default to the paper's appendix.

With linear_paths K > 0, each encoder and decoder has a linear path beside its MLP, its
weights a function of the phase (K normalised Gaussian bumps over [0, 1]): an observation's
latent gains sum_k b_k(t) W_k s, a decoder's mean gains sum_k b_k(t) A_k L. Together they can
represent a linear regression from the observed states to the generated ones, phase by phase,
which is what a ProMP conditioned on observations is; the MLPs add what is not linear. With
six demonstrations a network alone extrapolates past the tasks it was shown less well than such
a regression (experiment A). Both paths start at zero, so training starts from the MLPs alone.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from itertools import islice

import torch
from torch import nn
from torch.nn import functional as F

ENCODER_LAYERS = (32, 64, 64, 128, 256, 128)  # last is the latent size
DECODER_LAYERS = (512, 216, 128, 32)
MIN_STD = 1e-3  # keeps the likelihood finite where a dimension never varies
# "mean": the paper's. "weighted": a softmax over a learned score of each observation. A plain
# mean divides what one telling observation says by the number of observations, which varies
# from 1 to max_observations in training: the decoder then sees the same task's latent at
# different strengths and falls back towards the demonstrations' mean.
AGGREGATIONS = ("mean", "weighted")
SCORE_LAYERS = (32,)  # the scoring MLP's hidden layers (its output is one score)


def check_phase_features(frequencies: int) -> None:
    """Raise ValueError unless `frequencies` (of phase_encoding) is non-negative."""
    if frequencies < 0:
        raise ValueError(f"phase_features must be non-negative, got {frequencies}")


def phase_encoding(phases: torch.Tensor, frequencies: int) -> torch.Tensor:
    """(..., 1 + 2F): the phase, then sin and cos of pi 2^k phase for k < F.

    A ReLU network given the phase alone bends its output over phase only where its first-layer
    weights on that one input grow large, which Adam does slowly: sharp turns of a trajectory,
    such as the base's turn onto its push line, are then rounded off (Fourier features, Tancik
    et al. 2020).
    """
    t = phases.unsqueeze(-1)
    if frequencies == 0:
        return t
    angles = t * (math.pi * 2.0 ** torch.arange(frequencies, dtype=phases.dtype))
    return torch.cat([t, torch.sin(angles), torch.cos(angles)], dim=-1)


def check_linear_paths(bumps: int) -> None:
    """Raise ValueError unless `bumps` (of phase_bumps) is 0 (no linear paths) or at least 2."""
    if bumps < 0 or bumps == 1:
        raise ValueError(f"linear_paths must be 0 (none) or at least 2 phase bumps, got {bumps}")


def phase_bumps(phases: torch.Tensor, bumps: int) -> torch.Tensor:
    """(..., K): K Gaussian bumps centred evenly over [0, 1], one spacing wide, summing to 1."""
    centres = torch.linspace(0.0, 1.0, bumps, dtype=phases.dtype)
    b = torch.exp(-0.5 * ((phases.unsqueeze(-1) - centres) * (bumps - 1)).square())
    return b / b.sum(dim=-1, keepdim=True)


def check_aggregation(aggregation: str) -> None:
    """Raise ValueError unless `aggregation` is one of AGGREGATIONS."""
    if aggregation not in AGGREGATIONS:
        raise ValueError(f"unknown aggregation '{aggregation}' (choose from {', '.join(AGGREGATIONS)})")


def mlp(sizes: Sequence[int]) -> nn.Sequential:
    """Fully connected layers with ReLU between them (none after the last)."""
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        layers.append(nn.Linear(a, b))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class CorrespondenceNetwork(nn.Module):
    def __init__(self, state_sizes: Sequence[int], encoder_layers: Sequence[int] = ENCODER_LAYERS,
                 decoder_layers: Sequence[int] = DECODER_LAYERS, aggregation: str = "mean",
                 phase_features: int = 0, linear_paths: int = 0):
        super().__init__()
        check_aggregation(aggregation)
        check_phase_features(phase_features)
        check_linear_paths(linear_paths)
        self.linear_paths = int(linear_paths)  # phase bumps of the linear paths (0: none, the paper's)
        self.phase_features = int(phase_features)  # sinusoid frequencies of the decoders' phase input
        self.state_sizes = list(state_sizes)
        self.latent_size = int(encoder_layers[-1])
        self.aggregation = aggregation
        self.encoders = nn.ModuleList(mlp([1 + d, *encoder_layers]) for d in state_sizes)
        # The last layer gives (mean, raw std) per state dimension.
        phase_size = 1 + 2 * self.phase_features
        self.decoders = nn.ModuleList(mlp([self.latent_size + phase_size, *decoder_layers, 2 * d])
                                      for d in state_sizes)
        if aggregation == "weighted":  # built last, so "mean" networks draw the same initial weights as before
            self.scorers = nn.ModuleList(mlp([1 + d, *SCORE_LAYERS, 1]) for d in state_sizes)
        if self.linear_paths:  # zeros: they draw nothing from the generator, and start switched off
            k, h = self.linear_paths, self.latent_size
            self.encoder_paths = nn.ParameterList(nn.Parameter(torch.zeros(k, d, h)) for d in state_sizes)
            self.decoder_paths = nn.ParameterList(nn.Parameter(torch.zeros(k, h, d)) for d in state_sizes)

    @property
    def robot_count(self) -> int:
        return len(self.state_sizes)

    def encode(self, robot: int, obs: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """The (weighted) mean latent over a robot's observations.

        obs: (B, O, 1 + D) rows of (t, state); mask: (B, O), 1 where a row is real.
        Samples without any observation get a zero latent.
        """
        latents = self.encoders[robot](obs)
        if self.linear_paths:  # sum_k b_k(t) W_k s as one product (not einsum: its order would follow opt_einsum)
            bumps = phase_bumps(obs[..., 0], self.linear_paths)
            paths = self.encoder_paths[robot]
            features = (bumps.unsqueeze(-1) * obs[..., 1:].unsqueeze(-2)).flatten(-2)  # (B, O, K * D)
            latents = latents + features @ paths.reshape(-1, paths.shape[-1])
        if self.aggregation == "weighted":
            # Padding gets a finite -1e9, not -inf: a sample without observations then gets
            # uniform weights, zeroed by the mask, instead of NaN.
            scores = self.scorers[robot](obs).squeeze(-1).masked_fill(mask <= 0, -1e9)
            weights = (torch.softmax(scores, dim=1) * mask).unsqueeze(-1)
            return (latents * weights).sum(dim=1)
        weights = mask.unsqueeze(-1)
        count = weights.sum(dim=1).clamp_min(1.0)
        return (latents * weights).sum(dim=1) / count

    def encode_all(self, obs: Sequence[torch.Tensor], masks: Sequence[torch.Tensor]) -> torch.Tensor:
        """(B, R, latent) latents of every robot."""
        return torch.stack([self.encode(r, o, m) for r, (o, m) in enumerate(zip(obs, masks))], dim=1)

    def blend_observed(self, obs: Sequence[torch.Tensor], masks: Sequence[torch.Tensor],
                       weights: torch.Tensor) -> torch.Tensor:
        """The blended latent, running only the encoders of robots with a weight (inference)."""
        latent = torch.zeros(weights.shape[0], self.latent_size)
        for r in range(self.robot_count):
            if bool((weights[:, r] > 0).any()):
                latent = latent + weights[:, r:r + 1] * self.encode(r, obs[r], masks[r])
        return latent

    @staticmethod
    def blend(latents: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
        """L = sum_r p_r L_r: latents (B, R, H), weights (B, R) -> (B, H)."""
        return torch.einsum("brh,br->bh", latents, weights)

    def decode(self, robot: int, latent: torch.Tensor, phases: torch.Tensor,
               detach_std: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and std (B, T, D) of a robot's state at phases (B, T) given latents (B, H).

        detach_std: the std comes from detached features of the last hidden layer, so a loss on
        it trains only its own output weights, not the layers the mean shares with it.
        """
        # The latent is shared by all T phases: apply the first layer's latent part
        # once per sample and add the phase columns, which is exact and T times cheaper.
        decoder = self.decoders[robot]
        first: nn.Linear = decoder[0]
        n = self.latent_size
        if self.phase_features == 0:  # the paper's decoder, bit for bit as before phase features existed
            timed = phases.unsqueeze(-1) * first.weight[:, -1]
        else:
            timed = phase_encoding(phases, self.phase_features) @ first.weight[:, n:].T
        h = (latent @ first.weight[:, :n].T).unsqueeze(1) + timed + first.bias
        out = h
        last: nn.Linear = decoder[-1]
        for layer in islice(decoder, 1, len(decoder) - 1):  # not decoder[1:]: slicing builds a new module
            out = layer(out)
        if detach_std:
            d = last.out_features // 2
            mean = F.linear(out, last.weight[:d], last.bias[:d])
            raw = F.linear(out.detach(), last.weight[d:], last.bias[d:])
        else:
            mean, raw = last(out).chunk(2, dim=-1)
        if self.linear_paths:  # sum_k b_k(t) A_k L: the latent through every A_k first, once per sample
            paths = self.decoder_paths[robot]  # (K, H, D)
            k, h, d = paths.shape
            per_bump = (latent @ paths.permute(1, 0, 2).reshape(h, k * d)).view(-1, k, d)  # (B, K, D)
            mean = mean + torch.bmm(phase_bumps(phases, k), per_bump)
        return mean, F.softplus(raw) + MIN_STD

    def forward(self, obs: Sequence[torch.Tensor], masks: Sequence[torch.Tensor], weights: torch.Tensor,
                phases: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Every robot's (mean, std) at `phases` from the blended latent."""
        latent = self.blend(self.encode_all(obs, masks), weights)
        return [self.decode(r, latent, phases) for r in range(self.robot_count)]

