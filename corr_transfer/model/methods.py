"""The three ways to tie the robots' latents together, behind one interface.

- blend (the paper): p drawn uniformly and normalised to sum to 1 at every step;
  one common latent decoded by every robot's decoder.
- binary: p one-hot, one robot's latent at a time (a dropout-like baseline).
- acnmp (Akbulut et al. 2021): each decoder decodes its own robot's latent, and a
  lambda-weighted mean squared error pulls every pair of latents together. The
  pairwise terms are computed pair by pair, as the method defines them, so their
  cost grows with the number of robot pairs R(R-1)/2.
"""

from __future__ import annotations

import math

import torch

from corr_transfer.model.batches import Batch
from corr_transfer.model.choices import METHODS
from corr_transfer.model.network import CorrespondenceNetwork

LOG_2PI = math.log(2.0 * math.pi)


def gaussian_nll(mean: torch.Tensor, std: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """-log N(target | mean, std), summed over state dimensions, averaged over the rest."""
    z = (target - mean) / std
    return (0.5 * z.square() + torch.log(std) + 0.5 * LOG_2PI).sum(dim=-1).mean()


def blend_weights(method: str, batch_size: int, robots: int, generator: torch.Generator) -> torch.Tensor:
    """(B, R) weights p for one step: convex for blend, one-hot for binary.

    Drawn this way p is seldom near a corner of the simplex (4 robots: the largest share averages
    0.42), though a transfer decodes one robot's latent alone; mixing in one-hot samples was tried
    and did no better beyond the seeds' spread (CHANGELOG.md, 2026-12-18).
    """
    if method == "blend":
        u = torch.rand(batch_size, robots, generator=generator)
        return u / u.sum(dim=1, keepdim=True).clamp_min(1e-12)
    if method == "binary":
        pick = torch.randint(robots, (batch_size,), generator=generator)
        return torch.nn.functional.one_hot(pick, robots).float()
    raise ValueError(f"method '{method}' has no blend weights")


def training_loss(
    network: CorrespondenceNetwork,
    batch: Batch,
    method: str,
    generator: torch.Generator,
    acnmp_lambda: float = 1.0,
    mse_mean: bool = False,
    isolate_std: bool = False,
    weights: torch.Tensor | None = None,
) -> tuple[torch.Tensor, dict[str, float]]:
    """Loss of one batch and its parts (for logging).

    mse_mean (a warm-up): the means are fitted by squared error and the stds by the
    NLL with the means held fixed, so that early fitting is not weighted towards
    the points the model already fits best (the NLL's 1/std^2 weighting).
    isolate_std (with mse_mean): the std's NLL trains only the std's output weights. Through the
    layers it shares with the mean, its gradient can hold the mean at the demonstrations' average
    (experiment A: a one-robot model on 6 arm demonstrations, always observed at the same 10
    phases, stayed at normalised MSE 0.8 on the obstacle's joints after 3000 steps; isolated, 0.001).
    weights: the step's blend weights p (B, R), when the caller drew them already (a residual training
    conditions the head on them); else drawn here. batch.std_factors multiply the decoders' std.
    """
    latents = network.encode_all(batch.obs, batch.masks)  # (B, R, H)
    robots = network.robot_count
    if method in ("blend", "binary"):
        # Drawn on the CPU from the training's generator, so every device draws the same weights.
        if weights is None:
            weights = blend_weights(method, batch.size, robots, generator)
        latent = network.blend(latents, weights.to(latents.device))
        sources = [latent] * robots
    elif method == "acnmp":
        sources = [latents[:, r] for r in range(robots)]
    else:
        raise ValueError(f"unknown method '{method}' (choose from {', '.join(METHODS)})")
    nll = torch.zeros((), device=latents.device)
    for r in range(robots):
        mean, std = network.decode(r, sources[r], batch.target_phases, detach_std=mse_mean and isolate_std)
        if batch.std_factors is not None:
            std = std * batch.std_factors[r]
        if mse_mean:
            nll = (
                nll
                + gaussian_nll(mean.detach(), std, batch.targets[r])
                + 0.5 * (batch.targets[r] - mean).square().sum(dim=-1).mean()
            )
        else:
            nll = nll + gaussian_nll(mean, std, batch.targets[r])
    parts = {"nll": float(nll.detach())}
    if method != "acnmp":
        return nll, parts
    align = torch.zeros((), device=latents.device)
    for a in range(robots):
        for b in range(a + 1, robots):
            align = align + torch.nn.functional.mse_loss(latents[:, a], latents[:, b])
    parts["align"] = float(align.detach())
    return nll + acnmp_lambda * align, parts
