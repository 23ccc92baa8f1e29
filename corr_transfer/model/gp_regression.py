"""Gaussian-process regression from the observed robots' states to every robot's trajectory.

Where the correspondence is nonlinear (inverse kinematics between arms of different links), a linear
map from what is seen to what is wanted (ridge, the linear-Gaussian head) misses by the curvature. A
GP with a linear plus RBF kernel keeps the linear model's extrapolation and adds a smooth nonlinear
part only where the demonstrations show one. With a dozen demonstrations its hyperparameters are
chosen by exact leave-one-out in closed form, as ridge's penalty is: on training data, never tests.

The inputs are the observed robots' states at the query's observation phases, read from each
training demonstration (its trajectory on the stored phase grid, interpolated), so a GP is fitted
at query time for each set of observed robots and phases, and cached. The model file holds only
the demonstrations' trajectories on the grid (and what the grid misses of their recorded samples):
everything else is refitted from them.

The std is what held-out demonstrations were missed by: the kernel's scale comes from nested
leave-one-out (fit_target), and the grid's own gap to the recorded samples is added, as the
leave-one-out compares grid values only and a near-exact fit would otherwise claim a std of zero.
It also holds what the choice of one setting hides: a dozen demonstrations leave several settings
almost as likely, and far from the demonstrations they extrapolate differently. The settings with the
best leave-one-out likelihood are weighed by it (pseudo-Bayesian model averaging) and the spread of
their means about the chosen one's is added to the variance; the mean stays the chosen setting's.
"""

from __future__ import annotations

import heapq
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from corr_transfer.data.demonstration import Demonstration
from corr_transfer.data.states import align_turns, unwrap_angles
from corr_transfer.data.trajectory import GeneratedTrajectory
from corr_transfer.model.correspondence import ConditioningError, Observations, generate_trajectories
from corr_transfer.robots import RobotSet

GRID_SIZE = 128  # phases each trajectory is stored and regressed on (the training's default grid)
# The hyperparameter grid, on standardised inputs and outputs scaled to unit variance per column. The
# kernel is BIAS + a * linear + (1 - a) * RBF(length) + noise; the leave-one-out mean does not depend
# on the kernel's overall scale, which is set afterwards in closed form (per output column).
LINEAR_SHARES = (0.0, 0.1, 0.3, 0.5, 0.7, 0.9, 1.0)
LENGTH_SCALES = (0.5, 1.0, 2.0, 4.0, 8.0)  # times sqrt(feature count): the typical distance is sqrt(2)
NOISES = tuple(float(v) for v in np.logspace(-8, 1, 19))
# A near-flat prior on the outputs' offset: as ridge's unpenalised intercept, but inside the GP, so
# that leaving a demonstration out re-estimates it too.
BIAS = 10.0
PREFIX = "gp."
# How many of the grid's settings, the most likely by leave-one-out, spread the std (fit_target).
SPREAD_SETTINGS = 20


@dataclass(frozen=True)
class Hyperparameters:
    linear_share: float  # a: the linear kernel's share of the signal variance, the RBF's is 1 - a
    length_scale: float  # RBF length scale, in units of sqrt(feature count) on standardised inputs
    noise: float  # noise variance, relative to the unit signal variance


def kernel_matrix(xa: np.ndarray, xb: np.ndarray, hyper: Hyperparameters) -> np.ndarray:
    """(A, B) BIAS + a x.x'/F + (1 - a) exp(-|x - x'|^2 / (2 l^2 F)) between standardised rows (A, F) and (B, F),
    without the noise (added on the training diagonal by the caller)."""
    features = max(xa.shape[1], 1)
    gram = xa @ xb.T / features
    out = BIAS + hyper.linear_share * gram
    if hyper.linear_share < 1.0:
        sq = (xa**2).sum(axis=1)[:, None] / features + (xb**2).sum(axis=1)[None, :] / features - 2.0 * gram
        out = out + (1.0 - hyper.linear_share) * np.exp(-np.maximum(sq, 0.0) / (2.0 * hyper.length_scale**2))
    return out


def loo_residuals(kernel: np.ndarray, y: np.ndarray, noise: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact leave-one-out of a GP with train kernel (N, N) plus `noise` I on outputs y (N, K): the residuals
    (N, K) y_i - mean_i and the predictive variances (N,) of each row from a GP fitted on the others.

    Closed form (Rasmussen and Williams 2006, sec. 5.4.2): residual_i = [K^-1 y]_i / [K^-1]_ii and
    variance_i = 1 / [K^-1]_ii, with K the kernel plus noise; no refit.
    """
    values, vectors = np.linalg.eigh(kernel)
    inverse = (vectors / (np.maximum(values, 0.0) + noise)) @ vectors.T
    diagonal = np.diag(inverse)
    return (inverse @ y) / diagonal[:, None], 1.0 / diagonal


@dataclass
class TargetFit:
    """One target's GP from one set of features: what predicting needs."""

    hyper: Hyperparameters
    inverse: np.ndarray  # (N, N) (kernel + noise I)^-1
    alpha: np.ndarray  # (N, G * D) inverse @ scaled outputs
    output_mean: np.ndarray  # (G * D,)
    output_scale: np.ndarray  # (G * D,) per-column std of the outputs (1 where constant)
    variance_scale: np.ndarray  # (G * D,) the kernel's scale per column, by leave-one-out likelihood
    loo_mse: float  # mean squared leave-one-out residual over the scaled columns at `hyper`
    # The most likely settings by leave-one-out: (weight, setting, its alpha (N, G * D)); weights sum to 1.
    likely: tuple[tuple[float, Hyperparameters, np.ndarray], ...] = ()

    def spread(self, k_rows: Mapping[Hyperparameters, np.ndarray], mean: np.ndarray) -> np.ndarray:
        """(G * D,) the weighted mean squared distance of the likely settings' means from `mean` (scaled
        units), given each setting's kernel row between the query and the training rows."""
        out = np.zeros_like(mean)
        for weight, hyper, alpha in self.likely:
            out += weight * (k_rows[hyper] @ alpha - mean) ** 2
        return out


@dataclass
class FeatureFit:
    """The training rows for one set of observed robots and phases, and every target's GP on them."""

    sources: tuple[str, ...]
    reference: dict[str, np.ndarray]  # source -> (n, D) the demonstrations' mean states at its phases (yaw turns)
    mean: np.ndarray  # (F,) feature means over the training rows
    scale: np.ndarray  # (F,) feature stds (1 where constant)
    rows: np.ndarray  # (N, F) standardised training features
    targets: dict[str, TargetFit]


def _grid(rows: np.ndarray, y: np.ndarray) -> Iterator[tuple[Hyperparameters, np.ndarray, np.ndarray]]:
    """Every setting of the grid with its (N, N) (kernel + noise I)^-1 and the (N, N) Gram matrix of
    alpha = inverse @ y, made from one eigendecomposition per kernel (the noise only shifts its values)."""
    for share in LINEAR_SHARES:
        for length in LENGTH_SCALES if share < 1.0 else LENGTH_SCALES[:1]:
            values, vectors = np.linalg.eigh(kernel_matrix(rows, rows, Hyperparameters(share, length, 0.0)))
            rotated = vectors.T @ y
            outputs_gram = rotated @ rotated.T
            for noise in NOISES:
                scaled = vectors / (np.maximum(values, 0.0) + noise)
                yield Hyperparameters(share, length, noise), scaled @ vectors.T, scaled @ outputs_gram @ scaled.T


def fit_target(rows: np.ndarray, outputs: np.ndarray) -> TargetFit:
    """The GP from standardised features (N, F) to outputs (N, K), hyperparameters by exact leave-one-out.

    Outputs are centred and each column scaled by its std, so that one set of hyperparameters fits
    every column: the one with the least mean squared leave-one-out residual over the grid.

    The std must say what a new task's prediction misses by, and the chosen setting's own leave-one-out
    residuals are the smallest of hundreds tried, so they understate it. The kernel's scale per column
    is therefore set from nested leave-one-out: each demonstration is predicted by the setting chosen
    (by leave-one-out) on the others, and the scale is the mean of those residuals^2 / variances (the
    maximum of their likelihood). Both levels are closed form: leaving row i out of the inverse is a
    rank-one downdate, so nothing is refitted.
    """
    n, k = outputs.shape
    output_mean = outputs.mean(axis=0)
    spread = outputs.std(axis=0)
    output_scale = np.where(spread > 1e-12 * max(float(spread.max(initial=0.0)), 1e-300), spread, 1.0)
    y = (outputs - output_mean) / output_scale
    off = ~np.eye(n, dtype=bool)  # [i, j]: row j is in the fold that leaves row i out
    best: tuple[float, Hyperparameters] | None = None
    inner_best = np.full(n, np.inf)  # per left-out row: the best score within its fold, and that setting
    inner_choice: list[Hyperparameters | None] = [None] * n
    likely: list[tuple[float, int, Hyperparameters, np.ndarray]] = []  # a min-heap of (log likelihood, ...)
    for order, (hyper, inverse, gram) in enumerate(_grid(rows, y)):
        diagonal = np.diag(inverse)
        score = float((np.diag(gram) / diagonal**2).sum() / (n * k))
        if best is None or score < best[0]:
            best = (score, hyper)
        entry = (_loo_log_likelihood(gram, diagonal, k), order, hyper, inverse)
        if len(likely) < SPREAD_SETTINGS:
            heapq.heappush(likely, entry)
        elif entry[0] > likely[0][0]:
            heapq.heapreplace(likely, entry)
        if n < 3:
            continue
        # The fold without row i: its inverse is inverse - inverse[:, i] inverse[i, :] / inverse[i, i], so
        # row j's residual there is (alpha_j - c[i, j] alpha_i) / inner_diagonal[i, j], with c[i, j] =
        # inverse[j, i] / inverse[i, i]; its squared norm over the columns comes from the Gram matrix alone.
        c = inverse / diagonal[:, None]
        inner_diagonal = np.where(off, diagonal[None, :] - inverse * c, 1.0)
        squared = np.diag(gram)[None, :] - 2.0 * c * gram + c**2 * np.diag(gram)[:, None]
        inner_score = (squared / inner_diagonal**2 * off).sum(axis=1) / ((n - 1) * k)
        for i in np.flatnonzero(inner_score < inner_best):
            inner_best[i], inner_choice[i] = inner_score[i], hyper
    assert best is not None  # the grids are never empty
    score, hyper = best
    residual, variance = np.zeros((n, k)), np.ones(n)
    for chosen in set(inner_choice) if n >= 3 else {hyper}:
        folds = [i for i in range(n) if (inner_choice[i] if n >= 3 else hyper) == chosen]
        assert chosen is not None
        r, v = loo_residuals(kernel_matrix(rows, rows, chosen), y, chosen.noise)
        residual[folds], variance[folds] = r[folds], v[folds]
    variance_scale = (residual**2 / variance[:, None]).mean(axis=0)
    kernel = kernel_matrix(rows, rows, hyper)
    values, vectors = np.linalg.eigh(kernel)
    inverse = (vectors / (np.maximum(values, 0.0) + hyper.noise)) @ vectors.T
    logs = np.array([entry[0] for entry in likely])
    weights = np.exp(logs - logs.max())
    weights /= weights.sum()
    spread = tuple((float(w), h, inv @ y) for w, (_, _, h, inv) in zip(weights, likely))
    return TargetFit(hyper, inverse, inverse @ y, output_mean, output_scale, variance_scale, score, spread)


def _loo_log_likelihood(gram: np.ndarray, diagonal: np.ndarray, columns: int) -> float:
    """The leave-one-out log predictive density of a setting with its scale at its maximum (one scale for
    every column), per trajectory: a demonstration's columns are one draw, not `columns` independent ones.

    Row i's residual over the columns is alpha_i / [K^-1]_ii with variance 1 / [K^-1]_ii times the scale,
    so the squared residuals' sum is gram_ii / [K^-1]_ii^2 and everything comes from the Gram matrix.
    """
    n = len(diagonal)
    scale = max(float((np.diag(gram) / diagonal).sum()) / (n * columns), 1e-300)
    return -0.5 * (float(np.log(2.0 * np.pi * scale / diagonal).sum()) + n)


def interpolation_matrix(grid: np.ndarray, phases: np.ndarray) -> np.ndarray:
    """(n, G) weights that carry values on `grid` to `phases` linearly (held at the ends, as np.interp)."""
    phases = np.clip(np.asarray(phases, dtype=np.float64), grid[0], grid[-1])
    right = np.clip(np.searchsorted(grid, phases, side="right"), 1, len(grid) - 1)
    left = right - 1
    share = (phases - grid[left]) / (grid[right] - grid[left])
    matrix = np.zeros((len(phases), len(grid)))
    rows = np.arange(len(phases))
    matrix[rows, left] = 1.0 - share
    matrix[rows, right] += share
    return matrix


class GaussianProcessTransfer:
    """GP regression from the observed robots' states (at the observed phases) to each robot's trajectory.

    `trajectories`: every robot's (N, G, D) training demonstrations on `grid` (yaw unwrapped);
    `durations`: each robot's mean demonstrated duration, seconds; `grid_variance`: per robot (D,), the
    mean squared gap between the recorded samples and the grid interpolated (added to the predicted
    variance: the leave-one-out sees only grid values; None: zero). Several observed robots: their
    features side by side in one GP. Every asked robot is predicted by the GP, an observed one too
    (a smooth trajectory near its observations, with its std), not its observations interpolated.
    """

    def __init__(
        self,
        robots: RobotSet,
        trajectories: Mapping[str, np.ndarray],
        durations: Mapping[str, float],
        grid: np.ndarray,
        grid_variance: Mapping[str, np.ndarray] | None = None,
    ) -> None:
        grid = np.asarray(grid, dtype=np.float64)
        if grid.ndim != 1 or len(grid) < 2 or not np.all(np.isfinite(grid)) or np.any(np.diff(grid) <= 0):
            raise ValueError(f"the phase grid must be increasing and finite with at least 2 phases, got {grid.shape}")
        if grid[0] != 0.0 or grid[-1] != 1.0:
            raise ValueError(f"the phase grid must run from 0 to 1, got {grid[0]:g} to {grid[-1]:g}")
        names = robots.names
        if set(trajectories) != set(names) or set(durations) != set(names):
            raise ValueError(
                f"need trajectories and durations for exactly the robots {', '.join(names)}, got "
                f"{', '.join(sorted(trajectories))} and {', '.join(sorted(durations))}"
            )
        stored: dict[str, np.ndarray] = {}
        for name in names:
            x = np.asarray(trajectories[name], dtype=np.float64)
            shape = (len(np.asarray(trajectories[names[0]])), len(grid), robots[name].state_size)
            if x.shape != shape or shape[0] < 2:
                raise ValueError(f"robot '{name}': need (N >= 2, {shape[1]}, {shape[2]}) trajectories, got {x.shape}")
            if not np.all(np.isfinite(x)):
                raise ValueError(f"robot '{name}': trajectories hold NaN or infinite values")
            duration = float(durations[name])
            if not (np.isfinite(duration) and duration > 0):
                raise ValueError(f"robot '{name}': duration {duration} is not a positive number of seconds")
            stored[name] = x
        variance: dict[str, np.ndarray] = {}
        for name in names:
            size = robots[name].state_size
            v = np.zeros(size) if grid_variance is None else np.asarray(grid_variance[name], dtype=np.float64)
            if v.shape != (size,) or not np.all(np.isfinite(v)) or np.any(v < 0):
                raise ValueError(f"robot '{name}': the grid variance must be ({size},), finite and >= 0, got {v}")
            variance[name] = v
        self.robots = robots
        self.grid_variance = variance
        self.grid = grid
        self.trajectories = stored
        self.durations = {n: float(durations[n]) for n in names}
        self._fits: dict[tuple, FeatureFit] = {}

    @classmethod
    def from_demonstrations(
        cls, demos: Sequence[Demonstration], robots: RobotSet, grid_size: int = GRID_SIZE
    ) -> GaussianProcessTransfer:
        if len(demos) < 2:
            raise ValueError(f"need at least two training demonstrations, got {len(demos)}")
        if grid_size < 2:
            raise ValueError(f"grid_size must be at least 2, got {grid_size}")
        for d in demos:
            missing = [n for n in robots.names if n not in d.trajectories]
            if missing:
                raise ValueError(f"demonstration '{d.task}' lacks robot(s) {', '.join(missing)}")
        grid = np.linspace(0.0, 1.0, grid_size)
        trajectories = {
            n: np.stack([unwrap_angles(robots[n], d.trajectories[n].at_phases(grid)) for d in demos])
            for n in robots.names
        }
        durations = {n: float(np.mean([d.trajectories[n].duration for d in demos])) for n in robots.names}
        # What the grid misses: a trajectory is scored against its recorded samples, not its grid values.
        variance = {}
        for n in robots.names:
            gaps = []
            for d, on_grid in zip(demos, trajectories[n]):
                traj = d.trajectories[n]
                interpolated = interpolation_matrix(grid, traj.phases) @ on_grid
                gaps.append(align_turns(robots[n], unwrap_angles(robots[n], traj.states), interpolated) - interpolated)
            variance[n] = (np.concatenate(gaps) ** 2).mean(axis=0)
        return cls(robots, trajectories, durations, grid, variance)

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Everything the GP is made of, as flat named arrays (for a safetensors model file)."""
        arrays = {f"{PREFIX}grid": self.grid.copy(), f"{PREFIX}durations": np.array(list(self.durations.values()))}
        arrays.update({f"{PREFIX}trajectory.{n}": x.copy() for n, x in self.trajectories.items()})
        arrays.update({f"{PREFIX}grid_variance.{n}": v.copy() for n, v in self.grid_variance.items()})
        return arrays

    @classmethod
    def from_arrays(cls, robots: RobotSet, arrays: Mapping[str, np.ndarray]) -> GaussianProcessTransfer:
        """The GP that to_arrays gave `arrays`, for `robots` (the robot set it was made with)."""
        keys = [f"{PREFIX}grid", f"{PREFIX}durations", *(f"{PREFIX}trajectory.{n}" for n in robots.names)]
        missing = [k for k in keys if k not in arrays]
        if missing:
            raise ValueError(f"GP arrays lack {', '.join(missing)}")
        durations = np.asarray(arrays[f"{PREFIX}durations"], dtype=np.float64).reshape(-1)
        if len(durations) != len(robots):
            raise ValueError(f"GP arrays hold {len(durations)} durations for {len(robots)} robots")
        return cls(
            robots,
            {n: np.asarray(arrays[f"{PREFIX}trajectory.{n}"]) for n in robots.names},
            dict(zip(robots.names, durations.tolist())),
            np.asarray(arrays[f"{PREFIX}grid"]),
            # Optional: arrays written without it read as a grid that misses nothing.
            {n: arrays.get(f"{PREFIX}grid_variance.{n}", np.zeros(robots[n].state_size)) for n in robots.names},
        )

    def _checked(self, observations: Mapping[str, Observations]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        if not observations:
            raise ConditioningError("no observations to condition on")
        checked = {}
        for name in sorted(observations, key=lambda n: self.robots.index(n) if n in self.robots else -1):
            if name not in self.robots:
                raise ConditioningError(f"unknown robot '{name}' (robot set has {', '.join(self.robots.names)})")
            phases, states = observations[name]
            phases, states = np.asarray(phases, dtype=np.float64), np.asarray(states, dtype=np.float64)
            size = self.robots[name].state_size
            if phases.ndim != 1 or len(phases) == 0 or states.shape != (len(phases), size):
                raise ConditioningError(
                    f"robot '{name}': need phases (n,) and states (n, {size}) with n >= 1, got {phases.shape} and "
                    f"{states.shape}"
                )
            if not (np.all(np.isfinite(phases)) and np.all(np.isfinite(states))):
                raise ConditioningError(f"robot '{name}': observations hold NaN or infinite values")
            checked[name] = (phases, states)
        return checked

    def _features(self, source: str, phases: np.ndarray) -> np.ndarray:
        """(N, n * D) every training demonstration's states of `source` at `phases`, flattened."""
        at = np.einsum("ng,Ngd->Nnd", interpolation_matrix(self.grid, phases), self.trajectories[source])
        return at.reshape(len(at), -1)

    def fit_for(self, observations: Mapping[str, Observations]) -> FeatureFit:
        """The GPs for these observed robots at these phases (the states are not used), fitted on first use."""
        return self._fit(self._checked(observations))

    def _fit(self, checked: Mapping[str, tuple[np.ndarray, np.ndarray]]) -> FeatureFit:
        key = tuple((n, tuple(np.round(p, 9))) for n, (p, _) in checked.items())
        if key not in self._fits:
            blocks, reference = [], {}
            for name, (phases, _) in checked.items():
                block = self._features(name, phases)
                reference[name] = block.mean(axis=0).reshape(len(phases), -1)
                blocks.append(block)
            x = np.concatenate(blocks, axis=1)
            mean, spread = x.mean(axis=0), x.std(axis=0)
            scale = np.where(spread > 1e-12, spread, 1.0)
            rows = (x - mean) / scale
            targets = {n: fit_target(rows, y.reshape(len(y), -1)) for n, y in self.trajectories.items()}
            self._fits[key] = FeatureFit(tuple(checked), reference, mean, scale, rows, targets)
        return self._fits[key]

    def predict(
        self,
        observations: Mapping[str, Observations],
        phases: np.ndarray,
        weights: Mapping[str, float] | None = None,
        robots: Sequence[str] | None = None,
    ) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Every (named) robot's mean and std (T, D) at `phases`, in its own units, from the observations.

        `weights` (a model's blend weights) are checked as a model checks them and otherwise unused:
        the GP conditions on every observed robot's states at once.
        """
        checked = self._checked(observations)
        if weights is not None:
            for name, w in weights.items():
                if name not in checked:
                    raise ConditioningError(f"weight for robot '{name}', which has no observations")
                if not (np.isfinite(w) and w >= 0):
                    raise ConditioningError(f"blend weight {w} for robot '{name}' is not a non-negative number")
        targets = list(robots) if robots is not None else self.robots.names
        unknown = [n for n in targets if n not in self.robots]
        if unknown:
            raise ConditioningError(f"unknown robot '{unknown[0]}' (robot set has {', '.join(self.robots.names)})")
        phases = np.asarray(phases, dtype=np.float64)
        if phases.ndim != 1 or not np.all(np.isfinite(phases)):
            raise ConditioningError(f"need finite phases (T,) to predict at, got shape {phases.shape}")
        fit = self._fit(checked)
        # A base's heading on the turn the demonstrations were recorded on, whichever turn it was read on.
        x = np.concatenate(
            [align_turns(self.robots[n], s, fit.reference[n]).reshape(-1) for n, (_, s) in checked.items()]
        )
        row = ((x - fit.mean) / fit.scale)[None, :]
        carry = interpolation_matrix(self.grid, phases)
        out = {}
        for name in targets:
            t = fit.targets[name]
            k_rows = {h: kernel_matrix(row, fit.rows, h)[0] for h in {t.hyper, *(h for _, h, _ in t.likely)}}
            k = k_rows[t.hyper]
            # The latent variance is a difference of two numbers near the prior's (BIAS + 1), so it is clipped
            # at 0 before the noise is added: the variance is never below the noise, as each row's
            # leave-one-out variance 1 / [K^-1]_ii is not (cancellation had made it 0 for near-exact fits).
            latent = float(kernel_matrix(row, row, t.hyper)[0, 0] - k @ t.inverse @ k)
            variance = max(latent, 0.0) + t.hyper.noise
            size = self.robots[name].state_size
            mean = (t.output_mean + t.output_scale * (k @ t.alpha)).reshape(-1, size)
            fitted = (t.output_scale**2 * t.variance_scale * variance).reshape(-1, size)
            std = np.sqrt(fitted + self.grid_variance[name])
            spread = np.sqrt(t.output_scale**2 * t.spread(k_rows, k @ t.alpha)).reshape(-1, size)
            out[name] = (carry @ mean, np.sqrt((carry @ std) ** 2 + (carry @ spread) ** 2))
        return out

    def transfer(
        self, source: str, phases: np.ndarray, states: np.ndarray, points: int = 100
    ) -> dict[str, GeneratedTrajectory]:
        """Trajectories of every robot but `source`, from observations of `source` alone."""
        return generate_trajectories(self, source, phases, states, points)
