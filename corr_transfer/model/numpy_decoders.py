"""The decoders' side of the numpy inference (model/numpy_inference.py): several robots' decoders stacked
along a first axis, so that each layer is one numpy call for all of them, and what a phase grid alone
decides, kept per grid.

At these sizes a numpy call costs a few microseconds besides its arithmetic, and a robot's decode is some
thirty of them: stacked, the robots share every call (as network.DecoderStack does in torch). Robots whose
decoders differ in shape (a model grown by extend with other layers) go in stacks of their own.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from corr_transfer.model.network import MIN_STD

Layer = tuple[np.ndarray, np.ndarray]  # (in, out) weight and (out,) bias, float32, contiguous

_zeros = np.zeros(0, dtype=np.float32)  # read-only zeros for relu, grown as needed


def relu(x: np.ndarray) -> np.ndarray:
    """x = max(x, 0) in place, NaN staying NaN. Taken against an array of zeros: numpy's vectorised loop
    needs two arrays, and against the scalar 0 it runs four to seven times slower."""
    global _zeros
    if _zeros.size < x.size:
        zeros = np.zeros(max(x.size, 2 * _zeros.size), dtype=np.float32)
        zeros.flags.writeable = False
        _zeros = zeros
    return np.maximum(x, _zeros[: x.size].reshape(x.shape), out=x)


def mlp(x: np.ndarray, layers: Sequence[Layer]) -> np.ndarray:
    """x through `layers`, a ReLU after each (stacked weights (R, in, out) and biases (R, 1, out) as well)."""
    for w, b in layers:
        x = np.matmul(x, w)
        x += b
        relu(x)
    return x


def bumps(phases: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """network.phase_bumps: (..., K) normalised Gaussian bumps at `centres` (torch's linspace)."""
    b = np.exp(np.float32(-0.5) * np.square((phases[..., None] - centres) * np.float32(len(centres) - 1)))
    return b / b.sum(axis=-1, keepdims=True)


def phase_encoding(phases: np.ndarray, frequencies: int) -> np.ndarray:
    """network.phase_encoding: (T, 1 + 2F), the phase, then sin and cos of pi 2^k phase."""
    t = phases[:, None]
    if frequencies == 0:
        return t
    angles = t * (math.pi * 2.0 ** np.arange(frequencies, dtype=np.float32))
    return np.concatenate([t, np.sin(angles), np.cos(angles)], axis=-1)


@dataclass(frozen=True)
class Decoder:
    w_latent: np.ndarray  # (H, N1): the first layer's latent columns
    w_phase: np.ndarray  # (P, N1): its phase-feature columns
    b_first: np.ndarray  # (N1,)
    hidden: list[Layer]  # the hidden layers after the first, ReLU after each
    last: Layer  # (N, 2 D), (2 D,): D means, then D raw stds
    paths: np.ndarray | None  # (H, K D): the linear path's matrices side by side, as decode() forms them
    size: int  # D

    def shape(self) -> tuple:
        """What decoders must share to be stacked (the output layer's width aside)."""
        return self.w_latent.shape, self.w_phase.shape, tuple(w.shape for w, _ in self.hidden), self.last[0].shape[0]


class Grid:
    """What depends on one phase grid alone: its float32 phases, its lowest and highest, the linear paths'
    bumps, and per stack of decoders the first layer's phase part at every phase (made on first use)."""

    def __init__(self, phases: np.ndarray, phase_features: int, centres: np.ndarray | None) -> None:
        self.t = np.ascontiguousarray(phases, dtype=np.float32)
        self.ends = np.array([self.t.min(), self.t.max()]).reshape(2, 1, 1, 1) if self.t.size else None
        self.encoded = phase_encoding(self.t, phase_features) if phase_features else None
        self.bumps = bumps(self.t, centres) if centres is not None else None
        self.kept: dict[tuple, np.ndarray] = {}

    def timed(self, decoder: Decoder) -> np.ndarray:
        """(T, N1): the first layer's phase part, formed as decode() forms it."""
        if self.encoded is None:
            return self.t[:, None] * decoder.w_phase[0]
        return self.encoded @ decoder.w_phase


class DecoderStack:
    """The decoders of some robots, of one shape, stacked: what NumpyNetwork.decode runs for them."""

    def __init__(self, robots: tuple[int, ...], decoders: Sequence[Decoder]) -> None:
        self.robots = robots  # the robots' indices: what the grids keep this stack's arrays under
        self.decoders = list(decoders)
        self.sizes = [d.size for d in decoders]
        self.n1 = decoders[0].w_latent.shape[1]
        self.w_latent = np.ascontiguousarray(np.concatenate([d.w_latent for d in decoders], axis=1))  # (H, R N1)
        self.b_first = np.stack([d.b_first for d in decoders])[:, None, :]  # (R, 1, N1)
        self.slope = np.stack([d.w_phase[0] for d in decoders])[:, None, :]  # (R, 1, N1): the phase's column
        self.hidden = [
            (np.stack([d.hidden[i][0] for d in decoders]), np.stack([d.hidden[i][1] for d in decoders])[:, None, :])
            for i in range(len(decoders[0].hidden))
        ]
        if self.hidden:  # the second layer's rows of every robot, then a zero row for padding; its weights a view
            w2, b2 = self.hidden[0]
            self.second_rows = np.concatenate([w2.reshape(-1, w2.shape[2]), np.zeros((1, w2.shape[2]), np.float32)])
            self.hidden[0] = (self.second_rows[:-1].reshape(w2.shape), b2)
        width = 2 * max(self.sizes)  # output layers padded to the widest with zero columns
        n = decoders[0].last[0].shape[0]
        self.w_last = np.zeros((len(decoders), n, width), dtype=np.float32)
        self.b_last = np.zeros((len(decoders), 1, width), dtype=np.float32)
        for r, d in enumerate(decoders):
            self.w_last[r, :, : 2 * d.size], self.b_last[r, 0, : 2 * d.size] = d.last

    def decode(self, latent: np.ndarray, grid: Grid, switching: bool) -> list[tuple[np.ndarray, np.ndarray]]:
        """(mean, std) (B, T, D_r) for each decoder, from latents (B, H) on `grid`; the second layer over
        the switching units (switching_second_layer) when `switching`."""
        count, batch, steps = len(self.decoders), latent.shape[0], grid.t.size
        a = (latent @ self.w_latent).reshape(batch, count, self.n1).transpose(1, 0, 2)  # (R, B, N1)
        hidden = self.hidden
        if switching and hidden:
            x = self.switching_second_layer(a, grid)
            hidden = hidden[1:]
        else:
            h = a[:, :, None, :] + self._timed(grid)  # (R, B, T, N1)
            x = relu(h).reshape(count, batch * steps, self.n1)
        x = np.matmul(mlp(x, hidden), self.w_last)
        x += self.b_last
        out = x.reshape(count, batch, steps, -1)
        spread = np.logaddexp(np.float32(0.0), out)  # softplus, as F.softplus gives it (of the means too: one call)
        spread += np.float32(MIN_STD)
        decoded = []
        for r, (decoder, d) in enumerate(zip(self.decoders, self.sizes)):
            mean, std = out[r, ..., :d], spread[r, ..., d : 2 * d]
            if decoder.paths is not None and grid.bumps is not None:  # sum_k b_k(t) A_k L: the latent through every A_k
                per_bump = (latent @ decoder.paths).reshape(batch, -1, d)  # (B, K, D)
                mean = mean + np.matmul(grid.bumps, per_bump)
            decoded.append((mean, std))
        return decoded

    def _timed(self, grid: Grid) -> np.ndarray:
        """(R, 1, T, N1): every decoder's first-layer phase part plus its bias, kept per grid."""
        kept = grid.kept.get((self.robots, "timed"))
        if kept is None:
            kept = np.stack([grid.timed(d) for d in self.decoders])[:, None] + self.b_first[:, None]
            kept = grid.kept.setdefault((self.robots, "timed"), kept)
        return kept

    def _timed_rows(self, grid: Grid) -> np.ndarray:
        """(R N1 + 1, T): every decoder's first-layer phase part, a unit a row, and a row of zeros, kept per grid."""
        kept = grid.kept.get((self.robots, "rows"))
        if kept is None:
            rows = [np.ascontiguousarray(grid.timed(d).T) for d in self.decoders]
            kept = np.concatenate([*rows, np.zeros((1, grid.t.size), dtype=np.float32)])
            kept = grid.kept.setdefault((self.robots, "rows"), kept)
        return kept

    def switching_second_layer(self, a: np.ndarray, grid: Grid) -> np.ndarray:
        """ReLU(second layer) at every phase (R, B T, N2), the first layer's units split by what they do on the grid.

        Unit i's pre-activation (a_i + t w_i) + b_i, rounded as decode() rounds it, is monotone in t: positive
        at the grid's lowest and highest phase, it is positive at every one, and its part of the second layer
        is a constant plus a slope in t; positive at neither, it adds nothing. Only the units that switch for
        some latent of the batch (or are NaN) go through the product at every phase, beside two rows of 1 and
        t whose weights are the constant and the slope of the rest: one product per decoder in all, the
        decoders' switching units padded to the most with rows of zeros.
        """
        (w2, b2), t = self.hidden[0], grid.t
        count, batch, n1 = a.shape
        ends = (a + grid.ends * self.slope) + self.b_first  # (2, R, B, N1): at the lowest and the highest phase
        up = ends > 0
        always = up.all(axis=0)
        switching = up.any(axis=0) ^ always
        if np.isnan(ends.sum()):  # a NaN stays NaN through the ReLU, as in decode(): it goes with the switching
            switching |= np.isnan(ends).any(axis=0)
        if batch > 1:  # a unit switching for any latent goes through the product for all: exact either way
            switching[:] = switching.any(axis=1, keepdims=True)
            always &= ~switching
        robot, unit = np.nonzero(switching[:, 0])  # by robot, then unit
        counts = np.bincount(robot, minlength=count)
        n = int(counts.max())
        # Each decoder's switching units as rows of the stacked first layer, padded with its last row (of
        # zeros), and two more for the rows of 1 and t, written below.
        index = np.full((count, n + 2), count * n1, dtype=np.intp)
        index[robot, np.arange(robot.size) - (np.cumsum(counts) - counts)[robot]] = robot * n1 + unit
        c = a + self.b_first  # (R, B, N1)
        offsets = np.concatenate([c.transpose(1, 0, 2).reshape(batch, -1), np.full((batch, 1), -np.inf, np.float32)], 1)
        # rows: the units' activations (padding: 0 - inf), then 1, then t
        h = np.take(self._timed_rows(grid), index, axis=0)[:, None] + offsets[:, index].transpose(1, 0, 2)[..., None]
        relu(h)
        h[:, :, n] = 1.0
        h[:, :, n + 1] = t
        w = np.take(self.second_rows, index, axis=0)  # (R, n + 2, N2)
        if batch > 1:
            w = np.repeat(w[:, None], batch, axis=1)
        w = w.reshape(count, batch, n + 2, -1)
        rest = np.concatenate([np.where(always, c, 0.0), np.where(always, self.slope, 0.0)], axis=1)  # (R, 2B, N1)
        # one matrix-vector product a row: OpenBLAS takes longer over one product of a few rows
        constant_rate = np.matmul(rest[:, :, None, :], w2[:, None])[:, :, 0]  # (R, 2B, N2)
        w[:, :, n] = constant_rate[:, :batch] + b2
        w[:, :, n + 1] = constant_rate[:, batch:]
        z = np.matmul(h.reshape(count * batch, n + 2, -1).transpose(0, 2, 1), w.reshape(count * batch, n + 2, -1))
        return relu(z).reshape(count, batch * t.size, -1)
