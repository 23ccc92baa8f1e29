"""DecoderStack: every robot's decoder of a CorrespondenceNetwork stacked for fast inference.

It must change together with CorrespondenceNetwork.decode (model/network.py), whose sums it gives to
float rounding: test/model/test_inference.py checks one against the other.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, TypeVar

import torch
from torch import nn
from torch.nn import functional as F

from corr_transfer.model.network_layers import MIN_STD, phase_bumps, phase_encoding

if TYPE_CHECKING:
    from corr_transfer.model.network import CorrespondenceNetwork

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
