"""The layers the correspondence network and its inference copies are built of: MLPs, the phase's
sinusoid features and Gaussian bumps, the std's floor, and the checks of their settings."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn

from corr_transfer.model.choices import AGGREGATIONS

MIN_STD = 1e-3  # keeps the likelihood finite where a dimension never varies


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
    angles = t * (math.pi * 2.0 ** torch.arange(frequencies, dtype=phases.dtype, device=phases.device))
    return torch.cat([t, torch.sin(angles), torch.cos(angles)], dim=-1)


def check_linear_paths(bumps: int) -> None:
    """Raise ValueError unless `bumps` (of phase_bumps) is 0 (no linear paths) or at least 2."""
    if bumps < 0 or bumps == 1:
        raise ValueError(f"linear_paths must be 0 (none) or at least 2 phase bumps, got {bumps}")


def phase_bumps(phases: torch.Tensor, bumps: int) -> torch.Tensor:
    """(..., K): K Gaussian bumps centred evenly over [0, 1], one spacing wide, summing to 1."""
    centres = torch.linspace(0.0, 1.0, bumps, dtype=phases.dtype, device=phases.device)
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
