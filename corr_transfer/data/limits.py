"""Generated trajectories checked against the robot set before anyone executes them.

A network can output anything: values past a joint's limits, or NaN after a bad
model file. A trajectory controller on a real arm may then hit its end stops or
refuse the whole goal, so the check happens here, once, for transfer_node and
`corr-transfer transfer` alike:

- non-finite means, standard deviations or times: the trajectory is always refused;
- values outside `joint_limits` (per state dimension, so a base's x/y/yaw may be
  bounded too): clipped to the limits (`clip`, the default) or refused (`refuse`);
  either way the note says which dimensions, by how much and at how many points.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal, get_args

import numpy as np

from corr_transfer.robots import Robot, RobotSet

if TYPE_CHECKING:  # the CLI names POLICIES in its flags without loading the bag writers behind trajectory.py
    from corr_transfer.data.trajectory import GeneratedTrajectory

# What happens to generated values outside a robot's joint_limits: clipped, or the trajectory refused.
LimitPolicy = Literal["clip", "refuse"]
POLICIES: tuple[str, ...] = get_args(LimitPolicy)


@dataclass
class LimitCheck:
    robot: str
    trajectory: GeneratedTrajectory | None  # what may be executed; None when refused
    note: str  # empty when the trajectory was within limits and finite

    @property
    def refused(self) -> bool:
        return self.trajectory is None

    @property
    def clipped(self) -> bool:
        return self.trajectory is not None and bool(self.note)


def check_trajectory(robot: Robot, trajectory: GeneratedTrajectory, policy: str = "clip") -> LimitCheck:
    """The trajectory (clipped if needed and allowed) and a note saying what was wrong."""
    if policy not in POLICIES:
        raise ValueError(f"limit policy must be one of {', '.join(POLICIES)}, got '{policy}'")
    bad = [
        name
        for name, values in (("mean", trajectory.mean), ("std", trajectory.std), ("times", trajectory.times))
        if not np.all(np.isfinite(values))
    ]
    if bad:
        return LimitCheck(robot.name, None, f"refused: non-finite values in the {' and '.join(bad)}")
    low, high = (np.asarray(v, dtype=np.float64) for v in robot.limits())
    mean = trajectory.mean
    outside = (mean < low) | (mean > high)
    if not outside.any():
        return LimitCheck(robot.name, trajectory, "")
    parts = []
    for d in np.flatnonzero(outside.any(axis=0)):
        column = mean[:, d]
        excess = max(float(low[d] - column.min()), float(column.max() - high[d]))
        parts.append(
            f"{robot.dimensions[d]} by up to {excess:.3g} outside [{low[d]:.4g}, {high[d]:.4g}] "
            f"at {int(outside[:, d].sum())} of {len(column)} points"
        )
    if policy == "refuse":
        return LimitCheck(robot.name, None, "refused: " + "; ".join(parts))
    clipped = dataclasses.replace(trajectory, mean=np.clip(mean, low, high))
    return LimitCheck(robot.name, clipped, "clipped to limits: " + "; ".join(parts))


def check_trajectories(
    robots: RobotSet, trajectories: Mapping[str, GeneratedTrajectory], policy: str = "clip"
) -> dict[str, LimitCheck]:
    """check_trajectory for every robot's trajectory, by robot name."""
    return {name: check_trajectory(robots[name], trajectory, policy) for name, trajectory in trajectories.items()}
