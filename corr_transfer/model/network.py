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

from collections.abc import Callable, Sequence
from itertools import islice
from typing import cast

import torch
from torch import nn
from torch.nn import functional as F

from corr_transfer.model.choices import AGGREGATIONS, DECODER_LAYERS, ENCODER_LAYERS
from corr_transfer.model.decoder_stack import SWITCHING_MIN_PHASES, DecoderStack, _remember
from corr_transfer.model.network_layers import (
    MIN_STD,
    check_aggregation,
    check_linear_paths,
    check_phase_features,
    mlp,
    phase_bumps,
    phase_encoding,
)

# Importers of this module also take these from it.
__all__ = [
    "AGGREGATIONS",
    "INFERENCE_CACHES",
    "MIN_STD",
    "SCORE_LAYERS",
    "SWITCHING_MIN_PHASES",
    "CorrespondenceNetwork",
    "DecoderStack",
    "_remember",
    "check_aggregation",
    "check_linear_paths",
    "check_phase_features",
    "mlp",
    "phase_bumps",
    "phase_encoding",
]

SCORE_LAYERS = (32,)  # the scoring MLP's hidden layers (its output is one score)
# The network's attributes holding copies of its weights for inference (DecoderStack in model/decoder_stack.py,
# NumpyNetwork in model/numpy_inference.py): plain attributes, not modules, dropped whenever the weights may change.
INFERENCE_CACHES = ("_decoder_stack", "_numpy_network")


class CorrespondenceNetwork(nn.Module):
    def __init__(
        self,
        state_sizes: Sequence[int],
        encoder_layers: Sequence[int] = ENCODER_LAYERS,
        decoder_layers: Sequence[int] = DECODER_LAYERS,
        aggregation: str = "mean",
        phase_features: int = 0,
        linear_paths: int = 0,
    ):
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
        self.decoders = nn.ModuleList(mlp([self.latent_size + phase_size, *decoder_layers, 2 * d]) for d in state_sizes)
        if aggregation == "weighted":  # built last, so "mean" networks draw the same initial weights as before
            self.scorers = nn.ModuleList(mlp([1 + d, *SCORE_LAYERS, 1]) for d in state_sizes)
        if self.linear_paths:  # zeros: they draw nothing from the generator, and start switched off
            k, h = self.linear_paths, self.latent_size
            self.encoder_paths = nn.ParameterList(nn.Parameter(torch.zeros(k, d, h)) for d in state_sizes)
            self.decoder_paths = nn.ParameterList(nn.Parameter(torch.zeros(k, h, d)) for d in state_sizes)

    @property
    def robot_count(self) -> int:
        return len(self.state_sizes)

    def encoder(self, robot: int) -> nn.Sequential:
        return cast(nn.Sequential, self.encoders[robot])

    def decoder(self, robot: int) -> nn.Sequential:
        return cast(nn.Sequential, self.decoders[robot])

    def encode(self, robot: int, obs: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """The (weighted) mean latent over a robot's observations.

        obs: (B, O, 1 + D) rows of (t, state); mask: (B, O), 1 where a row is real.
        Samples without any observation get a zero latent.

        On the CPU only the real rows go through the encoder: in training a sample has 1 to
        max_observations of them, so about half the rows are padding, whose latents the mask zeroes
        anyway. Elsewhere every row does: on a GPU padding costs next to nothing while picking the
        real rows waits for the device, and on "meta" there are no values to pick by.
        """
        real = mask > 0
        packed = obs.device.type == "cpu" and not bool(real.all())
        rows = obs[real] if packed else obs  # (N, 1 + D) real rows, or every row when all are real
        latents = self.encoders[robot](rows)
        if self.linear_paths:  # sum_k b_k(t) W_k s as one product (not einsum: its order would follow opt_einsum)
            bumps = phase_bumps(rows[..., 0], self.linear_paths)
            paths = self.encoder_paths[robot]
            features = (bumps.unsqueeze(-1) * rows[..., 1:].unsqueeze(-2)).flatten(-2)  # (N, K * D)
            latents = latents + features @ paths.reshape(-1, paths.shape[-1])
        if packed:  # back to (B, O, H), padding rows zero
            latents = latents.new_zeros(*mask.shape, latents.shape[-1]).index_put((real,), latents)
        if self.aggregation == "weighted":
            # Padding gets a finite -1e9, not -inf: a sample without observations then gets
            # uniform weights, zeroed by the mask, instead of NaN.
            scores = self.scorers[robot](rows).squeeze(-1)
            if packed:
                scores = scores.new_full(mask.shape, -1e9).index_put((real,), scores)
            else:
                scores = scores.masked_fill(~real, -1e9)
            weights = (torch.softmax(scores, dim=1) * mask).unsqueeze(-1)
            return (latents * weights).sum(dim=1)
        weights = mask.unsqueeze(-1)
        count = weights.sum(dim=1).clamp_min(1.0)
        return (latents * weights).sum(dim=1) / count

    def encode_all(self, obs: Sequence[torch.Tensor], masks: Sequence[torch.Tensor]) -> torch.Tensor:
        """(B, R, latent) latents of every robot."""
        return torch.stack([self.encode(r, o, m) for r, (o, m) in enumerate(zip(obs, masks))], dim=1)

    def blend_observed(
        self, obs: Sequence[torch.Tensor], masks: Sequence[torch.Tensor], weights: torch.Tensor
    ) -> torch.Tensor:
        """The blended latent, running only the encoders of robots with a weight (inference)."""
        latent = torch.zeros(weights.shape[0], self.latent_size, device=weights.device)
        for r in range(self.robot_count):
            if bool((weights[:, r] > 0).any()):
                latent = latent + weights[:, r : r + 1] * self.encode(r, obs[r], masks[r])
        return latent

    @staticmethod
    def blend(latents: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
        """L = sum_r p_r L_r: latents (B, R, H), weights (B, R) -> (B, H)."""
        return torch.einsum("brh,br->bh", latents, weights)

    def decode(
        self, robot: int, latent: torch.Tensor, phases: torch.Tensor, detach_std: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and std (B, T, D) of a robot's state at phases (B, T) given latents (B, H).

        detach_std: the std comes from detached features of the last hidden layer, so a loss on
        it trains only its own output weights, not the layers the mean shares with it.
        """
        # The latent is shared by all T phases: apply the first layer's latent part
        # once per sample and add the phase columns, which is exact and T times cheaper.
        decoder = self.decoder(robot)
        first = cast(nn.Linear, decoder[0])
        n = self.latent_size
        if self.phase_features == 0:  # the paper's decoder, bit for bit as before phase features existed
            timed = phases.unsqueeze(-1) * first.weight[:, -1]
        else:
            timed = phase_encoding(phases, self.phase_features) @ first.weight[:, n:].T
        h = (latent @ first.weight[:, :n].T).unsqueeze(1) + timed + first.bias
        out = h
        last = cast(nn.Linear, decoder[-1])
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

    def __getstate__(self) -> dict:
        """What copying or pickling keeps: everything but the inference copies (rebuilt on first use)."""
        state = self.__dict__.copy()
        for name in INFERENCE_CACHES:
            state.pop(name, None)
        return state

    def forget_inference(self) -> None:
        """Drop the inference copies of the weights (INFERENCE_CACHES): the next inference rebuilds them."""
        for name in INFERENCE_CACHES:
            self.__dict__.pop(name, None)

    def train(self, mode: bool = True) -> CorrespondenceNetwork:
        """As nn.Module.train, and forget the inference copies: training changes the weights, and not
        every in-place update says so (Adam's fused step leaves the tensors' versions as they were)."""
        self.forget_inference()
        return super().train(mode)

    def _apply(self, fn: Callable[[torch.Tensor], torch.Tensor], recurse: bool = True) -> CorrespondenceNetwork:
        """As nn.Module._apply (to(), cpu(), float(), ...), and forget the inference copies: the weights move
        to new tensors, whose versions say nothing of the old ones'."""
        self.forget_inference()
        return super()._apply(fn, recurse)

    def decoder_stack(self) -> DecoderStack:
        """The decoders stacked for inference (DecoderStack), built on first use and again after
        train()/eval() is called or a decoder weight's version changes (load_state_dict, an in-place
        edit): checking costs a few microseconds per call."""
        cached = self.__dict__.get("_decoder_stack")  # a plain attribute: not a module, not in the state
        if cached is None:
            params = list(self.decoders.parameters())
            if self.linear_paths:
                params += list(self.decoder_paths.parameters())
        else:
            params = cached[0]
        versions = (params[0].device, *(p._version for p in params))
        if cached is None or cached[1] != versions:
            cached = (params, versions, DecoderStack(self))
            self.__dict__["_decoder_stack"] = cached
        return cached[2]
