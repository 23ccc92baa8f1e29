"""The experiments' tasks (CupTask for B and C, PathTask for A) and the seeded draw of their test tasks."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, TypeVar

import numpy as np

if TYPE_CHECKING:
    from collections.abc import Callable

# The test tasks of A, B and C come from this seed, drawn once on 2026-12-20. No setting, preset or
# code path was chosen by looking at errors on these tasks (the presets under config/train/ were tuned
# on earlier, hand-written test tasks, which are no longer reported: CHANGELOG.md).
TEST_TASK_SEED = 20261220
TEST_STREAMS = ("A", "B", "C")  # one sub-stream of the seed per experiment, in this order


def draw_test_tasks(
    experiment: str,
    count: int,
    low: list[float],
    high: list[float],
    decimals: list[int],
    distance: Callable[[tuple[float, ...], list[tuple[float, ...]]], float],
    margin: float,
) -> list[tuple[float, ...]]:
    """`count` task parameter vectors drawn uniformly in [low, high] (rounded to `decimals`) from the
    experiment's sub-stream of TEST_TASK_SEED, each at least `margin` (by `distance`) from every training
    task and every earlier draw: a test task is never a copy of a training one."""
    stream = np.random.SeedSequence(TEST_TASK_SEED).spawn(len(TEST_STREAMS))[TEST_STREAMS.index(experiment)]
    rng = np.random.default_rng(stream)
    drawn: list[tuple[float, ...]] = []
    while len(drawn) < count:
        params = tuple(round(float(v), d) for v, d in zip(rng.uniform(low, high), decimals))
        if distance(params, drawn) >= margin:
            drawn.append(params)
    return drawn


@dataclass(frozen=True)
class CupTask:
    """Retrieve the cup from `cup` to `goal` (x, y in metres, on the floor/table)."""

    label: str
    cup: tuple[float, float]
    goal: tuple[float, float]
    handle: float | None = None  # world direction the handle points to; None: towards the goal
    desired_angle_deg: float | None = None  # C: push/pull direction, from "towards the arm", CCW

    @property
    def handle_direction(self) -> float:
        if self.handle is not None:
            return self.handle
        return math.atan2(self.goal[1] - self.cup[1], self.goal[0] - self.cup[0])


@dataclass(frozen=True)
class PathTask:
    """Go from start to end around a cylindrical obstacle (A), in the base's task frame.

    The obstacle stands at `fraction` of the way along the route, `offset` to its left;
    the path bulges to the left far enough to clear it.
    """

    label: str
    fraction: float
    offset: float


# An experiment's kind of task: CupTask for B and C, PathTask for A.
TaskT = TypeVar("TaskT", bound=CupTask | PathTask)
