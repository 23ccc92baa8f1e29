"""Analytic paired demonstrations: two planar arms and a mobile base trace one path.

For tests and benchmarks that need paired data quickly and exactly: a task is a
via point and a goal in the plane; the path is a quadratic Bezier curve from a
fixed start through the via point's pull to the goal. The base drives the path
(scaled to floor size) facing along it; a 2-link arm puts its tip on the path by
elbow-down IK; a 3-link arm puts its tip on the path with its last link along
the path's tangent. Each robot has its own rate and duration, as real recordings do.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from corr_transfer.data.demonstration import Demonstration, RobotTrajectory
from corr_transfer.robots import RobotSet, robot_set_from_dict

START = np.array([0.45, -0.15])
ARM2_LINKS = (0.40, 0.30)
ARM3_LINKS = (0.35, 0.30, 0.12)
BASE_SCALE = 4.0
# (rate Hz, duration s) per robot: different on purpose.
TIMING = {"base": (20.0, 8.0), "arm2": (50.0, 4.0), "arm3": (30.0, 5.0)}


def robot_set() -> RobotSet:
    return robot_set_from_dict(
        {
            "robots": [
                {"name": "base", "kind": "mobile", "state_topic": "/base/odom", "command_topic": "/base/plan"},
                {
                    "name": "arm2",
                    "kind": "manipulator",
                    "joints": ["shoulder", "elbow"],
                    "state_topic": "/arm2/joint_states",
                    "command_topic": "/arm2/joint_trajectory",
                    "joint_limits": {"shoulder": [-3.1, 3.1], "elbow": [-3.1, 3.1]},
                },
                {
                    "name": "arm3",
                    "kind": "manipulator",
                    "joints": ["j1", "j2", "j3"],
                    "state_topic": "/arm3/joint_states",
                    "command_topic": "/arm3/joint_trajectory",
                },
            ]
        },
        "synthetic",
    )


@dataclass(frozen=True)
class Task:
    via: tuple[float, float]
    goal: tuple[float, float]

    @property
    def label(self) -> str:
        return f"via{self.via[0]:+.2f}{self.via[1]:+.2f}-goal{self.goal[0]:+.2f}{self.goal[1]:+.2f}"


def tasks(count: int, seed: int) -> list[Task]:
    """Tasks drawn from the arms' shared workspace."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(count):
        via = (rng.uniform(0.35, 0.50), rng.uniform(-0.05, 0.20))
        goal = (rng.uniform(0.20, 0.40), rng.uniform(0.20, 0.35))
        out.append(Task(via, goal))
    return out


def path(task: Task, phases: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points (n, 2) and tangent angles (n,) of the task's path at phases in [0, 1]."""
    s = 0.5 - 0.5 * np.cos(np.pi * np.asarray(phases))  # ease in and out, as a demonstrator would
    p0, p1, p2 = START, np.asarray(task.via), np.asarray(task.goal)
    pts = ((1 - s) ** 2)[:, None] * p0 + (2 * (1 - s) * s)[:, None] * p1 + (s**2)[:, None] * p2
    d = (2 * (1 - s))[:, None] * (p1 - p0) + (2 * s)[:, None] * (p2 - p1)
    return pts, np.unwrap(np.arctan2(d[:, 1], d[:, 0]))


def two_link_ik(points: np.ndarray, l1: float, l2: float) -> np.ndarray:
    x, y = points[:, 0], points[:, 1]
    c2 = np.clip((x**2 + y**2 - l1**2 - l2**2) / (2 * l1 * l2), -1.0, 1.0)
    q2 = -np.arccos(c2)  # elbow down
    q1 = np.arctan2(y, x) - np.arctan2(l2 * np.sin(q2), l1 + l2 * np.cos(q2))
    return np.stack([q1, q2], axis=1)


def demonstrate(task: Task, start_time: float = 0.0) -> Demonstration:
    trajectories = {}
    for name, (rate, duration) in TIMING.items():
        n = int(rate * duration) + 1
        phases = np.linspace(0.0, 1.0, n)
        pts, heading = path(task, phases)
        if name == "base":
            states = np.column_stack([BASE_SCALE * pts, heading])
        elif name == "arm2":
            states = two_link_ik(pts, *ARM2_LINKS[:2])
        else:
            wrist = pts - ARM3_LINKS[2] * np.column_stack([np.cos(heading), np.sin(heading)])
            q12 = two_link_ik(wrist, ARM3_LINKS[0], ARM3_LINKS[1])
            states = np.column_stack([q12, heading - q12.sum(axis=1)])
        trajectories[name] = RobotTrajectory(start_time + phases * duration, states)
    return Demonstration(task.label, trajectories)
