"""The classical baseline: one probabilistic movement primitive over all robots' states.

Every robot's normalised state dimensions are stacked into one trajectory on a
shared phase axis, and a ProMP (movement_primitives) learns the Gaussian over its
basis weights from the paired demonstrations. Transfer conditions that Gaussian
on the source robot's observations: at each observed phase the source's
dimensions get a small observation noise, every other robot's an effectively
infinite one, so only what was seen constrains the weights.

Its observation noise and the ridge on the weights' covariance decide how far it
trusts a few observations against what a dozen demonstrations can say of the
weights; fixed small values make it near-interpolating. Left unset, both are
chosen by leave-one-demonstration-out on the training demonstrations (every robot
the source in turn, at the paper's four phases), so the baseline a model is
compared with is a tuned one. Each fold is the whole fit again without one
demonstration (normaliser, weights, prior), and conditioning is closed form.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence

import numpy as np
from movement_primitives.promp import ProMP

from corr_transfer.data.demonstration import Demonstration
from corr_transfer.data.states import align_turns
from corr_transfer.data.trajectory import GeneratedTrajectory
from corr_transfer.model.correspondence import generate_trajectories
from corr_transfer.model.normalization import Normalizer
from corr_transfer.robots import RobotSet

_UNSEEN = 1e8  # observation variance of dimensions that were not observed
# Leave-one-out grids, in normalised units: the observation noise variance, and the ridge added to the
# weights' covariance (whose diagonal is about 1 where the demonstrations differ).
OBSERVATION_NOISES = tuple(float(v) for v in np.logspace(-6, 0, 13))
WEIGHT_RIDGES = tuple(float(v) for v in np.logspace(-8, 0, 9))
TUNING_PHASES = np.array([0, 29, 59, 127]) / 127.0  # the paper's 4 observations of a 128-step sample
# With fewer than 3 demonstrations no fold has a covariance to score: these fixed values are used.
FALLBACK_NOISE, FALLBACK_RIDGE = 1e-3, 1e-4
WEIGHTS_LAMBDA = 1e-12  # ProMP.weights' own regularisation of its least squares


def _at_phases(trajectory: Callable[[np.ndarray], np.ndarray], phases: np.ndarray) -> np.ndarray:
    """A ProMP trajectory method at `phases` (clipped to [0, 1]).

    movement_primitives divides a sequence of times by its largest, in place: asked at phases that end
    before 1 it answers at phases stretched to end at 1, and rescales the caller's array. A phase 1
    appended (and its row dropped) makes the largest 1, on a copy.
    """
    return trajectory(np.append(np.clip(np.asarray(phases, dtype=np.float64), 0.0, 1.0), 1.0))[:-1]


def basis(n_weights: int, phases: np.ndarray) -> np.ndarray:
    """(n, n_weights) the ProMP's normalised basis functions at `phases`, from movement_primitives."""
    columns = []
    for k in range(n_weights):
        promp = ProMP(1, n_weights)
        promp.from_weight_distribution(np.eye(n_weights)[k], np.zeros((n_weights, n_weights)))
        columns.append(_at_phases(promp.mean_trajectory, phases)[:, 0])
    return np.stack(columns, axis=1)


class JointProMP:
    """One ProMP over every robot's stacked, normalised states; conditioning on a source predicts the others.

    `observation_noise` and `weight_ridge` (normalised units) are used as given; None (the default)
    chooses each by leave-one-demonstration-out on the demonstrations `fit` gets (see the module's
    docstring; `tuning_phases`: where each fold's source is observed). After `fit`, both attributes
    hold the values in use, and `loo_scores` the grid's mean squared errors (ridges x noises).
    """

    def __init__(
        self,
        robots: RobotSet,
        n_weights: int = 12,
        observation_noise: float | None = None,
        weight_ridge: float | None = None,
        grid_size: int = 100,
        tuning_phases: np.ndarray = TUNING_PHASES,
    ):
        for label, value in (("observation_noise", observation_noise), ("weight_ridge", weight_ridge)):
            if value is not None and not (np.isfinite(value) and value > 0):
                raise ValueError(f"{label} must be a positive number or None (chosen by leave-one-out), got {value}")
        self.robots = robots
        self.n_weights = n_weights
        self.requested = (observation_noise, weight_ridge)
        self.observation_noise = observation_noise
        self.weight_ridge = weight_ridge
        self.grid = np.linspace(0.0, 1.0, grid_size)
        self.tuning_phases = np.asarray(tuning_phases, dtype=np.float64)
        sizes = [r.state_size for r in robots]
        self.slices = dict(
            zip(robots.names, (slice(a, b) for a, b in zip(np.cumsum([0] + sizes[:-1]), np.cumsum(sizes))))
        )
        self.n_dims = int(sum(sizes))
        self.normalizers: list[Normalizer] = []
        self.promp: ProMP | None = None
        self.durations: dict[str, float] = {}
        self.loo_scores: np.ndarray | None = None
        self._solver: np.ndarray | None = None  # (n_weights, G) grid values -> one dimension's weights

    def _weights(self, per_robot: Sequence[np.ndarray]) -> tuple[list[Normalizer], np.ndarray]:
        """The normalisers fitted on raw (N, G, D_r) trajectories on the grid, and each demonstration's (N, P)
        weights: movement_primitives' least squares (ProMP.weights), one dimension at a time, as its basis
        matrix is block diagonal (the same solution, without a pseudo-inverse of the whole block matrix)."""
        normalizers = [Normalizer.fit(x) for x in per_robot]
        stacked = np.concatenate([nm.normalize(x) for nm, x in zip(normalizers, per_robot)], axis=2)
        if self._solver is None:
            b = basis(self.n_weights, self.grid)
            self._solver = np.linalg.pinv(b.T @ b + WEIGHTS_LAMBDA * np.eye(self.n_weights)) @ b.T
        return normalizers, np.einsum("wg,ngd->ndw", self._solver, stacked).reshape(len(stacked), -1)

    def fit(self, demos: Sequence[Demonstration]) -> JointProMP:
        if not demos:
            raise ValueError("need at least one training demonstration")
        names = self.robots.names
        self.durations = {n: float(np.mean([d.trajectories[n].duration for d in demos])) for n in names}
        per_robot = [np.stack([d.trajectories[n].at_phases(self.grid) for d in demos]) for n in names]
        self.normalizers, weights = self._weights(per_robot)
        noise, ridge = self.requested
        if len(demos) < 3:
            noise, ridge = noise or FALLBACK_NOISE, ridge or FALLBACK_RIDGE
        elif noise is None or ridge is None:
            noises = OBSERVATION_NOISES if noise is None else (noise,)
            ridges = WEIGHT_RIDGES if ridge is None else (ridge,)
            self.loo_scores = self.leave_one_out(demos, per_robot, noises, ridges)
            r, k = np.unravel_index(int(np.argmin(self.loo_scores)), self.loo_scores.shape)
            noise, ridge = noises[k], ridges[r]
        self.observation_noise, self.weight_ridge = float(noise), float(ridge)
        mean = weights.mean(axis=0)
        cov = np.cov(weights, rowvar=False) if len(weights) > 1 else np.zeros((len(mean), len(mean)))
        cov += self.weight_ridge * np.eye(len(mean))  # few demonstrations: keep it invertible
        self.promp = ProMP(self.n_dims, self.n_weights)
        self.promp.from_weight_distribution(mean, cov)
        return self

    def leave_one_out(
        self,
        demos: Sequence[Demonstration],
        per_robot: Sequence[np.ndarray],
        noises: Sequence[float],
        ridges: Sequence[float],
    ) -> np.ndarray:
        """(len(ridges), len(noises)) mean squared error of transfers to demonstrations left out in turn.

        Each fold fits the normalisers, weights and prior on the other demonstrations, observes the
        left-out one's source at `tuning_phases` (every robot the source in turn) and predicts every
        other robot on the grid, as `fit` and `predict` would; errors are in units of each dimension's
        std over all the demonstrations, so that every robot counts alike.
        """
        names, count = self.robots.names, len(demos)
        scale = [nm.std for nm in self.normalizers]
        on_grid, observed = basis(self.n_weights, self.grid), basis(self.n_weights, self.tuning_phases)
        errors = np.zeros((len(ridges), len(noises)))
        terms = 0
        for i in range(count):
            rest = np.arange(count) != i
            normalizers, weights = self._weights([x[rest] for x in per_robot])
            mean = weights.mean(axis=0)
            centred = (weights - mean) / np.sqrt(len(weights) - 1)  # the covariance is centred.T @ centred
            for s, source in enumerate(names):
                block = self.slices[source]
                states = self._tuning_states(demos[i], source, normalizers[s])
                # Rows of the observation matrix: each observed phase of each of the source's dimensions.
                rows = np.zeros((states.size, len(mean)))
                for j in range(len(self.tuning_phases)):
                    for d in range(states.shape[1]):
                        column = (block.start + d) * self.n_weights
                        rows[j * states.shape[1] + d, column : column + self.n_weights] = observed[j]
                innovation = states.reshape(-1) - rows @ mean
                targets = [t for t in range(len(names)) if t != s]
                terms += len(targets)
                # The covariance is low rank plus the ridge: its products with the rows never form a P x P matrix.
                seen = centred @ rows.T
                spread_rows, seen_seen, rows_rows = centred.T @ seen, seen.T @ seen, rows @ rows.T
                for r, ridge in enumerate(ridges):
                    gain = spread_rows + ridge * rows.T
                    values, vectors = np.linalg.eigh(seen_seen + ridge * rows_rows)  # one decomposition, every noise
                    solved = vectors @ ((vectors.T @ innovation)[:, None] / (values[:, None] + np.asarray(noises)))
                    posterior = (mean[:, None] + gain @ solved).T.reshape(len(noises), self.n_dims, self.n_weights)
                    for t in targets:
                        normalised = np.einsum("gw,kdw->kgd", on_grid, posterior[:, self.slices[names[t]]])
                        predicted, _ = normalizers[t].generated(normalised, np.zeros((len(self.grid), 1)))
                        errors[r] += (((predicted - per_robot[t][i]) / scale[t]) ** 2).mean(axis=(1, 2))
        return errors / terms

    def _tuning_states(self, demo: Demonstration, robot: str, normalizer: Normalizer) -> np.ndarray:
        """(n, D) `demo`'s normalised states of `robot` at `tuning_phases`, as `predict` would take them."""
        spec = self.robots[robot]
        return normalizer.normalize(
            align_turns(spec, demo.trajectories[robot].at_phases(self.tuning_phases), normalizer.mean)
        )

    def transfer(
        self, source: str, phases: np.ndarray, states: np.ndarray, points: int = 100
    ) -> dict[str, GeneratedTrajectory]:
        return generate_trajectories(self, source, phases, states, points)

    def predict(
        self,
        observations: Mapping[str, tuple[np.ndarray, np.ndarray]],
        phases: np.ndarray,
        robots: Sequence[str] | None = None,
    ) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Mean and std (T, D) of each robot at phases, conditioned on the observations."""
        if self.promp is None or self.observation_noise is None:
            raise RuntimeError("fit the ProMP first")
        promp = self.promp
        for name, (obs_phases, obs_states) in observations.items():
            r = self.robots.index(name)
            sl = self.slices[name]
            # A base's heading on the turn the ProMP was fitted on (data/states.align_turns).
            states = align_turns(self.robots[name], np.asarray(obs_states), self.normalizers[r].mean)
            normalized = self.normalizers[r].normalize(states)
            var = np.full(self.n_dims, _UNSEEN)
            var[sl] = self.observation_noise
            for t, state in zip(obs_phases, normalized):
                y = np.zeros(self.n_dims)
                y[sl] = state
                promp = promp.condition_position(y, np.diag(var), t=float(t), t_max=1.0)
        mean = _at_phases(promp.mean_trajectory, phases)
        std = np.sqrt(np.maximum(_at_phases(promp.var_trajectory, phases), 0.0))
        out = {}
        for name in robots if robots is not None else self.robots.names:
            r = self.robots.index(name)
            sl = self.slices[name]
            out[name] = self.normalizers[r].generated(mean[:, sl], std[:, sl])
        return out
