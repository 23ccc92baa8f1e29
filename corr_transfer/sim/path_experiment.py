"""Experiment A: the base and an arm's tool follow the same (scaled) Cartesian path around an obstacle;
scored by the task-space path error and collisions with the obstacle."""

from __future__ import annotations

import functools
import math

import numpy as np
import pybullet as pb

from corr_transfer.sim import demonstrators as demo
from corr_transfer.sim.experiment_base import Cell, Experiment
from corr_transfer.sim.scoring import Outcome, path_errors
from corr_transfer.sim.tasks import PathTask, draw_test_tasks

A_LENGTH = 4.0  # the base's route: (0, 0) -> (4, 0), heading +x
A_OBSTACLE_RADIUS = 0.15
A_CLEARANCE = 0.15 + 0.34 + 0.35  # obstacle radius + Husky half width + margin (body swing, lag)
A_WIDTH = 0.6  # width of the path's bulge (Gaussian sigma, metres)
A_SCALE = 0.12  # arm path = this scale of the base path, turned -90 degrees, offset
A_ORIGIN = np.array([0.33, 0.24])
A_PEN_Z = 0.06
A_TRAIN = [(0.35, -0.1), (0.35, 0.1), (0.45, -0.1), (0.55, 0.1), (0.65, -0.1), (0.65, 0.1)]
A_TEST_MARGIN_M = 0.1  # a test obstacle's centre at least this far from every training (and other test) one


def _a_obstacle(fraction: float, offset: float) -> np.ndarray:
    return np.array([fraction * A_LENGTH, offset])


def _a_nearest(params: tuple[float, ...], drawn: list[tuple[float, ...]]) -> float:
    return min(float(np.linalg.norm(_a_obstacle(*params) - _a_obstacle(*other))) for other in A_TRAIN + drawn)


@functools.cache
def a_test_obstacles() -> list[tuple[float, ...]]:
    """Two test obstacles (fraction of the route, offset to its left in metres), drawn in the training span."""
    return draw_test_tasks("A", 2, [0.35, -0.1], [0.65, 0.1], [3, 3], _a_nearest, A_TEST_MARGIN_M)


def a_path(task: PathTask, n: int = 400) -> np.ndarray:
    """The task's path (n, 2) in the base's frame: straight, bulging left around the obstacle."""
    x = np.linspace(0.0, A_LENGTH, n)
    peak = task.offset + A_CLEARANCE
    y = peak * np.exp(-(((x - task.fraction * A_LENGTH) / A_WIDTH) ** 2))
    return np.stack([x, y], axis=1)


def to_arm_frame(points: np.ndarray) -> np.ndarray:
    """Base-frame path points -> the arm's table plane (scaled, turned by -90 deg, offset).

    The base's left maps away from the arm, so the arm reaches around the obstacle's far
    side and its links never sweep over it.
    """
    points = np.asarray(points)
    return A_ORIGIN + A_SCALE * np.stack([points[:, 1], -points[:, 0]], axis=1)


class ExperimentA(Experiment[PathTask]):
    """Same Cartesian path: the base and the arm's tool go around an obstacle on the same
    (scaled) path. Score: task-space path error and obstacle collisions."""

    name = "A"
    kinds = {"base": "base", "arm": "xarm_pen"}
    durations = {"base": 16.0, "arm": 8.0}

    def train_tasks(self) -> list[PathTask]:
        return [PathTask(f"A-{i:02d}", f, o) for i, (f, o) in enumerate(A_TRAIN)]

    def test_tasks(self) -> list[PathTask]:
        return [PathTask(f"A-test-{i:02d}", f, o) for i, (f, o) in enumerate(a_test_obstacles())]

    def base_start(self, task: PathTask) -> tuple[float, float, float]:
        return (0.0, 0.0, 0.0)

    def task_path(self, task: PathTask, robot_name: str) -> np.ndarray:
        path = a_path(task)
        return path if self.kinds[robot_name] == "base" else to_arm_frame(path)

    def populate(self, cell: Cell, task: PathTask) -> None:
        centre = np.array([[task.fraction * A_LENGTH, task.offset]])
        radius, height = A_OBSTACLE_RADIUS, 0.5
        if cell.kind != "base":
            # Lower than the flange: only the tool can touch it, as only the base's body can.
            centre, radius, height = to_arm_frame(centre), A_OBSTACLE_RADIUS * A_SCALE, 0.12
        col = pb.createCollisionShape(pb.GEOM_CYLINDER, radius=radius, height=height, physicsClientId=cell.cid)
        vis = pb.createVisualShape(
            pb.GEOM_CYLINDER, radius=radius, length=height, rgbaColor=[0.2, 0.4, 1, 1], physicsClientId=cell.cid
        )
        cell.obstacle = pb.createMultiBody(
            0.0, col, vis, [centre[0, 0], centre[0, 1], height / 2], physicsClientId=cell.cid
        )

    def plan(self, cell: Cell, task: PathTask) -> tuple[np.ndarray, np.ndarray]:
        path = self.task_path(task, cell.name)
        duration = self.durations[cell.kind if cell.kind == "base" else "arm"]
        rate = self.rate(cell.name)
        times, poses = demo._timed_curve(path, duration, rate, 0.0 if cell.kind == "base" else -math.pi / 2)
        if cell.kind == "base":
            poses[:, 2] = np.unwrap(poses[:, 2])
            return times, poses
        rows = np.column_stack(
            [poses[:, :2], np.full(len(times), A_PEN_Z), np.full(len(times), math.pi), np.zeros(len(times))]
        )
        return times, cell.arm.plan(rows)

    def score(self, cell: Cell, task: PathTask, outcome: Outcome, points: list[np.ndarray]) -> None:
        executed = np.array(points)
        reference = self.task_path(task, cell.name)
        mean, worst = path_errors(executed, reference)
        scale = 1.0 if cell.kind == "base" else A_SCALE
        outcome.executed_path = executed
        outcome.path_error_m, outcome.path_error_max_m = mean, worst
        outcome.path_error_task = mean / scale
        outcome.end_error_m = float(np.linalg.norm(executed[-1] - reference[-1]))
        outcome.collided = bool(cell.collided)

    def camera(self, kind: str) -> tuple[list[float], float, float, float]:
        if kind == "base":
            return [2.0, 0.4, 0.0], 4.0, 0.0, -60.0
        return super().camera(kind)
