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


def parse_names(text: str, what: str = "--source") -> list[str]:
    """'a' or 'a,b' -> robot names, in the given order; ValueError for an empty name or one given twice."""
    names = [n.strip() for n in text.split(",")]
    if not text.strip() or not all(names):
        raise ValueError(f"{what} must be robot names, comma-separated, got '{text}'")
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise ValueError(f"{what}: robot {', '.join(repr(n) for n in twice)} given twice")
    return names


def parse_weights(text: str | None, what: str = "--weights") -> dict[str, float] | None:
    """'a=0.7,b=0.3' -> {robot: weight}; None or '' -> None (the default shares). Each weight must be a
    finite, positive number (ValueError naming `what` otherwise); which robots they name is for
    correspondence.check_weights to judge."""
    if text is None or not text.strip():
        return None
    weights: dict[str, float] = {}
    for item in text.split(","):
        name, sep, value = (part.strip() for part in item.partition("="))
        try:
            weight = float(value) if sep and name else None
        except ValueError:
            weight = None
        if weight is None:
            raise ValueError(f"{what} must be NAME=WEIGHT pairs, comma-separated (e.g. a=0.7,b=0.3), got '{text}'")
        if name in weights:
            raise ValueError(f"{what}: robot '{name}' given twice")
        if not (np.isfinite(weight) and weight > 0):
            raise ValueError(f"{what}: the weight of '{name}' must be a positive number, got {value}")
        weights[name] = weight
    return weights
