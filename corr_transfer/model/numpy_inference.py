"""Inference in numpy on the CPU: what the torch network computes for CorrespondenceModel.latents and
decode, from the same weights, to float32 rounding.

A prediction is about a hundred small products and element-wise operations; through torch each costs
its dispatch (microseconds) besides its arithmetic, which at these sizes is of the same order. Numpy
calls cost less, and three shortcuts, each exact in exact arithmetic, cut the arithmetic:

* An encoder's last layer (and its linear path) is affine, and a pooling that is a weighted sum of the
  rows' latents (the mean, the softmax-weighted mean: WEIGHTED_SUMS) commutes with it, so the pooled
  latent is that layer applied once to the pooled inputs of the layer:
  sum_i w_i (x_i W + b) = (sum_i w_i x_i) W + (sum_i w_i) b. A network pooling otherwise stays in torch.
* Without phase features, a decoder's first-layer pre-activation is monotone in the phase, so each unit
  is active over the whole grid, over none of it, or switches inside it; only the switching ones need
  the second layer's product at every phase (network.DecoderStack explains it at length).
* What depends on the phase grid alone (the first layer's phase columns, the linear paths' bumps) is
  computed once per grid and kept.

The robots' decoders are stacked, each layer one call for all of them (model/numpy_decoders.py).

The weights are copied once per network and again after they change (numpy_network says how a change
is noticed).
"""

from __future__ import annotations

import ctypes
import glob
import os
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from operator import attrgetter
from typing import Any

import numpy as np
import torch
from torch import nn

from corr_transfer.model.network import INFERENCE_CACHES, CorrespondenceNetwork, _remember
from corr_transfer.model.numpy_decoders import Decoder, DecoderStack, Grid, Layer, bumps, mlp

CACHE = INFERENCE_CACHES[1]  # the network's attribute holding (parameters, their versions, NumpyNetwork)
# From this many phases the decoders' second layer is computed over switching units only: below it the
# units' bookkeeping (some thirty small operations for the stacked robots) costs more than the product it
# saves (measured on the paper-size decoders, against the product over every unit, call by call in turn:
# at 32 phases the product over every unit was faster, at 64 the switching units').
SWITCHING_FROM = 40
# The aggregations (network.AGGREGATIONS) that pool the rows' latents by a weighted sum: the encoders'
# shortcut is exact for these only.
WEIGHTED_SUMS = ("mean", "weighted")
_VERSION = attrgetter("_version")  # a tensor's count of in-place changes
PADDING_SCORE = -1e9  # as network.encode gives padding rows, so that a robot without rows pools to zero


def _array(tensor: torch.Tensor) -> np.ndarray:
    return np.ascontiguousarray(tensor.detach().cpu().float().numpy().copy())


def _layers(module: nn.Module) -> list[Layer]:
    """Every linear layer of a network.mlp, as (W^T, b): a ReLU follows each but the last."""
    return [(_array(m.weight.T), _array(m.bias)) for m in module.modules() if isinstance(m, nn.Linear)]


@dataclass(frozen=True)
class _Encoder:
    hidden: list[Layer]  # every layer but the last, ReLU after each
    last: Layer  # the last layer's weight stacked over the linear path's (in + K D, H), its bias (H,)
    scorer: list[Layer] | None  # "weighted": the scoring MLP (its last layer gives one score)


class NumpyNetwork:
    """A CorrespondenceNetwork's weights as float32 numpy arrays, and its inference on them."""

    def __init__(self, network: CorrespondenceNetwork) -> None:
        if network.aggregation not in WEIGHTED_SUMS:
            raise ValueError(f"no numpy inference for aggregation '{network.aggregation}' (not a weighted sum)")
        self.weighted = network.aggregation == "weighted"
        self.latent_size = network.latent_size
        self.phase_features = network.phase_features
        k = network.linear_paths
        with torch.no_grad():
            self.centres = _array(torch.linspace(0.0, 1.0, k)) if k else None
            self.encoders = [self._encoder(network, r) for r in range(network.robot_count)]
            self.decoders = [self._decoder(network, r) for r in range(network.robot_count)]
        self.switching_from = SWITCHING_FROM  # tests move it to check both decoder paths on any grid
        self._grids: dict[bytes, Grid] = {}
        self._stacks: dict[tuple[int, ...], list[tuple[list[int], DecoderStack]]] = {}

    def _encoder(self, network: CorrespondenceNetwork, robot: int) -> _Encoder:
        layers = _layers(network.encoder(robot))
        w, b = layers[-1]
        if network.linear_paths:  # the path's (K, D, H) as one (K D, H) block under the last layer's weight
            paths = network.encoder_paths[robot]
            w = np.ascontiguousarray(np.concatenate([w, _array(paths.reshape(-1, paths.shape[-1]))]))
        scorer = _layers(network.scorers[robot]) if self.weighted else None
        return _Encoder(layers[:-1], (w, b), scorer)

    def _decoder(self, network: CorrespondenceNetwork, robot: int) -> Decoder:
        layers = _layers(network.decoder(robot))
        (w, b), n = layers[0], self.latent_size
        paths = None
        if network.linear_paths:
            p = network.decoder_paths[robot]  # (K, H, D)
            paths = _array(p.permute(1, 0, 2).reshape(p.shape[1], -1))
        size = network.state_sizes[robot]
        return Decoder(
            np.ascontiguousarray(w[:n]), np.ascontiguousarray(w[n:]), b, layers[1:-1], layers[-1], paths, size
        )

    # ----------------------------------------------------------------------------------- encoders

    def encode(self, robot: int, rows: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """network.encode: (B, H) pooled latents of rows (B, O, 1 + D) of (t, state), mask (B, O)."""
        with np.errstate(all="ignore"):  # NaN and infinities are results, as through torch, not warnings
            return self._encode(self.encoders[robot], rows, mask)

    def _encode(self, encoder: _Encoder, rows: np.ndarray, mask: np.ndarray) -> np.ndarray:
        batch, width = mask.shape
        real = mask > 0
        dense = bool(real.all())
        packed = rows.reshape(batch * width, -1) if dense else rows[real]  # (N, 1 + D)
        x = mlp(packed, encoder.hidden)
        if self.centres is not None:  # the linear path's inputs, b_k(t) s for each bump k
            weights_t = bumps(packed[:, 0], self.centres)
            features = (weights_t[:, :, None] * packed[:, None, 1:]).reshape(len(packed), -1)
            x = np.concatenate([x, features], axis=1)
        if encoder.scorer is not None:
            scores = mlp(packed, encoder.scorer[:-1]) @ encoder.scorer[-1][0] + encoder.scorer[-1][1]
            padded = np.full((batch, width), PADDING_SCORE, dtype=np.float32)
            padded[real] = scores[:, 0]
            e = np.exp(padded - padded.max(axis=1, keepdims=True))
            weights = e / e.sum(axis=1, keepdims=True) * mask  # (B, O)
        else:
            count = np.maximum(mask.sum(axis=1, keepdims=True), np.float32(1.0))
            weights = mask / count
        if dense:
            inputs = x.reshape(batch, width, -1)
        else:
            inputs = np.zeros((batch, width, x.shape[1]), dtype=np.float32)
            inputs[real] = x
        pooled = np.matmul(weights[:, None, :], inputs)[:, 0]  # (B, in): the last layer's pooled inputs
        w, b = encoder.last
        return pooled @ w + weights.sum(axis=1, keepdims=True) * b

    # ----------------------------------------------------------------------------------- decoders

    def decode(
        self, robots: Sequence[int], latent: np.ndarray, phases: np.ndarray
    ) -> list[tuple[np.ndarray, np.ndarray]]:
        """(mean, std) of shape (B, T, D_r) for each robot index in `robots`, given latents (B, H) and one
        phase grid (T,) shared by the batch: what `network.decode(r, latent, phases)` gives for each."""
        grid = self._grid(phases)
        latent = np.ascontiguousarray(latent, dtype=np.float32)
        # Without phase features each first-layer unit is monotone in the phase (DecoderStack.switching_second_layer)
        switching = self.phase_features == 0 and grid.t.size >= max(1, self.switching_from)
        decoded: list[tuple[np.ndarray, np.ndarray]] = [None] * len(robots)  # type: ignore[list-item]
        with np.errstate(all="ignore"):  # NaN and infinities are results, as through torch, not warnings
            for positions, stack in self._stacked(tuple(robots)):
                for position, result in zip(positions, stack.decode(latent, grid, switching and bool(stack.hidden))):
                    decoded[position] = result
        return decoded

    def _grid(self, phases: np.ndarray) -> Grid:
        key = phases.tobytes()
        grid = self._grids.get(key)
        if grid is None:
            grid = _remember(self._grids, key, Grid(phases, self.phase_features, self.centres))
        return grid

    def _stacked(self, robots: tuple[int, ...]) -> list[tuple[list[int], DecoderStack]]:
        """The robots' decoders stacked by shape, each stack with the robots' positions in `robots`; kept per tuple."""
        kept = self._stacks.get(robots)
        if kept is None:
            shapes: dict[tuple, list[int]] = {}
            for position, r in enumerate(robots):
                shapes.setdefault(self.decoders[r].shape(), []).append(position)
            kept = []
            for positions in shapes.values():
                members = tuple(robots[p] for p in positions)
                kept.append((positions, DecoderStack(members, [self.decoders[r] for r in members])))
            kept = _remember(self._stacks, robots, kept)
        return kept


def numpy_network(network: CorrespondenceNetwork) -> NumpyNetwork | None:
    """The network's NumpyNetwork (None unless its weights are on the CPU and it pools by WEIGHTED_SUMS),
    made on first use and again after a parameter's version changes (load_state_dict, an in-place edit);
    network.train()/eval() and moving the network (to()) drop it. Checking costs a few microseconds a call."""
    cached = network.__dict__.get(CACHE)  # a plain attribute: not a module, not in the state
    params = list(network.parameters()) if cached is None else cached[0]
    if not params or params[0].device.type != "cpu" or network.aggregation not in WEIGHTED_SUMS:
        return None
    match_torch_threads()
    versions = tuple(map(_VERSION, params))
    if cached is None or cached[1] != versions:
        cached = (params, versions, NumpyNetwork(network))
        network.__dict__[CACHE] = cached
    return cached[2]


# --------------------------------------------------------------------------- the products' threads

_threads_lock = threading.Lock()
_threads: dict[str, Any] = {}
SET_THREADS = ("scipy_openblas_set_num_threads64_", "scipy_openblas_set_num_threads", "openblas_set_num_threads")
GET_THREADS = ("scipy_openblas_get_num_threads64_", "scipy_openblas_get_num_threads", "openblas_get_num_threads")


def openblas_function(names: Sequence[str]) -> Any:
    """The first of `names` that numpy's own OpenBLAS exports, as a ctypes function (None if numpy has
    another BLAS, or none of them)."""
    folder = os.path.join(os.path.dirname(os.path.dirname(np.__file__)), "numpy.libs")
    for path in sorted(glob.glob(os.path.join(folder, "*openblas*"))):
        try:
            library = ctypes.CDLL(path)  # already loaded by numpy: the same handle
        except OSError:
            continue
        for name in names:
            function = getattr(library, name, None)
            if function is not None:
                return function
    return None


def match_torch_threads() -> None:
    """Give numpy's matrix products torch's thread count (torch.set_num_threads), so that the numpy path
    runs on as many cores as the torch path would: a node told to use one thread must not take two."""
    count = torch.get_num_threads()
    if _threads.get("count") == count:
        return
    with _threads_lock:
        if "set" not in _threads:
            _threads["set"] = openblas_function(SET_THREADS)
            if _threads["set"] is not None:
                _threads["set"].argtypes = [ctypes.c_int]
        if _threads["set"] is not None:
            _threads["set"](count)
        _threads["count"] = count


def interpolated(
    spline: np.ndarray, decoded: list[tuple[np.ndarray, np.ndarray]]
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Every robot's (mean, std) at the knots (B, K, D) carried to the grid (B, T, D) by `spline` (T, K), as
    correspondence._interpolated does in torch: the means and the stds' logs side by side, one product."""
    with np.errstate(all="ignore"):  # as in decode: NaN and infinities are results
        columns = np.concatenate([part for mean, std in decoded for part in (mean, np.log(std))], axis=-1)  # (B, K, S)
        batch, knots, width = columns.shape
        grid = (spline @ columns.transpose(1, 0, 2).reshape(knots, batch * width)).reshape(-1, batch, width)
        grid = grid.transpose(1, 0, 2)
        out, start = [], 0
        for mean, _ in decoded:
            d = mean.shape[-1]
            out.append((grid[..., start : start + d], np.exp(grid[..., start + d : start + 2 * d])))
            start += 2 * d
    return out
