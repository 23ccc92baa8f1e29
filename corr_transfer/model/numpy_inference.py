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

The weights are copied once per network and again after they change (numpy_network says how a change
is noticed).
"""

from __future__ import annotations

import ctypes
import glob
import math
import os
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from operator import attrgetter
from typing import Any

import numpy as np
import torch
from torch import nn

from corr_transfer.model.network import INFERENCE_CACHES, MIN_STD, CorrespondenceNetwork, _remember

CACHE = INFERENCE_CACHES[1]  # the network's attribute holding (parameters, their versions, NumpyNetwork)
# From this many phases the decoders' second layer is computed over switching units only: below it the
# units' bookkeeping (some thirty small operations per robot) costs more than the product it saves
# (measured on the paper-size decoders, against the product over every unit, call by call in turn).
SWITCHING_FROM = 40
# The aggregations (network.AGGREGATIONS) that pool the rows' latents by a weighted sum: the encoders'
# shortcut is exact for these only.
WEIGHTED_SUMS = ("mean", "weighted")
_VERSION = attrgetter("_version")  # a tensor's count of in-place changes
PADDING_SCORE = -1e9  # as network.encode gives padding rows, so that a robot without rows pools to zero

Layer = tuple[np.ndarray, np.ndarray]  # (in, out) weight and (out,) bias, float32, contiguous


def _array(tensor: torch.Tensor) -> np.ndarray:
    return np.ascontiguousarray(tensor.detach().cpu().float().numpy().copy())


def _layers(module: nn.Module) -> list[Layer]:
    """Every linear layer of a network.mlp, as (W^T, b): a ReLU follows each but the last."""
    return [(_array(m.weight.T), _array(m.bias)) for m in module.modules() if isinstance(m, nn.Linear)]


_zeros = np.zeros(0, dtype=np.float32)  # read-only zeros for _relu, grown as needed


def _relu(x: np.ndarray) -> np.ndarray:
    """x = max(x, 0) in place, NaN staying NaN. Taken against an array of zeros: numpy's vectorised loop
    needs two arrays, and against the scalar 0 it runs four to seven times slower."""
    global _zeros
    if _zeros.size < x.size:
        zeros = np.zeros(max(x.size, 2 * _zeros.size), dtype=np.float32)
        zeros.flags.writeable = False
        _zeros = zeros
    return np.maximum(x, _zeros[: x.size].reshape(x.shape), out=x)


def _mlp(x: np.ndarray, layers: Sequence[Layer]) -> np.ndarray:
    """x through `layers`, a ReLU after each."""
    for w, b in layers:
        x = x @ w
        x += b
        _relu(x)
    return x


def _bumps(phases: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """network.phase_bumps: (..., K) normalised Gaussian bumps at `centres` (torch's linspace)."""
    b = np.exp(np.float32(-0.5) * np.square((phases[..., None] - centres) * np.float32(len(centres) - 1)))
    return b / b.sum(axis=-1, keepdims=True)


def _phase_encoding(phases: np.ndarray, frequencies: int) -> np.ndarray:
    """network.phase_encoding: (T, 1 + 2F), the phase, then sin and cos of pi 2^k phase."""
    t = phases[:, None]
    if frequencies == 0:
        return t
    angles = t * (math.pi * 2.0 ** np.arange(frequencies, dtype=np.float32))
    return np.concatenate([t, np.sin(angles), np.cos(angles)], axis=-1)


@dataclass(frozen=True)
class _Encoder:
    hidden: list[Layer]  # every layer but the last, ReLU after each
    last: Layer  # the last layer's weight stacked over the linear path's (in + K D, H), its bias (H,)
    scorer: list[Layer] | None  # "weighted": the scoring MLP (its last layer gives one score)


@dataclass(frozen=True)
class _Decoder:
    w_latent: np.ndarray  # (H, N1): the first layer's latent columns
    w_phase: np.ndarray  # (P, N1): its phase-feature columns
    b_first: np.ndarray  # (N1,)
    hidden: list[Layer]  # the hidden layers after the first, ReLU after each
    last: Layer  # (N, 2 D), (2 D,): D means, then D raw stds
    paths: np.ndarray | None  # (H, K D): the linear path's matrices side by side, as decode() forms them
    size: int  # D


class _Grid:
    """What depends on one phase grid alone: its float32 phases, its lowest and highest, the linear paths'
    bumps, and per robot the first layer's phase part at every phase (made on first use)."""

    def __init__(self, phases: np.ndarray, network: NumpyNetwork) -> None:
        self.t = np.ascontiguousarray(phases, dtype=np.float32)
        self.ends = np.array([self.t.min(), self.t.max()]).reshape(2, 1, 1) if self.t.size else None
        self.encoded = _phase_encoding(self.t, network.phase_features) if network.phase_features else None
        self.bumps = _bumps(self.t, network.centres) if network.centres is not None else None
        self._timed: dict[tuple[int, bool], np.ndarray] = {}

    def timed(self, robot: int, decoder: _Decoder, transposed: bool = False) -> np.ndarray:
        """(T, N1), or (N1, T) `transposed`: the first layer's phase part, formed as decode() forms it."""
        kept = self._timed.get((robot, transposed))
        if kept is None:
            if self.encoded is None:
                kept = self.t[:, None] * decoder.w_phase[0]
            else:
                kept = self.encoded @ decoder.w_phase
            kept = self._timed.setdefault((robot, transposed), np.ascontiguousarray(kept.T) if transposed else kept)
        return kept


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
        self._grids: dict[bytes, _Grid] = {}

    def _encoder(self, network: CorrespondenceNetwork, robot: int) -> _Encoder:
        layers = _layers(network.encoder(robot))
        w, b = layers[-1]
        if network.linear_paths:  # the path's (K, D, H) as one (K D, H) block under the last layer's weight
            paths = network.encoder_paths[robot]
            w = np.ascontiguousarray(np.concatenate([w, _array(paths.reshape(-1, paths.shape[-1]))]))
        scorer = _layers(network.scorers[robot]) if self.weighted else None
        return _Encoder(layers[:-1], (w, b), scorer)

    def _decoder(self, network: CorrespondenceNetwork, robot: int) -> _Decoder:
        layers = _layers(network.decoder(robot))
        (w, b), n = layers[0], self.latent_size
        paths = None
        if network.linear_paths:
            p = network.decoder_paths[robot]  # (K, H, D)
            paths = _array(p.permute(1, 0, 2).reshape(p.shape[1], -1))
        size = network.state_sizes[robot]
        return _Decoder(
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
        x = _mlp(packed, encoder.hidden)
        if self.centres is not None:  # the linear path's inputs, b_k(t) s for each bump k
            bumps = _bumps(packed[:, 0], self.centres)
            features = (bumps[:, :, None] * packed[:, None, 1:]).reshape(len(packed), -1)
            x = np.concatenate([x, features], axis=1)
        if encoder.scorer is not None:
            scores = _mlp(packed, encoder.scorer[:-1]) @ encoder.scorer[-1][0] + encoder.scorer[-1][1]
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
        with np.errstate(all="ignore"):  # NaN and infinities are results, as through torch, not warnings
            return [self._decode(r, latent, grid) for r in robots]

    def _grid(self, phases: np.ndarray) -> _Grid:
        key = phases.tobytes()
        grid = self._grids.get(key)
        if grid is None:
            grid = _remember(self._grids, key, _Grid(phases, self))
        return grid

    def _decode(self, robot: int, latent: np.ndarray, grid: _Grid) -> tuple[np.ndarray, np.ndarray]:
        decoder = self.decoders[robot]
        batch, steps = latent.shape[0], grid.t.size
        a = latent @ decoder.w_latent  # (B, N1): the latent's part of the first layer, once per sample
        hidden = decoder.hidden
        if self.phase_features == 0 and hidden and steps >= max(1, self.switching_from):
            x = self._switching_second_layer(robot, a, grid)
            hidden = hidden[1:]
        else:
            h = a[:, None, :] + grid.timed(robot, decoder)
            h += decoder.b_first
            x = _relu(h).reshape(batch * steps, -1)
        x = _mlp(x, hidden)
        w, b = decoder.last
        out = (x @ w).reshape(batch, steps, -1)
        out += b
        d = decoder.size
        mean, std = out[..., :d], np.logaddexp(np.float32(0.0), out[..., d:])  # softplus, as F.softplus gives it
        std += np.float32(MIN_STD)
        if decoder.paths is not None and grid.bumps is not None:  # sum_k b_k(t) A_k L, the latent through every A_k
            per_bump = (latent @ decoder.paths).reshape(batch, -1, d)  # (B, K, D)
            mean = mean + np.matmul(grid.bumps, per_bump)
        return mean, std

    def _switching_second_layer(self, robot: int, a: np.ndarray, grid: _Grid) -> np.ndarray:
        """ReLU(second layer) at every phase (B T, N2), the first layer's units split by what they do on the grid.

        Unit i's pre-activation (a_i + t w_i) + b_i, rounded as decode() rounds it, is monotone in t: positive
        at the grid's lowest and highest phase, it is positive at every one, and its part of the second layer
        is a constant plus a slope in t; positive at neither, it adds nothing. Only the units that switch for
        some latent of the batch (or are NaN) go through the product at every phase, beside two rows of 1 and
        t whose weights are the constant and the slope of the rest: one product in all.
        """
        decoder = self.decoders[robot]
        (w2, b2), slope, bias = decoder.hidden[0], decoder.w_phase[0], decoder.b_first
        t = grid.t
        batch, steps = a.shape[0], t.size
        ends = (a + grid.ends * slope) + bias  # (2, B, N1): at the lowest and the highest phase
        up = ends > 0
        always = up.all(axis=0)
        switching = up.any(axis=0) ^ always
        if np.isnan(ends.sum()):  # a NaN stays NaN through the ReLU, as in decode(): it goes with the switching
            switching |= np.isnan(ends).any(axis=0)
        if batch > 1:  # a unit switching for any latent goes through the product for all: exact either way
            switching[:] = switching.any(axis=0)
            always &= ~switching
        units = np.flatnonzero(switching[0])
        n = units.size
        c = a + bias
        h = np.empty((batch, n + 2, steps), dtype=np.float32)  # rows: the units' activations, then 1, then t
        switched = h[:, :n]
        np.take(grid.timed(robot, decoder, transposed=True), units, axis=0, out=switched[0])
        w = np.empty((batch, n + 2, w2.shape[1]), dtype=np.float32)
        np.take(w2, units, axis=0, out=w[0, :n])
        if batch > 1:
            switched[1:] = switched[0]
            w[1:, :n] = w[0, :n]
        switched += c[:, units, None]
        _relu(switched)
        h[:, n] = 1.0
        h[:, n + 1] = t
        constant, rate = np.where(always, c, 0.0), np.where(always, slope, 0.0)
        if batch == 1:  # two matrix-vector products: OpenBLAS takes longer over one product of two rows
            w[0, n], w[0, n + 1] = constant[0] @ w2, rate[0] @ w2
        else:
            w[:, n], w[:, n + 1] = np.split(np.concatenate([constant, rate]) @ w2, 2)
        w[:, n] += b2
        z = np.matmul(h.transpose(0, 2, 1), w)  # (B, T, N2)
        return _relu(z).reshape(batch * steps, -1)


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
