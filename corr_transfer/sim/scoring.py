"""Task scores: how well an executed trajectory did the task (not how close it is to a demo)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from matplotlib.image import imsave


@dataclass
class Outcome:
    """The result of executing one trajectory on one robot for one task instance.

    Cup experiments (B, C) fill the cup fields; the path experiment (A) the path fields.
    Angles are in degrees; positions in metres in the robot's world (the shared task frame).
    """

    task: str
    robot: str
    duration: float  # simulated seconds
    cpu_seconds: float
    cup_start_xy: tuple[float, float] | None = None
    cup_final_xy: tuple[float, float] | None = None
    goal_xy: tuple[float, float] | None = None
    goal_error_m: float | None = None
    desired_angle_deg: float | None = None
    outcome_angle_deg: float | None = None
    direction_error_deg: float | None = None
    path_error_m: float | None = None  # mean distance of the executed path to the task's path
    path_error_max_m: float | None = None
    path_error_task: float | None = None  # path_error_m in the task frame's units (A: base metres)
    end_error_m: float | None = None  # distance of the path's end from the task's end point
    collided: bool | None = None
    executed_path: np.ndarray | None = field(default=None, repr=False)
    image: np.ndarray | None = field(default=None, repr=False)  # RGB (H, W, 3) uint8 at the end

    def success(self, tolerance_m: float = 0.05) -> bool:
        if self.goal_error_m is not None:
            return self.goal_error_m <= tolerance_m
        return bool(self.path_error_m is not None and not self.collided)

    def summary(self) -> dict:
        keys = (
            "task",
            "robot",
            "goal_error_m",
            "desired_angle_deg",
            "outcome_angle_deg",
            "direction_error_deg",
            "path_error_m",
            "path_error_task",
            "end_error_m",
            "collided",
        )
        return {k: getattr(self, k) for k in keys if getattr(self, k) is not None}


def write_png(path: str | Path, rgb: np.ndarray) -> Path:
    """Save an RGB image as PNG (matplotlib's writer; no display needed)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    imsave(path, np.ascontiguousarray(rgb[:, :, :3], dtype=np.uint8))
    return path


def direction_deg(start: np.ndarray, end: np.ndarray, zero: float) -> float:
    """Angle of the displacement start->end in degrees, measured from world angle `zero` (rad), CCW."""
    d = np.asarray(end) - np.asarray(start)
    ang = math.atan2(d[1], d[0]) - zero
    return math.degrees((ang + math.pi) % (2 * math.pi) - math.pi)


def path_errors(executed: np.ndarray, reference: np.ndarray) -> tuple[float, float]:
    """(mean, max) distance from each executed point to the reference polyline."""
    a, b = reference[:-1], reference[1:]
    ab = b - a
    denom = np.maximum((ab**2).sum(axis=1), 1e-12)
    nearest = []
    for p in executed:
        t = np.clip(((p - a) * ab).sum(axis=1) / denom, 0.0, 1.0)
        closest = a + t[:, None] * ab
        nearest.append(np.sqrt(((closest - p) ** 2).sum(axis=1)).min())
    dists = np.array(nearest)
    return float(dists.mean()), float(dists.max())
