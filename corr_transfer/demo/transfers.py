"""Transfer a test task from one robot to another and execute it in simulation.

The target's generated trajectory is run on the target robot in a fresh PyBullet
world for that task; the score is what physically happened (cup error, path error).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np

from corr_transfer.data.conditioning import nearest_indices
from corr_transfer.data.demonstration import Demonstration
from corr_transfer.data.trajectory import GeneratedTrajectory
from corr_transfer.model.correspondence import generate_trajectories
from corr_transfer.sim.experiments import Experiment
from corr_transfer.sim.scoring import Outcome

if TYPE_CHECKING:
    from collections.abc import Mapping

    from corr_transfer.model.correspondence import Observations
    from corr_transfer.robots import RobotSet
    from corr_transfer.sim.experiments import CupTask, PathTask

# The paper conditions on the first, 30th, 60th and last points of a 128-step sample.
PAPER_OBSERVATIONS = np.array([0, 29, 59, 127]) / 127.0


class TransferPredictor(Protocol):
    """What the transfers here use of a predictor: `transfer(source, phases, states, points=100)`, as a
    CorrespondenceModel, a ModelEnsemble, the baselines, JointProMP and the predictors below have it."""

    def transfer(
        self, source: str, phases: np.ndarray, states: np.ndarray, points: int = 100
    ) -> Mapping[str, GeneratedTrajectory]: ...


@dataclass
class TransferRun:
    experiment: str
    method: str
    task: str
    source: str
    target: str
    outcome: Outcome
    trajectory: GeneratedTrajectory
    demo_mse: float  # generated vs demonstrated target trajectory, raw units, on the phase grid


class DemonstratedTrajectory:
    """The ceiling of the pipeline: every target's own demonstration of the test task, resampled
    to the points a generated trajectory has and executed the same way. What this misses is lost
    to the controllers and the simulator; what a model misses beyond it is the model's."""

    def __init__(self, demo: Demonstration, robots: RobotSet) -> None:
        self.demo, self.robots = demo, robots
        self.durations = {n: float(t.stamps[-1] - t.stamps[0]) for n, t in demo.trajectories.items()}

    def predict(
        self, observations: Mapping[str, Observations], phases: np.ndarray, robots: list[str] | None = None
    ) -> dict:
        names = robots or self.robots.names
        out = {}
        for n in names:
            mean = self.demo.trajectories[n].at_phases(phases)
            out[n] = (mean, np.zeros_like(mean))
        return out

    def transfer(self, source: str, phases: np.ndarray, states: np.ndarray, points: int = 100) -> dict:
        return generate_trajectories(self, source, phases, states, points)


class MeanDemonstration:
    """The baseline that ignores what it observes: every robot's mean training demonstration.
    A model no better than it has not learnt what tells the tasks apart."""

    def __init__(self, demos: list[Demonstration], robots: RobotSet) -> None:
        self.demos, self.robots = demos, robots
        self.durations = {n: float(np.mean([d.trajectories[n].duration for d in demos])) for n in robots.names}

    def predict(
        self, observations: Mapping[str, Observations], phases: np.ndarray, robots: list[str] | None = None
    ) -> dict:
        out = {}
        for n in robots or self.robots.names:
            states = np.stack([d.trajectories[n].at_phases(phases) for d in self.demos])
            out[n] = (states.mean(axis=0), states.std(axis=0))
        return out

    def transfer(self, source: str, phases: np.ndarray, states: np.ndarray, points: int = 100) -> dict:
        return generate_trajectories(self, source, phases, states, points)


def transfer_mse(
    predictor: TransferPredictor,
    demos: list[Demonstration],
    robots: RobotSet,
    observation_phases: np.ndarray = PAPER_OBSERVATIONS,
) -> dict[str, float]:
    """Mean squared error per target robot of every transfer between the demonstrations' robots,
    against the demonstrations themselves (raw units, on the phase grid; nothing is executed)."""
    errors: dict[str, list[float]] = {}
    for demo in demos:
        for source in robots.names:
            for target, traj in predictor.transfer(source, *observe(demo, source, observation_phases)).items():
                truth = demo.trajectories[target].at_phases(traj.phases)
                errors.setdefault(target, []).append(float(((traj.mean - truth) ** 2).mean()))
    return {target: float(np.mean(e)) for target, e in errors.items()}


def cup_missed(outcome: Outcome, moved_m: float = 0.02) -> bool:
    """The target never moved the cup (a missed grasp or hook, a push that passed it by)."""
    start, final = np.asarray(outcome.cup_start_xy), np.asarray(outcome.cup_final_xy)
    return bool(np.linalg.norm(final - start) < moved_m)


def observe(demo: Demonstration, source: str, phases: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The source's recorded samples nearest the wanted phases."""
    traj = demo.trajectories[source]
    idx = nearest_indices(traj.phases, phases)
    return traj.phases[idx], traj.states[idx]


@dataclass
class PlannedTransfer:
    """A generated trajectory for one target, not yet executed."""

    experiment: str
    method: str
    task: str
    source: str
    target: str
    trajectory: GeneratedTrajectory
    demo_mse: float

    def run(self, outcome: Outcome) -> TransferRun:
        return TransferRun(
            self.experiment, self.method, self.task, self.source, self.target, outcome, self.trajectory, self.demo_mse
        )


def planned_transfers(
    experiment: Experiment,
    predictor: TransferPredictor,
    method: str,
    demo: Demonstration,
    source: str,
    targets: list[str] | None = None,
    observation_phases: np.ndarray = PAPER_OBSERVATIONS,
) -> list[PlannedTransfer]:
    """The transfers of `demo` from `source` to `targets` (None: every other robot), generated."""
    phases, states = observe(demo, source, observation_phases)
    planned = []
    for target, traj in predictor.transfer(source, phases, states, points=100).items():
        if targets is not None and target not in targets:
            continue
        truth = demo.trajectories[target].at_phases(traj.phases)
        planned.append(
            PlannedTransfer(
                experiment.name, method, demo.task, source, target, traj, float(((traj.mean - truth) ** 2).mean())
            )
        )
    return planned


def transfer_and_execute(
    experiment: Experiment,
    predictor: TransferPredictor,
    method: str,
    task: CupTask | PathTask,
    demo: Demonstration,
    source: str,
    targets: list[str] | None = None,
    observation_phases: np.ndarray = PAPER_OBSERVATIONS,
    snapshot: bool = False,
) -> list[TransferRun]:
    return [
        p.run(experiment.execute(task, p.target, p.trajectory.times, p.trajectory.mean, snapshot=snapshot))
        for p in planned_transfers(experiment, predictor, method, demo, source, targets, observation_phases)
    ]


def planned_demonstrated(experiment: Experiment, demo: Demonstration, robots: RobotSet) -> list[PlannedTransfer]:
    """Every robot executing its own demonstration of the demo's task (method "demonstrated"), planned."""
    oracle = DemonstratedTrajectory(demo, robots)
    first, second = robots.names[0], robots.names[1]
    return planned_transfers(experiment, oracle, "demonstrated", demo, second, targets=[first]) + planned_transfers(
        experiment, oracle, "demonstrated", demo, first
    )
