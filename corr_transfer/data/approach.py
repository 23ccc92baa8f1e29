"""Start a generated trajectory from where the robot is, and check it against its limits.

The model generates a robot's motion from phase 0, wherever the robot stands now. A real arm
asked to be at the first point at time 0 would jump there (or its controller would refuse
the goal), so before anything is sent:

- the trajectory is moved to start at the robot's current state and to join the generated
  one within `approach_time` seconds: the offset between the two fades out along a
  minimum-jerk curve (zero rate of change at both ends), and from then on the trajectory is
  exactly the generated one, so the total duration does not change;
- it is refused if the current state is further from the generated start than the robot
  set's `max_start_jump` (rad for an arm, any joint; m for a base), or if any joint would
  move faster than its `velocity_limits`.

Pure numpy, no ROS (transfer_node uses it, and a test can too).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from corr_transfer.data.trajectory import GeneratedTrajectory
from corr_transfer.robots import MOBILE, Robot


@dataclass
class StartCheck:
    trajectory: GeneratedTrajectory | None  # what may be executed; None when refused
    note: str  # what was done or why it was refused; empty when nothing was needed
    jump: float = 0.0  # distance from the current state to the generated start (rad or m)

    @property
    def refused(self) -> bool:
        return self.trajectory is None


def _min_jerk(s: np.ndarray) -> np.ndarray:
    s = np.clip(s, 0.0, 1.0)
    return s**3 * (10 - 15 * s + 6 * s**2)


def start_offset(robot: Robot, start: np.ndarray, current: np.ndarray) -> tuple[np.ndarray, float, str]:
    """(current - start per dimension, the jump, which dimension it is largest in).

    A base's yaw offset is taken the short way round; its jump is the distance in x, y.
    """
    offset = np.asarray(current, dtype=np.float64) - np.asarray(start, dtype=np.float64)
    if robot.kind == MOBILE:
        offset[2] = (offset[2] + math.pi) % (2 * math.pi) - math.pi
        return offset, float(math.hypot(offset[0], offset[1])), "x, y"
    k = int(np.argmax(np.abs(offset)))
    return offset, float(abs(offset[k])), robot.dimensions[k]


def start_from(robot: Robot, trajectory: GeneratedTrajectory, current: np.ndarray, approach_time: float) -> StartCheck:
    """The trajectory begun at `current` and joining the generated one after `approach_time` s.

    Refused (trajectory None) when the jump exceeds the robot's max_start_jump.
    """
    offset, jump, where = start_offset(robot, trajectory.mean[0], current)
    unit = "m" if robot.kind == MOBILE else "rad"
    if robot.max_start_jump is not None and jump > robot.max_start_jump:
        return StartCheck(
            None,
            f"refused: starts {jump:.3g} {unit} from where it is ({where}; "
            f"max_start_jump {robot.max_start_jump:g} {unit})",
            jump,
        )
    if not np.any(np.abs(offset) > 1e-9):
        return StartCheck(trajectory, "", jump)
    times = trajectory.times - trajectory.times[0]
    span = min(float(approach_time), float(times[-1])) if len(times) > 1 else 0.0
    if span <= 0.0:
        return StartCheck(
            trajectory,
            f"starts at the generated start, {jump:.3g} {unit} from where it is ({where}; approach_time 0)",
            jump,
        )
    fade = 1.0 - _min_jerk(times / span)
    mean = trajectory.mean + fade[:, None] * offset[None, :]
    return StartCheck(
        dataclasses.replace(trajectory, mean=mean),
        f"starts where it is ({jump:.3g} {unit} from the generated start, {where}), joining it within {span:.2f} s",
        jump,
    )


def check_velocities(robot: Robot, trajectory: GeneratedTrajectory) -> str:
    """Why the trajectory is too fast for the robot's joint velocity_limits, or '' when it is not."""
    if robot.kind == MOBILE or not robot.velocity_limits or len(trajectory.times) < 2:
        return ""
    dt = np.diff(trajectory.times)
    rates = np.abs(np.diff(trajectory.mean, axis=0)) / dt[:, None]
    peak = rates.max(axis=0)
    limits = np.asarray(robot.joint_velocity_limits())
    over = np.flatnonzero(peak > limits)
    if not len(over):
        return ""
    parts = [f"{robot.joints[d]} would move at up to {peak[d]:.3g} rad/s (velocity_limits {limits[d]:g})" for d in over]
    return "refused: " + "; ".join(parts)
