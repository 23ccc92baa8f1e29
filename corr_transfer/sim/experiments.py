"""The paper's three experiments as PyBullet worlds: tasks, demonstrators, execution, scores.

- A: the base and an arm follow the same (scaled) Cartesian path around an obstacle;
- B: four robots retrieve a cup to a goal, each its own way (hook, grasp, push);
- C: a cup at a fixed place is pulled (arm) or pushed (base) in different directions.

Each robot works in its own physics client (a Cell) holding its own copy of the
scene, in one shared task frame: the floor is the table top, arms are mounted on it
near the origin, facing +x. Nothing here imports ROS.

The experiments are defined in sim/path_experiment.py (A) and sim/cup_experiments.py (B, C), over the
machinery of sim/experiment_base.py and the tasks of sim/tasks.py; this module holds them by name
(EXPERIMENTS) and the SimWorld a bridge runs them in.
"""

from __future__ import annotations

import numpy as np

from corr_transfer.sim.arms import Arm
from corr_transfer.sim.core import TIMESTEP
from corr_transfer.sim.cup_experiments import (
    B_TEST_MARGIN_M,
    C_TEST_MARGIN_DEG,
    C_TRAIN,
    TOWARD_ROBOT,
    CupExperiment,
    ExperimentB,
    ExperimentC,
    b_test_places,
    c_test_directions,
)
from corr_transfer.sim.experiment_base import SETTLE, Cell, Experiment
from corr_transfer.sim.mobile_base import MobileBase
from corr_transfer.sim.path_experiment import (
    A_LENGTH,
    A_TEST_MARGIN_M,
    ExperimentA,
    _a_nearest,
    a_path,
    a_test_obstacles,
    to_arm_frame,
)
from corr_transfer.sim.tasks import TEST_TASK_SEED, CupTask, PathTask, TaskT, draw_test_tasks

# Importers of this module (the bridge node, the demo, tests) also take these from it.
__all__ = [
    "A_LENGTH",
    "A_TEST_MARGIN_M",
    "B_TEST_MARGIN_M",
    "C_TEST_MARGIN_DEG",
    "C_TRAIN",
    "EXPERIMENTS",
    "SETTLE",
    "TEST_TASK_SEED",
    "TIMESTEP",
    "TOWARD_ROBOT",
    "Cell",
    "CupExperiment",
    "CupTask",
    "Experiment",
    "ExperimentA",
    "ExperimentB",
    "ExperimentC",
    "PathTask",
    "SimWorld",
    "TaskT",
    "_a_nearest",
    "a_path",
    "a_test_obstacles",
    "b_test_places",
    "c_test_directions",
    "draw_test_tasks",
    "to_arm_frame",
]

EXPERIMENTS: dict[str, Experiment] = {"A": ExperimentA(), "B": ExperimentB(), "C": ExperimentC()}


class SimWorld:
    """A persistent world for a ROS bridge: one cell per robot, stepped in lock step.

    Each robot has its own copy of the task scene (its own cup), as in the paper's
    separate simulations; `cup_pose(robot)` asks for that robot's cup.
    """

    def __init__(
        self, experiment: Experiment | str, task: CupTask | PathTask, robot_names: list[str] | None = None
    ) -> None:
        self.experiment = EXPERIMENTS[experiment] if isinstance(experiment, str) else experiment
        self.robot_names = list(robot_names or self.experiment.robot_names)
        unknown = [n for n in self.robot_names if n not in self.experiment.kinds]
        if unknown:
            raise KeyError(f"experiment {self.experiment.name} has no robot(s) {unknown}")
        self.cells: dict[str, Cell] = {}
        self.task = task
        self.reset(task)

    def reset(self, task: CupTask | PathTask | None = None) -> None:
        """Fresh cells for `task` (default: the current one), robots at their demonstrators' start."""
        self.task = task if task is not None else self.task
        self.close()
        for name in self.robot_names:
            cell = Cell(self.experiment, self.task, name)
            cell.time = 0.0
            self.cells[name] = cell

    @property
    def sim_time(self) -> float:
        return next(iter(self.cells.values())).time if self.cells else 0.0

    def step(self, n: int = 1) -> None:
        for cell in self.cells.values():
            cell.step(n)

    def set_command(self, robot: str, times: np.ndarray, states: np.ndarray) -> None:
        """Start executing a trajectory now (times from its start, states in dimension order)."""
        cell = self.cells[robot]
        cell.robot.set_command(np.asarray(times, dtype=float), np.asarray(states, dtype=float), cell.time)

    def joint_state(self, robot: str) -> tuple[list[str], np.ndarray]:
        cell = self.cells[robot]
        if not isinstance(cell.robot, Arm):
            raise ValueError(f"robot '{robot}' is a mobile base: use odometry()")
        return list(cell.robot.dimensions), cell.robot.state()

    def odometry(self, robot: str) -> tuple[float, float, float]:
        cell = self.cells[robot]
        if not isinstance(cell.robot, MobileBase):
            raise ValueError(f"robot '{robot}' is an arm: use joint_state()")
        return cell.robot.pose()

    def cup_pose(self, robot: str | None = None) -> tuple[float, float, float] | None:
        """(x, y, yaw) of that robot's cup (default: the first robot's), None without a cup."""
        return self.cells[robot or self.robot_names[0]].cup_pose()

    def render(self, robot: str, width: int = 320, height: int = 240) -> np.ndarray:
        return self.cells[robot].render(width, height)

    def close(self) -> None:
        for cell in self.cells.values():
            cell.close()
        self.cells = {}
