"""Choosing which recorded observations to condition on."""

from __future__ import annotations

import numpy as np


def parse_phases(text: str | None) -> np.ndarray | None:
    """'0,0.5,1' -> array of phases in [0, 1]; None or '' -> None (use all)."""
    if text is None or not text.strip():
        return None
    try:
        values = np.array([float(v) for v in text.split(",") if v.strip()])
    except ValueError:
        raise ValueError(f"--times must be comma-separated phases in [0, 1], got '{text}'") from None
    if len(values) == 0 or not np.all(np.isfinite(values)) or values.min() < 0 or values.max() > 1:
        raise ValueError(f"--times must be comma-separated phases in [0, 1], got '{text}'")
    return values


def nearest_indices(phases: np.ndarray, wanted: np.ndarray | None) -> np.ndarray:
    """Indices of the samples nearest each wanted phase (all samples when None), without repeats."""
    if wanted is None:
        return np.arange(len(phases))
    idx = np.abs(np.asarray(phases)[None, :] - np.asarray(wanted)[:, None]).argmin(axis=1)
    return np.unique(idx)
