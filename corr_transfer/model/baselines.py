"""Simple predictors a correspondence model must beat, with the model's transfer interface.

Each has `robots`, `durations`, `predict(observations, phases, robots=None)` -> {robot: (mean,
std) (T, D)} and `transfer(source, phases, states, points=100)` -> {robot: GeneratedTrajectory},
so whatever scores a CorrespondenceModel scores these the same way:

- MeanDemonstration ignores what it observes: every robot's mean training demonstration. A model
  no better has not learnt what tells the tasks apart.
- NearestDemonstration copies the training demonstration whose source states, at the observed
  phases, are nearest the observations.
- RidgeRegression maps the source's observed states (at the observed phases, flattened) linearly
  to each target's whole trajectory on a phase grid; its regularisation is chosen by exact
  leave-one-out error over the training demonstrations (never the test tasks). The simplest
  learned baseline: where the correspondence is linear, nothing should beat it by much.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from corr_transfer.data.demonstration import Demonstration
from corr_transfer.data.states import align_turns, unwrap_angles
from corr_transfer.data.trajectory import GeneratedTrajectory
from corr_transfer.model.correspondence import ConditioningError, Observations, generate_trajectories
from corr_transfer.robots import RobotSet

# Ridge penalties tried, relative to the largest squared singular value of the standardised inputs.
RIDGE_PENALTIES = np.logspace(-9, 2, 45)
GRID_SIZE = 128  # phases each target trajectory is regressed on (the training's default grid)


class _Baseline:
    """What the baselines share: durations, the source's observations checked, transfer()."""

    def __init__(self, demos: Sequence[Demonstration], robots: RobotSet) -> None:
        if not demos:
            raise ValueError("need at least one training demonstration")
        self.demos, self.robots = list(demos), robots
        self.durations = {n: float(np.mean([d.trajectories[n].duration for d in demos])) for n in robots.names}

    def _source(self, observations: Mapping[str, Observations]) -> tuple[str, np.ndarray, np.ndarray]:
        if len(observations) != 1:
            raise ConditioningError(f"{type(self).__name__} conditions on one source robot, got {len(observations)}")
        ((name, (phases, states)),) = observations.items()
        if name not in self.robots:
            raise ConditioningError(f"unknown robot '{name}' (robot set has {', '.join(self.robots.names)})")
        phases, states = np.asarray(phases, dtype=np.float64), np.asarray(states, dtype=np.float64)
        size = self.robots[name].state_size
        if phases.ndim != 1 or len(phases) == 0 or states.shape != (len(phases), size):
            raise ConditioningError(
                f"robot '{name}': need phases (n,) and states (n, {size}), got {phases.shape} and {states.shape}"
            )
        return name, phases, states

    def _train_states(self, robot: str, phases: np.ndarray) -> np.ndarray:
        """(N, n, D) every training demonstration's states of `robot` at `phases`, yaw unwrapped."""
        spec = self.robots[robot]
        return np.stack([unwrap_angles(spec, d.trajectories[robot].at_phases(phases)) for d in self.demos])

    def _targets(self, robots: Sequence[str] | None) -> list[str]:
        return list(robots) if robots is not None else self.robots.names

    def predict(
        self, observations: Mapping[str, Observations], phases: np.ndarray, robots: Sequence[str] | None = None
    ) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        raise NotImplementedError

    def transfer(
        self, source: str, phases: np.ndarray, states: np.ndarray, points: int = 100
    ) -> dict[str, GeneratedTrajectory]:
        """Trajectories of every robot but `source`, from observations of `source` alone."""
        return generate_trajectories(self, source, phases, states, points)


class MeanDemonstration(_Baseline):
    """Every robot's mean training demonstration and the spread across them, whatever is observed."""

    def predict(
        self, observations: Mapping[str, Observations], phases: np.ndarray, robots: Sequence[str] | None = None
    ) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        phases = np.asarray(phases, dtype=np.float64)
        out = {}
        for name in self._targets(robots):
            states = self._train_states(name, phases)
            out[name] = (states.mean(axis=0), states.std(axis=0))
        return out


class NearestDemonstration(_Baseline):
    """The training demonstration whose source states at the observed phases are nearest the observations
    (each dimension scaled by its spread over the training demonstrations); std 0."""

    def predict(
        self, observations: Mapping[str, Observations], phases: np.ndarray, robots: Sequence[str] | None = None
    ) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        source, obs_phases, obs_states = self._source(observations)
        train = self._train_states(source, obs_phases)
        states = align_turns(self.robots[source], obs_states, train.mean(axis=0))
        scale = train.reshape(-1, train.shape[-1]).std(axis=0)
        scale = np.where(scale > 0, scale, 1.0)
        nearest = int(np.argmin((((train - states) / scale) ** 2).sum(axis=(1, 2))))
        phases = np.asarray(phases, dtype=np.float64)
        out = {}
        for name in self._targets(robots):
            mean = unwrap_angles(self.robots[name], self.demos[nearest].trajectories[name].at_phases(phases))
            out[name] = (mean, np.zeros_like(mean))
        return out


@dataclass
class RidgeFit:
    """One source (at given observation phases) -> one target ridge regression, fitted."""

    x_mean: np.ndarray  # (F,) input means
    x_scale: np.ndarray  # (F,) input standard deviations (1 where constant)
    y_mean: np.ndarray  # (G * D,) output means
    weights: np.ndarray  # (F, G * D) on standardised inputs
    penalty: float  # the chosen lambda, on the standardised inputs
    loo_rmse: np.ndarray  # (G * D,) leave-one-out root mean squared residual per output at that lambda


def fit_ridge(x: np.ndarray, y: np.ndarray, penalties: np.ndarray = RIDGE_PENALTIES) -> RidgeFit:
    """Ridge regression of y (N, K) on x (N, F) with an unpenalised intercept, lambda by exact
    leave-one-out error (the hat-matrix shortcut e_i / (1 - h_ii), summed over outputs each scaled
    by its spread). Inputs are standardised by the training rows first, so one lambda fits all.
    """
    x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    n = len(x)
    x_mean, y_mean = x.mean(axis=0), y.mean(axis=0)
    x_scale = x.std(axis=0)
    x_scale = np.where(x_scale > 1e-12, x_scale, 1.0)
    xs, yc = (x - x_mean) / x_scale, y - y_mean
    if n < 3:  # no leave-one-out to choose by: the mean of the outputs, as ridge with infinite lambda
        return RidgeFit(x_mean, x_scale, y_mean, np.zeros((x.shape[1], y.shape[1])), np.inf, yc.std(axis=0))
    u, s, vt = np.linalg.svd(xs, full_matrices=False)
    keep = s > 1e-10 * max(s.max(), 1e-300)
    u, s, vt = u[:, keep], s[keep], vt[keep]
    uty = u.T @ yc  # (k, K)
    y_scale = yc.std(axis=0)
    y_scale = np.where(y_scale > 1e-12, y_scale, 1.0)
    best = None
    for rel in penalties:
        lam = float(rel * s.max() ** 2) if len(s) else float(rel)
        shrink = s**2 / (s**2 + lam)  # (k,)
        fitted = u @ (shrink[:, None] * uty)
        hat = 1.0 / n + (u**2 * shrink).sum(axis=1)  # diagonal of the hat matrix, intercept included
        loo = (yc - fitted) / (1.0 - hat)[:, None]
        score = float(((loo / y_scale) ** 2).mean())
        if best is None or score < best[0]:
            best = (score, lam, shrink, loo)
    assert best is not None  # penalties is never empty
    _, lam, shrink, loo = best
    weights = vt.T @ ((shrink / s)[:, None] * uty)
    return RidgeFit(x_mean, x_scale, y_mean, weights, lam, np.sqrt((loo**2).mean(axis=0)))


class RidgeRegression(_Baseline):
    """Source states at the observed phases (flattened) -> each target's trajectory on a phase grid.

    Fitted on the training demonstrations at exactly the phases observed (states interpolated
    there), once per source, set of phases and target, and cached. The std it reports is the
    leave-one-out residual's root mean square at each phase: how far such a prediction missed on
    training demonstrations it had not seen.
    """

    def __init__(
        self,
        demos: Sequence[Demonstration],
        robots: RobotSet,
        grid_size: int = GRID_SIZE,
        penalties: np.ndarray = RIDGE_PENALTIES,
    ) -> None:
        super().__init__(demos, robots)
        self.grid = np.linspace(0.0, 1.0, grid_size)
        self.penalties = np.asarray(penalties, dtype=np.float64)
        self._fits: dict[tuple, RidgeFit] = {}
        self._outputs = {n: self._train_states(n, self.grid) for n in robots.names}  # (N, G, D)

    def fit_for(self, source: str, phases: np.ndarray, target: str) -> RidgeFit:
        """The fit from `source` observed at `phases` to `target` (fitted on first use)."""
        key = (source, target, tuple(np.round(np.asarray(phases, dtype=np.float64), 9)))
        if key not in self._fits:
            x = self._train_states(source, np.asarray(phases, dtype=np.float64))
            y = self._outputs[target]
            self._fits[key] = fit_ridge(x.reshape(len(x), -1), y.reshape(len(y), -1), self.penalties)
        return self._fits[key]

    def predict(
        self, observations: Mapping[str, Observations], phases: np.ndarray, robots: Sequence[str] | None = None
    ) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        source, obs_phases, obs_states = self._source(observations)
        train = self._train_states(source, obs_phases)
        states = align_turns(self.robots[source], obs_states, train.mean(axis=0)).reshape(-1)
        phases = np.asarray(phases, dtype=np.float64)
        out = {}
        for name in self._targets(robots):
            size = self.robots[name].state_size
            if name == source:  # what it saw, interpolated (held at the ends)
                mean = np.stack([np.interp(phases, obs_phases, obs_states[:, d]) for d in range(size)], axis=1)
                out[name] = (mean, np.zeros_like(mean))
                continue
            fit = self.fit_for(source, obs_phases, name)
            grid_mean = (((states - fit.x_mean) / fit.x_scale) @ fit.weights + fit.y_mean).reshape(-1, size)
            grid_std = fit.loo_rmse.reshape(-1, size)
            mean = np.stack([np.interp(phases, self.grid, grid_mean[:, d]) for d in range(size)], axis=1)
            std = np.stack([np.interp(phases, self.grid, grid_std[:, d]) for d in range(size)], axis=1)
            out[name] = (mean, std)
        return out
