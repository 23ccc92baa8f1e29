"""Experiments B and C: a cup brought to a goal (hooked, grasped and pulled, or pushed); scored by the
cup's final distance from the goal (and, in C, the direction it moved in)."""

from __future__ import annotations

import functools
import math

import numpy as np

from corr_transfer.sim import demonstrators as demo
from corr_transfer.sim.core import load_cup
from corr_transfer.sim.experiment_base import Cell, Experiment
from corr_transfer.sim.scoring import Outcome, direction_deg
from corr_transfer.sim.tasks import CupTask, draw_test_tasks

TOWARD_ROBOT = math.pi  # C's angles are measured from the direction pointing at the arm (-x)


class CupExperiment(Experiment[CupTask]):
    """B and C: bring the cup to the goal. Score: the cup's final distance from the goal."""

    def populate(self, cell: Cell, task: CupTask) -> None:
        cell.cup = load_cup(cell.cid, np.array(task.cup), task.handle_direction)

    def base_start(self, task: CupTask) -> tuple[float, float, float]:
        return (3.0, 0.0, math.pi)

    def plan(self, cell: Cell, task: CupTask) -> tuple[np.ndarray, np.ndarray]:
        cup, goal = np.array(task.cup), np.array(task.goal)
        if cell.kind == "base":
            return demo.push_poses(self.base_start(task), cup, goal, **self.push_options(task))
        if cell.kind == "xarm_hook":
            times, points = demo.hook_waypoints(cup, goal)
        else:
            times, points = demo.grasp_waypoints(cup, goal, task.handle)
        return times, cell.arm.plan(points)

    def push_options(self, task: CupTask) -> dict:
        return {}

    def score(self, cell: Cell, task: CupTask, outcome: Outcome, points: list[np.ndarray]) -> None:
        pose = cell.cup_pose()
        assert pose is not None  # populate() loaded the cup
        x, y, _ = pose
        outcome.cup_start_xy = (task.cup[0], task.cup[1])
        outcome.cup_final_xy = (x, y)
        outcome.goal_xy = (task.goal[0], task.goal[1])
        outcome.goal_error_m = float(math.hypot(x - task.goal[0], y - task.goal[1]))
        outcome.executed_path = np.array(points)
        if task.desired_angle_deg is not None:
            outcome.desired_angle_deg = task.desired_angle_deg
            outcome.outcome_angle_deg = direction_deg(np.array(task.cup), np.array([x, y]), TOWARD_ROBOT)
            err = outcome.outcome_angle_deg - task.desired_angle_deg
            outcome.direction_error_deg = abs((err + 180.0) % 360.0 - 180.0)


B_GOAL = (0.3, 0.0)
# Cup positions around the goal: (bearing from the goal in degrees, distance in metres).
B_TRAIN = [(-45, 0.22), (-30, 0.28), (-15, 0.22), (0, 0.28), (15, 0.22), (30, 0.28), (45, 0.22)]
B_TEST_MARGIN_M = 0.02  # a test cup at least this far from every training cup (and other test cup)


def _b_cup(bearing: float, dist: float) -> tuple[float, float]:
    b = math.radians(bearing)
    return (round(B_GOAL[0] + dist * math.cos(b), 4), round(B_GOAL[1] + dist * math.sin(b), 4))


def _b_nearest(params: tuple[float, ...], drawn: list[tuple[float, ...]]) -> float:
    cup = np.array(_b_cup(*params))
    return min(float(np.linalg.norm(cup - np.array(_b_cup(*other)))) for other in B_TRAIN + drawn)


@functools.cache
def b_test_places() -> list[tuple[float, ...]]:
    """Ten test places (ten places x 3 sources give 30 runs per target robot), drawn in the span of the
    training places: bearing in degrees, distance in metres. Drawn when first asked for, not at import."""
    return draw_test_tasks("B", 10, [-45.0, 0.22], [45.0, 0.28], [1, 3], _b_nearest, B_TEST_MARGIN_M)


class ExperimentB(CupExperiment):
    """Different paths, four robots: hook pulls by the handle, two hands grasp and pull, base pushes."""

    name = "B"
    kinds = {"base": "base", "hook_arm": "xarm_hook", "grasp_arm": "xarm_gripper", "kuka": "kuka"}

    @staticmethod
    def _task(label: str, bearing: float, dist: float) -> CupTask:
        return CupTask(label, _b_cup(bearing, dist), B_GOAL)

    def train_tasks(self) -> list[CupTask]:
        return [self._task(f"B-{i:02d}", b, r) for i, (b, r) in enumerate(B_TRAIN)]

    def test_tasks(self) -> list[CupTask]:
        return [self._task(f"B-test-{i:02d}", b, r) for i, (b, r) in enumerate(b_test_places())]


C_CUP = (0.5, 0.0)
C_DISTANCE = 0.2
C_TRAIN = [-90.0, -75.0, -45.0, 0.0, 45.0, 75.0, 90.0]
C_TEST_MARGIN_DEG = 5.0  # a test direction at least this far from every training (and other test) one


@functools.cache
def c_test_directions() -> list[float]:
    """Four test directions (as the paper's Table I has), drawn in the span of the training directions."""
    return [
        angle
        for (angle,) in draw_test_tasks(
            "C",
            4,
            [-90.0],
            [90.0],
            [1],
            lambda p, drawn: min(abs(p[0] - other) for other in C_TRAIN + [d[0] for d in drawn]),
            C_TEST_MARGIN_DEG,
        )
    ]


class ExperimentC(CupExperiment):
    """Different complexity: one cup place, different goal directions (handle towards the arm)."""

    name = "C"
    kinds = {"base": "base", "grasp_arm": "xarm_gripper"}

    @staticmethod
    def _task(label: str, angle: float) -> CupTask:
        a = TOWARD_ROBOT + math.radians(angle)
        goal = (C_CUP[0] + C_DISTANCE * math.cos(a), C_CUP[1] + C_DISTANCE * math.sin(a))
        return CupTask(
            label, C_CUP, (round(goal[0], 4), round(goal[1], 4)), handle=TOWARD_ROBOT, desired_angle_deg=angle
        )

    def train_tasks(self) -> list[CupTask]:
        return [self._task(f"C-{i:02d}", a) for i, a in enumerate(C_TRAIN)]

    def test_tasks(self) -> list[CupTask]:
        return [self._task(f"C-test-{i:02d}", a) for i, a in enumerate(c_test_directions())]
