"""The classical baseline: one probabilistic movement primitive over all robots' states.

Every robot's normalised state dimensions are stacked into one trajectory on a
shared phase axis, and a ProMP (movement_primitives) learns the Gaussian over its
basis weights from the paired demonstrations. Transfer conditions that Gaussian
on the source robot's observations: at each observed phase the source's
dimensions get a small observation noise, every other robot's an effectively
infinite one, so only what was seen constrains the weights.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
from movement_primitives.promp import ProMP

from corr_transfer.data.demonstration import Demonstration
from corr_transfer.data.states import align_yaw
from corr_transfer.data.trajectory import GeneratedTrajectory
from corr_transfer.model.correspondence import generate_trajectories
from corr_transfer.model.normalization import Normalizer
from corr_transfer.robots import RobotSet

_UNSEEN = 1e8  # observation variance of dimensions that were not observed


class JointProMP:
    def __init__(
        self,
        robots: RobotSet,
        n_weights: int = 12,
        observation_noise: float = 1e-3,
        weight_ridge: float = 1e-4,
        grid_size: int = 100,
    ):
        self.robots = robots
        self.n_weights = n_weights
        self.observation_noise = observation_noise
        self.weight_ridge = weight_ridge
        self.grid = np.linspace(0.0, 1.0, grid_size)
        sizes = [r.state_size for r in robots]
        self.slices = dict(
            zip(robots.names, (slice(a, b) for a, b in zip(np.cumsum([0] + sizes[:-1]), np.cumsum(sizes))))
        )
        self.n_dims = int(sum(sizes))
        self.normalizers: list[Normalizer] = []
        self.promp: ProMP | None = None
        self.durations: dict[str, float] = {}

    def fit(self, demos: Sequence[Demonstration]) -> JointProMP:
        names = self.robots.names
        self.durations = {n: float(np.mean([d.trajectories[n].duration for d in demos])) for n in names}
        per_robot = [np.stack([d.trajectories[n].at_phases(self.grid) for d in demos]) for n in names]
        self.normalizers = [Normalizer.fit(x) for x in per_robot]
        stacked = np.concatenate([nm.normalize(x) for nm, x in zip(self.normalizers, per_robot)], axis=2)
        base = ProMP(self.n_dims, self.n_weights)
        weights = np.stack([base.weights(self.grid, y) for y in stacked])
        mean = weights.mean(axis=0)
        cov = np.cov(weights, rowvar=False) if len(weights) > 1 else np.zeros((len(mean), len(mean)))
        cov += self.weight_ridge * np.eye(len(mean))  # few demonstrations: keep it invertible
        self.promp = ProMP(self.n_dims, self.n_weights)
        self.promp.from_weight_distribution(mean, cov)
        return self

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
        if self.promp is None:
            raise RuntimeError("fit the ProMP first")
        promp = self.promp
        for name, (obs_phases, obs_states) in observations.items():
            r = self.robots.index(name)
            sl = self.slices[name]
            # A base's heading on the turn the ProMP was fitted on (data/states.align_yaw).
            states = align_yaw(self.robots[name], np.asarray(obs_states), self.normalizers[r].mean)
            normalized = self.normalizers[r].normalize(states)
            var = np.full(self.n_dims, _UNSEEN)
            var[sl] = self.observation_noise
            for t, state in zip(obs_phases, normalized):
                y = np.zeros(self.n_dims)
                y[sl] = state
                promp = promp.condition_position(y, np.diag(var), t=float(t), t_max=1.0)
        phases = np.asarray(phases, dtype=np.float64)
        mean = promp.mean_trajectory(phases)
        std = np.sqrt(np.maximum(promp.var_trajectory(phases), 0.0))
        out = {}
        for name in robots if robots is not None else self.robots.names:
            r = self.robots.index(name)
            sl = self.slices[name]
            out[name] = self.normalizers[r].generated(mean[:, sl], std[:, sl])
        return out
