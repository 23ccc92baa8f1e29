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

Over 400 lines because the network and its fast inference path (DecoderStack) must change together: the
inference test checks one against the other.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Sequence
from itertools import islice
from typing import Any, TypeVar, cast

import torch
from torch import nn
from torch.nn import functional as F

from corr_transfer.model.choices import AGGREGATIONS, DECODER_LAYERS, ENCODER_LAYERS

MIN_STD = 1e-3  # keeps the likelihood finite where a dimension never varies
SCORE_LAYERS = (32,)  # the scoring MLP's hidden layers (its output is one score)
# The network's attributes holding copies of its weights for inference (DecoderStack here, NumpyNetwork in
# model/numpy_inference.py): plain attributes, not modules, dropped whenever the weights may change.
INFERENCE_CACHES = ("_decoder_stack", "_numpy_network")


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


# ------------------------------------------------------------------------------------------- inference

_KEEP = 8  # grids and robot subsets kept per stack
_Key = TypeVar("_Key")
_Value = TypeVar("_Value")


def _remember(cache: dict[_Key, _Value], key: _Key, value: _Value) -> _Value:
    """Keep `value` under `key`, dropping the oldest entry past _KEEP (safe if another thread does too)."""
    if len(cache) >= _KEEP:
        try:
            cache.pop(next(iter(cache)), None)
        except (RuntimeError, StopIteration):  # changed by another thread meanwhile: keep one more
            pass
    cache[key] = value
    return value


SWITCHING_MIN_PHASES = 128


class DecoderStack:
    """Every robot's decoder stacked for inference: one batched pass decodes any set of robots.

    For each set of robots asked for, the weights are copied once into per-layer tensors of shape
    (R, in, out) (the last layer padded to the widest robot), so a transfer runs each layer for all
    its targets in one `baddbmm` instead of one small product per robot. What depends only on the
    phase grid (its encoding through the first layer, the linear paths' bumps, its sort order) is
    computed once per grid and kept.

    Without phase features, the first layer's pre-activation is linear in the phase for a given
    latent, so each of its units is active over the whole grid, over none of it, or switches once
    inside it. Units active throughout add a constant and a slope in t to the second layer (one
    matrix-vector product for all of them), inactive ones add exactly nothing, and only the units
    that switch (about a fifth of them in the models measured) need the second layer's product at
    every phase: the same sums as decode's (T x N1) by (N1 x N2) product, to float rounding, for a
    fraction of its cost (that product is 78 % of the paper-size decoder's work).

    The training path (`CorrespondenceNetwork.decode`) is neither used nor changed; the stack is
    rebuilt whenever the network's weights change (CorrespondenceNetwork.decoder_stack).
    """

    def __init__(self, network: CorrespondenceNetwork) -> None:
        n = network.latent_size
        self.sizes = list(network.state_sizes)
        self.phase_features = network.phase_features
        self.linear_paths = network.linear_paths
        self.width = max(self.sizes)
        with torch.no_grad():
            self._linears = [
                [(m.weight.detach().clone(), m.bias.detach().clone()) for m in d if isinstance(m, nn.Linear)]
                for d in map(network.decoder, range(network.robot_count))
            ]
            self._paths = [p.detach().clone() for p in network.decoder_paths] if self.linear_paths else []
        self.device = self._linears[0][0][0].device
        self._latent_size = n
        self._lock = threading.Lock()
        self._subsets: dict[tuple[int, ...], dict] = {}
        self._grids: dict[tuple, dict] = {}
        self.switching = self.phase_features == 0 and len(self._linears[0]) > 2  # second layer by switching units
        # Below this many phases the switching units' bookkeeping (a dozen small ops) costs more than
        # the products it saves (bench_inference.py prints both paths); tests lower it to check that path.
        self.switching_from = SWITCHING_MIN_PHASES

    # ------------------------------------------------------------------------- kept state

    def _subset(self, robots: tuple[int, ...]) -> dict:
        """The weights of these robots' decoders, stacked layer by layer (made once per set of robots)."""
        kept = self._subsets.get(robots)
        if kept is not None:
            return kept
        n, width = self._latent_size, self.width
        layers = [self._linears[r] for r in robots]
        first = [ls[0] for ls in layers]
        out: dict[str, Any] = {
            "w_latent": torch.stack([w[:, :n].T for w, _ in first]).contiguous(),  # (R, H, N1)
            "w_phase": torch.stack([w[:, n:].T for w, _ in first]).contiguous(),  # (R, P, N1)
            "b_first": torch.stack([b for _, b in first]).unsqueeze(1).contiguous(),  # (R, 1, N1)
            "hidden": [
                (
                    torch.stack([ls[j][0].T for ls in layers]).contiguous(),
                    torch.stack([ls[j][1] for ls in layers]).unsqueeze(1).contiguous(),
                )
                for j in range(1, len(layers[0]) - 1)
            ],  # (R, in, out), (R, 1, out)
        }
        w_last = torch.zeros(len(robots), layers[0][-1][0].shape[1], 2 * width, device=self.device)
        b_last = torch.zeros(len(robots), 1, 2 * width, device=self.device)
        for k, (ls, r) in enumerate(zip(layers, robots)):
            (w, b), d = ls[-1], self.sizes[r]  # rows: d means, then d raw stds -> [means | pad | raw | pad]
            w_last[k, :, :d], w_last[k, :, width : width + d] = w[:d].T, w[d:].T
            b_last[k, 0, :d], b_last[k, 0, width : width + d] = b[:d], b[d:]
        out["w_last"], out["b_last"] = w_last, b_last
        if self.switching:
            out["slope"] = out["w_phase"][:, 0]  # (R, N1): each first-layer unit's slope in t
        return _remember(self._subsets, robots, out)

    def _grid(self, robots: tuple[int, ...], phases: torch.Tensor, weights: dict) -> dict:
        """Everything that depends on the phase grid alone (and these robots), computed once per grid."""
        key = (robots, phases.cpu().numpy().tobytes())
        kept = self._grids.get(key)
        if kept is not None:
            return kept
        t = phases.cpu().contiguous()  # sorted on the CPU, where the grid is read once: no device round trip
        order = inverse = None
        if t.numel() > 1 and bool((t[1:] < t[:-1]).any()):
            order = torch.argsort(t, stable=True)
            t, inverse = t[order], torch.argsort(order)
        t = t.to(self.device)
        entry = {
            "t": t,
            "ends": t[[0, -1]] if t.numel() else t,
            "order": None if order is None else order.to(self.device),
            "weights": weights,
            "inverse": None if inverse is None else inverse.to(self.device),
        }
        if self.phase_features:  # the first layer's phase columns at every grid phase: (R, T, N1)
            entry["timed"] = torch.matmul(phase_encoding(t, self.phase_features), weights["w_phase"])
        else:  # t w, formed as decode() forms it
            entry["timed"] = t[None, :, None] * weights["w_phase"][:, 0][:, None, :]
        if self.linear_paths:
            entry["bumps"] = phase_bumps(t, self.linear_paths)  # (T, K)
        return _remember(self._grids, key, entry)

    # ------------------------------------------------------------------------------ forward

    def __call__(
        self, robots: Sequence[int], latent: torch.Tensor, phases: torch.Tensor
    ) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """(mean, std) of shape (B, T, D_r) for each robot index in `robots`, given latents (B, H) and
        one phase grid (T,) shared by the batch: what `decode(r, latent, phases)` gives for each."""
        with self._lock:  # one call at a time: the work tensors are shared
            return self._decode(tuple(int(r) for r in robots), latent, phases)

    def _decode(
        self, robots: tuple[int, ...], latent: torch.Tensor, phases: torch.Tensor
    ) -> list[tuple[torch.Tensor, torch.Tensor]]:
        weights = self._subset(robots)
        g = self._grid(robots, phases, weights)
        t = g["t"]
        count, batch, steps = len(robots), latent.shape[0], t.numel()
        a = torch.matmul(latent.unsqueeze(0), weights["w_latent"])  # (R, B, N1): the latent's part, once
        work = self._work(g, batch)
        if self.switching and steps >= max(1, self.switching_from):
            x = self._switching_second_layer(weights, a, g, work)
            first = 1
        else:  # the first layer at every phase, then every hidden layer as a product
            h = work["h"].view(count, batch, steps, -1)
            torch.add(torch.add(a.unsqueeze(2), g["timed"].unsqueeze(1), out=h), weights["b_first"].unsqueeze(1), out=h)
            x = h.relu_().view(count, batch * steps, -1)
            first = 0
        for j, (w, b) in enumerate(weights["hidden"][first:], start=first):
            x = torch.relu_(torch.baddbmm(b, x, w, out=work[j]))
        out = torch.baddbmm(weights["b_last"], x, weights["w_last"]).view(count, batch, steps, -1)
        std = F.softplus(out[..., self.width :]) + MIN_STD
        result = []
        for k, r in enumerate(robots):
            d = self.sizes[r]
            m, s = out[k, :, :, :d], std[k, :, :, :d]
            if self.linear_paths:  # sum_k b_k(t) A_k L, as decode() adds it
                paths = self._paths[r]
                kk, hh, dd = paths.shape
                per_bump = (latent @ paths.permute(1, 0, 2).reshape(hh, kk * dd)).view(-1, kk, dd)
                m = m + torch.matmul(g["bumps"], per_bump)
            if g["order"] is not None:  # back to the caller's order of phases
                m, s = m[:, g["inverse"]], s[:, g["inverse"]]
            result.append((m, s))
        return result

    def _work(self, g: dict, batch: int) -> dict:
        """Work tensors for one batch size on this grid, made once and reused by every call: the hidden
        layers' outputs (key: layer) and the switching units' activations ("h", sized for all units).
        Only intermediate results go there; what a call returns is always new."""
        kept = g.setdefault("work", {})
        work = kept.get(batch)
        if work is None:
            count, steps = g["timed"].shape[0], g["t"].numel()
            sizes = [w.shape[-1] for w, _ in g["weights"]["hidden"]]
            n1 = g["timed"].shape[-1]
            work = {j: torch.empty(count, batch * steps, n, device=self.device) for j, n in enumerate(sizes)}
            # the first layer's outputs (or its switching units')
            work["h"] = torch.empty(count * batch * steps * n1, device=self.device)
            if sizes:
                work["z"] = torch.empty(count, batch, steps, sizes[0], device=self.device)
                work["rows"] = torch.empty(count * batch * n1 * sizes[0], device=self.device)
            work = _remember(kept, batch, work)
        return work

    def _switching_second_layer(self, weights: dict, a: torch.Tensor, g: dict, work: dict) -> torch.Tensor:
        """ReLU(second layer) at every grid phase, the first layer's units split by what they do on the grid.

        Unit i of the first layer has pre-activation (a_i + t w_i) + b_i, monotone in t: if it is
        positive at both ends of the grid it is active everywhere (its part of the second layer is a
        constant plus a slope in t, one matrix-vector product for all such units), if at neither it
        adds nothing, and only the units that switch inside the grid need the product at every phase.
        """
        count, batch, n1 = a.shape
        t = g["t"]
        steps = t.numel()
        w2, b2 = weights["hidden"][0]
        n2 = w2.shape[-1]
        slope = weights["slope"].unsqueeze(1).expand_as(a)  # (R, B, N1)
        bias = weights["b_first"].expand_as(a)
        # as decode() forms it, at both ends of the grid: (R, B, 2, N1)
        ends = (a.unsqueeze(2) + g["ends"].view(1, 1, 2, 1) * slope.unsqueeze(2)) + bias.unsqueeze(2)
        positive = ends > 0
        always = positive.all(dim=2)
        # A NaN stays NaN through the ReLU, as in decode(): such a unit goes with the switching ones.
        partial = (positive.any(dim=2) | ends.isnan().any(dim=2)) & ~always
        c = a + bias
        # Units active over the whole grid: a constant and a slope in t, one product for both.
        whole = torch.bmm(torch.cat([torch.where(always, c, 0.0), torch.where(always, slope, 0.0)], dim=1), w2)
        z = torch.addcmul(
            (whole[:, :batch] + b2).unsqueeze(2), g["t"].view(1, 1, -1, 1), whole[:, batch:].unsqueeze(2), out=work["z"]
        )  # (R, B, T, N2)
        width = int(partial.sum(dim=-1).max())
        if width:
            # Each latent's switching units first (stable: in unit order); the rest of the width is padding,
            # given zero weight, bias and slope so that it adds exactly nothing.
            order = torch.argsort((~partial).to(torch.int8), dim=-1, stable=True)[..., :width]  # (R, B, S)
            parts = torch.stack([a, slope, bias, partial.to(a.dtype)]).gather(
                -1, order.unsqueeze(0).expand(4, -1, -1, -1)
            )
            a_s, w_s, b_s = torch.where(parts[3] > 0, parts[:3], 0.0).unsqueeze(3)  # (R, B, 1, S) each
            h = work["h"][: count * batch * steps * width].view(count, batch, steps, width)
            torch.add(torch.mul(g["t"].view(1, 1, -1, 1), w_s, out=h).add_(a_s), b_s, out=h).relu_()
            rows = torch.gather(
                w2,
                1,
                order.reshape(count, batch * width, 1).expand(-1, -1, n2),
                out=work["rows"][: count * batch * width * n2].view(count, batch * width, n2),
            )
            out = work[0].view(count * batch, steps, n2)
            z = torch.baddbmm(
                z.reshape(count * batch, steps, n2),
                h.view(count * batch, steps, width),
                rows.view(count * batch, width, n2),
                out=out,
            )
        return torch.relu_(z.reshape(count, batch * steps, n2))
