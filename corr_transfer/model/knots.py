"""Decoding at a few knot phases and interpolating between them: the fast path of inference.

A decoder's cost is one forward pass per phase asked for, while the trajectory it gives is a smooth
function of the phase (piecewise linear through ReLUs, with many small kinks). Decoding at K evenly
spaced knots and passing a natural cubic spline through them gives any number of points for the
price of K, plus one (T x K) by (K x D) product. The spline is linear in the knot values, so it is
kept as that (T x K) matrix, made once per grid. A trajectory controller interpolates between the
published points in the same way, so the points between knots carry little that the knots do not.
"""

from __future__ import annotations

import numpy as np

MIN_KNOTS = 4  # a natural cubic spline through fewer is close to a straight line
# A count to ask for (transfer_node's decode_knots): on a trained model the spline stays within a few
# percent of the predicted std of the exact decode (benchmarks/bench_inference.py prints it;
# test/model/test_knots.py holds it under 10 %) for a third of the decoders' work at 100 points.
RECOMMENDED_KNOTS = 32


def knot_phases(phases: np.ndarray, knots: int) -> np.ndarray:
    """`knots` evenly spaced phases from the grid's first to its last (the grid may be unsorted)."""
    return np.linspace(float(np.min(phases)), float(np.max(phases)), knots)


def spline_matrix(knots: np.ndarray, phases: np.ndarray) -> np.ndarray:
    """(T, K) matrix S such that S @ y is the natural cubic spline through (knots, y) at `phases`.

    `knots` are evenly spaced and increasing; phases outside them are clamped to the ends.
    """
    k = len(knots)
    if k < 2:
        raise ValueError(f"a spline needs at least 2 knots, got {k}")
    h = float(knots[1] - knots[0])
    if not h > 0:
        raise ValueError("knots must be increasing")
    # Second derivatives M at the knots: M = 0 at both ends (natural), and inside
    # M[i-1] + 4 M[i] + M[i+1] = 6 (y[i-1] - 2 y[i] + y[i+1]) / h^2, so M = C @ y.
    second = np.zeros((k, k))
    if k > 2:
        inner = k - 2
        tridiagonal = 4.0 * np.eye(inner) + np.eye(inner, k=1) + np.eye(inner, k=-1)
        differences = np.zeros((inner, k))
        for i in range(inner):
            differences[i, i : i + 3] = (1.0, -2.0, 1.0)
        second[1:-1] = np.linalg.solve(tridiagonal, 6.0 / h**2 * differences)
    t = np.clip(np.asarray(phases, dtype=np.float64), knots[0], knots[-1])
    i = np.minimum(((t - knots[0]) / h).astype(int), k - 2)  # the interval each phase falls in
    b = (t - knots[i]) / h
    a = 1.0 - b
    rows = np.arange(len(t))
    matrix = (h**2 / 6.0) * (((a**3 - a)[:, None] * second[i]) + ((b**3 - b)[:, None] * second[i + 1]))
    matrix[rows, i] += a
    matrix[rows, i + 1] += b
    return matrix
