"""The linear-Gaussian head's trajectory bases and the least-squares fit of demonstrations in them
(model/linear_gaussian.py, model/head_extend.py)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from corr_transfer.model.errors import HeadError

GRID_SIZE = 128  # phases each demonstration is resampled on (the training's default grid)
BASES = ("hat", "bumps")
BUMPS = 24  # normalised phase bumps of the "bumps" basis


def basis_matrix(kind: str, phases: np.ndarray, grid_size: int = GRID_SIZE, bumps: int = BUMPS) -> np.ndarray:
    """(n, B) basis values at `phases` (clipped into [0, 1]).

    "hat": linear interpolation weights on the grid (B = grid_size). "bumps": Gaussian bumps at evenly
    spaced centres, width one spacing, normalised to sum to 1 at every phase (B = bumps).
    """
    t = np.clip(np.asarray(phases, dtype=np.float64), 0.0, 1.0)
    if kind == "hat":
        position = t * (grid_size - 1)
        lower = np.minimum(np.floor(position).astype(int), grid_size - 2)
        frac = position - lower
        out = np.zeros((len(t), grid_size))
        rows = np.arange(len(t))
        out[rows, lower] = 1.0 - frac
        out[rows, lower + 1] += frac
        return out
    if kind == "bumps":
        centres = np.linspace(0.0, 1.0, bumps)
        width = 1.0 / (bumps - 1)
        values = np.exp(-0.5 * ((t[:, None] - centres[None, :]) / width) ** 2)
        return values / values.sum(axis=1, keepdims=True)
    raise HeadError(f"unknown basis '{kind}' (choose from {', '.join(BASES)})")


def unit_scales(states: np.ndarray) -> np.ndarray:
    """(D,) each dimension's std over all samples of (N, G, D) states, at least 1e-6 (a constant dimension)."""
    return np.maximum(states.reshape(-1, states.shape[-1]).std(axis=0), 1e-6)


def basis_fit(
    kind: str, scaled: Mapping[str, np.ndarray], names: Sequence[str], grid: np.ndarray, grid_size: int
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Every demonstration's weights (N, P) in basis `kind` by least squares, and each robot's residual
    variance per dimension (D,) over demonstrations and phases."""
    basis = basis_matrix(kind, grid, grid_size)
    if kind == "hat":  # the grid itself: exact
        solve = np.eye(grid_size)
    else:
        gram = basis.T @ basis
        solve = np.linalg.solve(gram + 1e-9 * np.trace(gram) / len(gram) * np.eye(len(gram)), basis.T)
    blocks, residual = [], {}
    for name in names:
        x = scaled[name]  # (N, G, D)
        w = np.einsum("bg,ngd->ndb", solve, x)  # (N, D, B)
        fitted = np.einsum("gb,ndb->ngd", basis, w)
        residual[name] = ((x - fitted) ** 2).mean(axis=(0, 1)) if kind != "hat" else np.zeros(x.shape[-1])
        blocks.append(w.reshape(len(x), -1))
    return np.concatenate(blocks, axis=1), residual
