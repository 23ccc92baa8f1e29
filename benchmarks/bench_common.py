"""Shared set-up for benchmarks: synthetic paired data for any number of robots, and predictors scored alike."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from corr_transfer.data.demonstration import Demonstration, RobotTrajectory
from corr_transfer.model.correspondence import generate_trajectories
from corr_transfer.robots import RobotSet, robot_set_from_dict


def random_robot_set(count: int) -> RobotSet:
    robots = []
    for i in range(count):
        if i == 0:
            robots.append(
                {"name": "base", "kind": "mobile", "state_topic": "/base/odom", "command_topic": "/base/plan"}
            )
        else:
            robots.append(
                {
                    "name": f"arm{i}",
                    "kind": "manipulator",
                    "joints": [f"j{k}" for k in range(3 + i % 5)],
                    "state_topic": f"/arm{i}/joint_states",
                    "command_topic": f"/arm{i}/joint_trajectory",
                }
            )
    return robot_set_from_dict({"robots": robots}, "benchmark")


def smooth_demos(robots: RobotSet, count: int, seed: int = 0, samples: int = 100) -> list[Demonstration]:
    """Paired demonstrations whose states are smooth functions of one task parameter."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 1, samples)
    demos = []
    for k in range(count):
        task = rng.uniform(-1, 1)
        trajs = {}
        for i, robot in enumerate(robots):
            d = robot.state_size
            phase = np.arange(d)[None, :] + i
            states = np.sin(2 * np.pi * t[:, None] * (1 + 0.3 * task) + phase) * (1 + 0.5 * task)
            trajs[robot.name] = RobotTrajectory.uniform(states, 2.0 + i)
        demos.append(Demonstration(f"task{k}", trajs))
    return demos


def percentile_ms(samples: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(samples) * 1e3, q))


class Transferring:
    """A predictor with robots, durations and predict(), given the transfer() the scorers call."""

    def __init__(self, predictor) -> None:
        self.predictor, self.robots, self.durations = predictor, predictor.robots, predictor.durations

    def predict(
        self, observations: Mapping, phases: np.ndarray, robots: Sequence[str] | None = None
    ) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        return self.predictor.predict(observations, phases, robots=robots)

    def transfer(self, source: str, phases: np.ndarray, states: np.ndarray, points: int = 100) -> dict:
        return generate_trajectories(self, source, phases, states, points)
