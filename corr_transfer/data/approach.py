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
  move faster than its `velocity_limits`. Where the robot set gives neither, the defaults
  below apply (DEFAULT_MAX_START_JUMP, DEFAULT_JOINT_VELOCITY): a robot set that says nothing
  is not a licence to jump.

`splice` is what transfer_node sends: the trajectory begins where the controller's reference
will be when it lands (the previous trajectory sampled as a joint_trajectory_controller
samples it, or the current state when none was sent) and blends into the new prediction.

Pure numpy, no ROS (transfer_node uses it, and a test can too).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from corr_transfer.data.trajectory import GeneratedTrajectory
from corr_transfer.robots import Robot

# Applied when the robot set gives none. 0.5 rad or 0.5 m is a start a controller can close within a
# one-second approach without a lurch; pi rad/s is about the fastest joint of common 6-axis arms
# (UR5e: pi rad/s on its base joints).
DEFAULT_MAX_START_JUMP = 0.5  # rad (an arm, any joint) or m (a base, x-y distance)
DEFAULT_JOINT_VELOCITY = math.pi  # rad/s, per joint
# A sampler of the controller's reference: absolute time (s) -> (positions, velocities, accelerations). One
# with a `sample_many(times)` too (data/jtc.py ActiveTrajectory) is sampled at all of a splice's times at once.
Reference = Callable[[float], tuple[np.ndarray, np.ndarray, np.ndarray]]


def max_start_jump(robot: Robot) -> float:
    """The robot set's max_start_jump, or DEFAULT_MAX_START_JUMP."""
    return DEFAULT_MAX_START_JUMP if robot.max_start_jump is None else robot.max_start_jump


def joint_velocity_limits(robot: Robot) -> np.ndarray:
    """A manipulator's velocity limit per joint: the robot set's, DEFAULT_JOINT_VELOCITY where it gives none."""
    return np.array([robot.velocity_limits.get(j, DEFAULT_JOINT_VELOCITY) for j in robot.joints])


@dataclass
class SplicedTrajectory(GeneratedTrajectory):
    """A trajectory to send: times are time_from_start after `stamp`, with the velocities and
    accelerations a joint_trajectory_controller interpolates with (quintic between points)."""

    velocities: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 0)))
    accelerations: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 0)))


@dataclass
class Splice:
    trajectory: SplicedTrajectory | None  # None when refused
    note: str
    jump: float  # distance from the reference at the first point to the prediction there (rad or m)

    @property
    def refused(self) -> bool:
        return self.trajectory is None


def hold(state: np.ndarray) -> Reference:
    """The reference of a controller holding `state` still."""
    state = np.asarray(state, dtype=np.float64)
    zero = np.zeros_like(state)
    return lambda t: (state, zero, zero)


def sample_reference(reference: Reference, times: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(positions, velocities, accelerations), (N, D) each, of `reference` at `times` (N,): all at once
    where it has a `sample_many` (data/jtc.py ActiveTrajectory), else one time after the other."""
    many = getattr(reference, "sample_many", None)
    if many is not None:
        return many(times)
    rows = [reference(float(t)) for t in times]
    return tuple(  # type: ignore[return-value]
        np.array([np.asarray(row[i], dtype=np.float64) for row in rows]).reshape(len(rows), -1) for i in range(3)
    )


def splice(
    robot: Robot,
    generated: GeneratedTrajectory,
    origin: float,
    stamp: float,
    reference: Reference,
    lead: float,
    approach_time: float,
    from_state: bool = True,
) -> Splice:
    """`generated` (its times seconds after `origin`, absolute) as a trajectory stamped `stamp` whose first
    point, at time_from_start `lead` > 0, is where `reference` is then; from there it blends into the
    prediction along a minimum-jerk fade over `approach_time` (position, velocity and acceleration
    continuous at the first point), and is the prediction from then on, ending at rest.

    Generated points before the first point are dropped (a republication joins the prediction where it
    is now); when all are, the trajectory goes to the prediction's end within `approach_time`. Refused
    past max_start_jump. `from_state`: the reference is the robot's current state (for the note).
    """
    lead = max(float(lead), 1e-3)
    first = stamp + lead
    at = origin + np.asarray(generated.times, dtype=np.float64)
    gap = 0.5 * float(np.median(np.diff(at))) if len(at) > 1 else 1e-3  # no near-duplicate of the first point
    later = at[at > first + gap]
    if not len(later):
        later = np.array([first + max(approach_time, 0.1)])
    times = np.concatenate([[first], later])  # absolute
    rel = np.clip(times - origin, generated.times[0], generated.times[-1])
    g = np.column_stack([np.interp(rel, generated.times, generated.mean[:, d]) for d in range(generated.mean.shape[1])])
    std = np.column_stack([np.interp(rel, generated.times, generated.std[:, d]) for d in range(generated.std.shape[1])])
    span = float(approach_time)
    fade = 1.0 - _min_jerk((times - first) / span) if span > 0 else (times <= first).astype(np.float64)
    # The reference matters only where the fade is not 0 (the first point and the approach): sampling it
    # at every point cost ~5 ms per 100-point target (issue 41); past the approach the mean is g anyway.
    inside = np.flatnonzero(fade > 0.0)
    r_pos, r_vel, r_acc = sample_reference(reference, times[inside])
    r = g.copy()
    r[inside] = r_pos
    for a in robot.kind_spec.angle_dimensions(robot):  # an angle's offset the short way round
        r[:, a] = g[:, a] + (r[:, a] - g[:, a] + math.pi) % (2 * math.pi) - math.pi
    offset, jump, where = start_offset(robot, g[0], r[0])
    unit = robot.kind_spec.unit
    limit = max_start_jump(robot)
    if jump > limit:
        what = "where it is" if from_state else "its controller's reference"
        return Splice(
            None,
            f"refused: starts {jump:.3g} {unit} from {what} ({where}; max_start_jump {limit:g} {unit}"
            + (", the default" if robot.max_start_jump is None else "")
            + ")",
            jump,
        )
    mean = g + fade[:, None] * (r - g)
    velocities = np.gradient(mean, times, axis=0)
    accelerations = np.gradient(velocities, times, axis=0)
    if span > 0:  # at the first point the fade is flat: exactly the reference's motion
        velocities[0] = r_vel[0]
        accelerations[0] = r_acc[0]
    velocities[-1] = 0.0
    accelerations[-1] = 0.0
    phases = np.interp(rel, generated.times, generated.phases)
    out = SplicedTrajectory(
        generated.robot, phases, times - stamp, mean, std, velocities=velocities, accelerations=accelerations
    )
    if jump <= 1e-9:
        note = ""
    elif from_state:
        note = (
            f"starts where it is ({jump:.3g} {unit} from the generated start, {where}), joining it within {span:.2f} s"
        )
    else:
        note = f"spliced onto its last trajectory ({jump:.3g} {unit} from the new one, {where}) within {span:.2f} s"
    return Splice(out, note, jump)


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
    """(current - start per dimension, the jump, which dimensions it is measured in).

    Angle offsets (a base's yaw) are taken the short way round; the jump is the kind's start_jump (an
    arm's largest joint offset, a base's distance in x, y).
    """
    offset = np.asarray(current, dtype=np.float64) - np.asarray(start, dtype=np.float64)
    for a in robot.kind_spec.angle_dimensions(robot):
        offset[a] = (offset[a] + math.pi) % (2 * math.pi) - math.pi
    jump, where = robot.kind_spec.start_jump(robot, offset)
    return offset, jump, where


def start_from(robot: Robot, trajectory: GeneratedTrajectory, current: np.ndarray, approach_time: float) -> StartCheck:
    """The trajectory begun at `current` and joining the generated one after `approach_time` s.

    Refused (trajectory None) when the jump exceeds the robot's max_start_jump.
    """
    offset, jump, where = start_offset(robot, trajectory.mean[0], current)
    unit = robot.kind_spec.unit
    if jump > max_start_jump(robot):
        return StartCheck(
            None,
            f"refused: starts {jump:.3g} {unit} from where it is ({where}; "
            f"max_start_jump {max_start_jump(robot):g} {unit})",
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
    if not robot.kind_spec.limits_joint_velocities or len(trajectory.times) < 2:
        return ""
    dt = np.diff(trajectory.times)
    rates = np.abs(np.diff(trajectory.mean, axis=0)) / dt[:, None]
    peak = rates.max(axis=0)
    velocities = getattr(trajectory, "velocities", None)
    if velocities is not None and np.shape(velocities) == np.shape(trajectory.mean):  # what the points carry
        peak = np.maximum(peak, np.abs(velocities).max(axis=0))
    limits = joint_velocity_limits(robot)
    over = np.flatnonzero(peak > limits)
    if not len(over):
        return ""
    parts = [
        f"{robot.joints[d]} would move at up to {peak[d]:.3g} {robot.kind_spec.unit}/s (velocity_limits {limits[d]:g}"
        + (", the default" if robot.joints[d] not in robot.velocity_limits else "")
        + ")"
        for d in over
    ]
    return "refused: " + "; ".join(parts)
