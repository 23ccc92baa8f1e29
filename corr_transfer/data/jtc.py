"""A received JointTrajectory sampled as ROS 2 Jazzy's joint_trajectory_controller (JTC) samples it.

Used by bridge_node (which executes every trajectory it receives this way and publishes the resulting
reference) and by transfer_node (which splices a new trajectory onto where the previous one puts the
controller's reference). Plain numpy: no rclpy.

Follows ros2_controllers (Jazzy, 4.x) joint_trajectory_controller:
- `Trajectory::sample` (src/trajectory.cpp): a header stamp of 0 means "start at the first sample",
  i.e. on receipt; before the first point the reference is interpolated from the state the controller
  had when it first sampled the trajectory (`set_point_before_trajectory_msg`) to the first point, which
  it reaches at stamp + its time_from_start (a start in the future is therefore approached at once, not
  waited for); between points the segment holding the sample time is interpolated; past the last point
  that point is held, with zero velocity and acceleration where the message gave none.
- `Trajectory::interpolate_between_points`: linear when either end lacks velocities, cubic with
  velocities, quintic with velocities and accelerations at both ends (the same coefficients); a sample
  time outside the segment is clamped to it and then interpolated linearly, as there.
- `JointTrajectoryController::validate_trajectory_msg` (src/joint_trajectory_controller.cpp), in
  `check_received`: empty trajectories are rejected (Jazzy discards them, ros2_controllers#902), point
  times must strictly increase, every point needs one position per joint and velocities / accelerations
  either absent or one per joint, a non-zero stamp whose last point lies in the past is rejected, and
  (Jazzy's default allow_nonzero_velocity_at_trajectory_end: false, #834) the last point's velocities
  must be zero.
- A received trajectory replaces the active one (the topic interface; the action preempts the same way);
  a start in the past is sampled at now, so the reference moves to wherever the new trajectory is at
  now: only a trajectory that starts where the reference is avoids a step.

Simplifications (where this differs from the C++):
- The state before the first point is whatever the caller passes: bridge_node passes the reference it
  had at arrival, as JTC does with `open_loop_control: true`; Jazzy's default (closed loop) takes the
  measured state, which differs from the reference by the tracking error.
- Velocities and accelerations are given for every point or for none (`ReceivedTrajectory` holds one
  array per field); `from_joint_trajectory` refuses mixed messages, which JTC would interpolate segment
  by segment with whatever both ends have.
- Accelerations without velocities are refused: JTC's interpolate_between_points has no case for them
  and outputs zeros.
- Points must carry positions (no `allow_integration_in_goal_trajectories`), joint sets must match the
  controller's exactly (no `allow_partial_joints_goal`), continuous joints are not wrapped (no angle
  wraparound), and a negative time_from_start is refused.
- Sampling before the arrival time (which JTC refuses to sample) returns the state at arrival;
  tolerances, goal handling and the command sent one update period ahead are left out.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

# JTC compares the last point's velocities with std::numeric_limits<float>::epsilon().
END_VELOCITY_EPSILON = float(np.finfo(np.float32).eps)

State = tuple[np.ndarray, np.ndarray, np.ndarray]


@dataclass
class ReceivedTrajectory:
    """What a JointTrajectory message carries, in plain arrays (joint columns in the controller's order)."""

    stamp: float  # header.stamp in seconds; 0.0 means "start on receipt"
    times: np.ndarray  # (K,) time_from_start of each point, seconds, strictly increasing
    positions: np.ndarray  # (K, D)
    velocities: np.ndarray | None = None  # (K, D) or None when the message has none
    accelerations: np.ndarray | None = None  # (K, D) or None


def _seconds(stamp: Any) -> float:
    return float(stamp.sec) + float(stamp.nanosec) * 1e-9


def from_joint_trajectory(msg: Any, joints: Sequence[str]) -> ReceivedTrajectory:
    """A trajectory_msgs/JointTrajectory (rclpy or rosbags message) as arrays in `joints` order.

    Raises ValueError naming what is wrong: joint names that are not exactly `joints`, a point whose
    fields have the wrong length, velocities or accelerations on some points only, or efforts (which
    Jazzy's JTC refuses too). Times and values are checked by `check_received`.
    """
    names = [str(n) for n in msg.joint_names]
    if not names:
        raise ValueError("empty joint names")
    if len(set(names)) != len(names):
        raise ValueError(f"joint names repeat: {names}")
    if sorted(names) != sorted(joints):
        missing = [j for j in joints if j not in names]
        unknown = [n for n in names if n not in joints]
        raise ValueError(
            f"joints {names} are not the controller's {list(joints)}"
            + (f" (missing {missing})" if missing else "")
            + (f" (unknown {unknown})" if unknown else "")
        )
    order = [names.index(j) for j in joints]
    points = list(msg.points)
    count, dims = len(points), len(names)

    def field(name: str, required: bool) -> np.ndarray | None:
        rows = [list(getattr(p, name)) for p in points]
        given = [len(r) > 0 for r in rows]
        if not any(given) and not required:
            return None
        if not all(given):
            missing = given.index(False)
            raise ValueError(
                f"point {missing} has no {name}"
                + ("" if required else f" while others have (give {name} on every point or none)")
            )
        for i, r in enumerate(rows):
            if len(r) != dims:
                raise ValueError(f"point {i} has {len(r)} {name} for {dims} joints")
        return np.array(rows, dtype=float).reshape(count, dims)[:, order]

    if any(len(p.effort) for p in points):
        raise ValueError("points carry efforts (a joint_trajectory_controller refuses them)")
    positions = field("positions", True) if points else np.zeros((0, dims))
    assert positions is not None
    return ReceivedTrajectory(
        stamp=_seconds(msg.header.stamp),
        times=np.array([_seconds(p.time_from_start) for p in points], dtype=float),
        positions=positions,
        velocities=field("velocities", False) if points else None,
        accelerations=field("accelerations", False) if points else None,
    )


def check_received(
    received: ReceivedTrajectory,
    dimensions: int,
    now: float | None = None,
    allow_nonzero_velocity_at_end: bool = False,
) -> str:
    """Why Jazzy's JTC would reject `received` ('' when it would accept it; see the module docstring).

    `now` (the controller's clock, seconds): also reject a trajectory with a non-zero stamp that ended
    before it. `allow_nonzero_velocity_at_end` is JTC's parameter of that name (Jazzy default false).
    """
    times = np.asarray(received.times, dtype=float)
    positions = np.asarray(received.positions, dtype=float)
    if times.ndim != 1 or len(times) == 0:
        return "empty trajectory (no points): a joint_trajectory_controller discards it"
    count = len(times)
    if positions.shape != (count, dimensions):
        return f"positions have shape {positions.shape}, expected ({count}, {dimensions})"
    for name, values in (("velocities", received.velocities), ("accelerations", received.accelerations)):
        if values is not None and np.shape(values) != (count, dimensions):
            return f"{name} have shape {np.shape(values)}, expected ({count}, {dimensions})"
    if received.accelerations is not None and received.velocities is None:
        return "accelerations without velocities (a joint_trajectory_controller would sample zeros)"
    fields = [positions] + [np.asarray(v) for v in (received.velocities, received.accelerations) if v is not None]
    if not (
        math.isfinite(received.stamp) and np.all(np.isfinite(times)) and all(np.all(np.isfinite(f)) for f in fields)
    ):
        return "non-finite stamp, times or values"
    if received.stamp < 0:
        return f"negative header stamp {received.stamp}"
    if times[0] < 0:
        return f"negative time_from_start {times[0]:g} s at point 0"
    steps = np.diff(times)
    if np.any(steps <= 0):
        i = int(np.argmax(steps <= 0))
        return (
            f"time_from_start does not strictly increase between points {i} and {i + 1} "
            f"({times[i]:g}, {times[i + 1]:g} s)"
        )
    if not allow_nonzero_velocity_at_end and received.velocities is not None:
        end = np.abs(np.asarray(received.velocities, dtype=float)[-1])
        if np.any(end > END_VELOCITY_EPSILON):
            j = int(np.argmax(end))
            return f"the last point's velocity is not zero ({end[j]:g} at joint {j})"
    if now is not None and received.stamp != 0.0 and received.stamp + times[-1] < now:
        return f"ends in the past: stamp {received.stamp:.3f} s + {times[-1]:.3f} s is before now ({now:.3f} s)"
    return ""


def interpolate(
    t0: float,
    a: tuple[np.ndarray, np.ndarray | None, np.ndarray | None],
    t1: float,
    b: tuple[np.ndarray, np.ndarray | None, np.ndarray | None],
    t: float,
) -> State:
    """JTC's interpolate_between_points: (pos, vel, acc) at t between states a (at t0) and b (at t1).

    Linear unless both ends have velocities (cubic) or velocities and accelerations (quintic); a time
    outside [t0, t1] is clamped to it and interpolated linearly.
    """
    pa, va, aa = a
    pb, vb, ab = b
    span = t1 - t0
    s = t - t0
    has_velocity = va is not None and vb is not None
    has_accel = aa is not None and ab is not None
    if s < 0.0:
        s, has_velocity, has_accel = 0.0, False, False
    if s > span:
        s, has_velocity, has_accel = span, False, False
    zero = np.zeros_like(pa)
    if not has_velocity:  # linear (also JTC's choice when only accelerations are given: see check_received)
        slope = (pb - pa) / span if span != 0.0 else zero
        return pa + slope * s, slope.copy(), zero
    assert va is not None and vb is not None
    if not has_accel:  # cubic
        c2 = c3 = zero
        if span != 0.0:
            c2 = (-3.0 * pa + 3.0 * pb - 2.0 * va * span - vb * span) / span**2
            c3 = (2.0 * pa - 2.0 * pb + va * span + vb * span) / span**3
        return (
            pa + va * s + c2 * s**2 + c3 * s**3,
            va + 2.0 * c2 * s + 3.0 * c3 * s**2,
            2.0 * c2 + 6.0 * c3 * s,
        )
    assert aa is not None and ab is not None
    c2 = 0.5 * aa
    c3 = c4 = c5 = zero
    if span != 0.0:  # quintic
        c3 = (-20.0 * pa + 20.0 * pb - 3.0 * aa * span**2 + ab * span**2 - 12.0 * va * span - 8.0 * vb * span) / (
            2.0 * span**3
        )
        c4 = (30.0 * pa - 30.0 * pb + 3.0 * aa * span**2 - 2.0 * ab * span**2 + 16.0 * va * span + 14.0 * vb * span) / (
            2.0 * span**4
        )
        c5 = (-12.0 * pa + 12.0 * pb - aa * span**2 + ab * span**2 - 6.0 * va * span - 6.0 * vb * span) / (
            2.0 * span**5
        )
    return (
        pa + va * s + c2 * s**2 + c3 * s**3 + c4 * s**4 + c5 * s**5,
        va + 2.0 * c2 * s + 3.0 * c3 * s**2 + 4.0 * c4 * s**3 + 5.0 * c5 * s**4,
        2.0 * c2 + 6.0 * c3 * s + 12.0 * c4 * s**2 + 20.0 * c5 * s**3,
    )


def _interpolate_many(
    t0: float | np.ndarray,
    a: tuple[np.ndarray, np.ndarray | None, np.ndarray | None],
    t1: float | np.ndarray,
    b: tuple[np.ndarray, np.ndarray | None, np.ndarray | None],
    t: np.ndarray,
) -> State:
    """interpolate() at each of `t` (N,): t0, t1 scalars or (N,), the states' arrays (D,) or (N, D), a
    velocity or acceleration None for all. The same formulas, on arrays: each row is what interpolate()
    gives for it but for rounding."""
    pa, va, aa = a
    pb, vb, ab = b
    t0 = np.asarray(t0, dtype=float).reshape(-1, 1)
    span = np.asarray(t1, dtype=float).reshape(-1, 1) - t0
    s = t.reshape(-1, 1) - t0
    outside = (s < 0.0) | (s > span)  # clamped to the segment, and linear there
    s = np.minimum(np.maximum(s, 0.0), span)
    pa, pb = np.broadcast_arrays(pa, pb)
    with np.errstate(divide="ignore", invalid="ignore"):  # a zero span takes the zero slope below
        slope = np.where(span != 0.0, (pb - pa) / span, 0.0)
        lin = (pa + slope * s, slope, np.zeros_like(slope))
        if va is None or vb is None:
            return lin
        if aa is None or ab is None:  # cubic
            c2 = np.where(span != 0.0, (-3.0 * pa + 3.0 * pb - 2.0 * va * span - vb * span) / span**2, 0.0)
            c3 = np.where(span != 0.0, (2.0 * pa - 2.0 * pb + va * span + vb * span) / span**3, 0.0)
            poly = (
                pa + va * s + c2 * s**2 + c3 * s**3,
                va + 2.0 * c2 * s + 3.0 * c3 * s**2,
                2.0 * c2 + 6.0 * c3 * s,
            )
        else:  # quintic
            c2 = 0.5 * aa
            c3 = (-20.0 * pa + 20.0 * pb - 3.0 * aa * span**2 + ab * span**2 - 12.0 * va * span - 8.0 * vb * span) / (
                2.0 * span**3
            )
            c4 = (
                30.0 * pa - 30.0 * pb + 3.0 * aa * span**2 - 2.0 * ab * span**2 + 16.0 * va * span + 14.0 * vb * span
            ) / (2.0 * span**4)
            c5 = (-12.0 * pa + 12.0 * pb - aa * span**2 + ab * span**2 - 6.0 * va * span - 6.0 * vb * span) / (
                2.0 * span**5
            )
            c3, c4, c5 = (np.where(span != 0.0, c, 0.0) for c in (c3, c4, c5))
            poly = (
                pa + va * s + c2 * s**2 + c3 * s**3 + c4 * s**4 + c5 * s**5,
                va + 2.0 * c2 * s + 3.0 * c3 * s**2 + 4.0 * c4 * s**3 + 5.0 * c5 * s**4,
                2.0 * c2 + 6.0 * c3 * s + 12.0 * c4 * s**2 + 20.0 * c5 * s**3,
            )
    if not outside.any():  # as usual: every time within its segment
        return poly
    return tuple(np.where(outside, x, y) for x, y in zip(lin, poly))  # type: ignore[return-value]


class ActiveTrajectory:
    """One trajectory as Jazzy's joint_trajectory_controller holds and samples it (Trajectory::sample).

    `arrival`: the controller time of its first sample (when it was received); `state_at_arrival`: the
    controller's reference (pos, vel, acc) then; a velocity or acceleration of None means the controller
    has no such state (JTC without velocity state interfaces), so the approach to the first point is
    linear. Raises ValueError (check_received's reason) for a trajectory JTC would reject.
    """

    def __init__(
        self,
        received: ReceivedTrajectory,
        arrival: float,
        state_at_arrival: tuple[np.ndarray, np.ndarray | None, np.ndarray | None],
    ) -> None:
        positions = np.asarray(received.positions, dtype=float)
        dims = positions.shape[1] if positions.ndim == 2 else 0
        problem = check_received(received, dims)
        if problem:
            raise ValueError(problem)
        pos, vel, acc = state_at_arrival
        before_pos = np.asarray(pos, dtype=float).reshape(-1)
        if before_pos.shape != (dims,):
            raise ValueError(f"the state at arrival has {before_pos.size} positions for {dims} joints")
        self.received = received
        self.arrival = float(arrival)
        self.times = np.asarray(received.times, dtype=float)
        self.positions = positions
        self.velocities = None if received.velocities is None else np.asarray(received.velocities, dtype=float)
        self.accelerations = None if received.accelerations is None else np.asarray(received.accelerations, dtype=float)
        self.before: tuple[np.ndarray, np.ndarray | None, np.ndarray | None] = (
            before_pos,
            None if vel is None else np.asarray(vel, dtype=float).reshape(dims),
            None if acc is None or vel is None else np.asarray(acc, dtype=float).reshape(dims),
        )

    @property
    def dimensions(self) -> int:
        return int(self.positions.shape[1])

    @property
    def start(self) -> float:
        """The trajectory's start time: its stamp, or its arrival when the stamp is 0."""
        return self.received.stamp if self.received.stamp != 0.0 else self.arrival

    @property
    def end(self) -> float:
        """When its last point is reached: start + the last time_from_start."""
        return self.start + float(self.times[-1])

    def _point(self, i: int) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        return (
            self.positions[i],
            None if self.velocities is None else self.velocities[i],
            None if self.accelerations is None else self.accelerations[i],
        )

    def sample(self, t: float) -> State:
        """(pos, vel, acc) as JTC samples at controller time t (see the module docstring)."""
        zero = np.zeros(self.dimensions)
        if t < self.arrival:  # JTC refuses to sample before its first sample; the state then is the best answer
            pos, vel, acc = self.before
            return pos.copy(), (zero if vel is None else vel.copy()), (zero.copy() if acc is None else acc.copy())
        start = self.start
        first = start + float(self.times[0])
        if t < first:
            return interpolate(self.arrival, self.before, first, self._point(0), t)
        k = int(np.searchsorted(self.times, t - start, side="right"))  # the first point later than t
        if k >= len(self.times):  # played out: hold the last point
            pos, vel, acc = self._point(len(self.times) - 1)
            return pos.copy(), (zero if vel is None else vel.copy()), (zero.copy() if acc is None else acc.copy())
        return interpolate(
            start + float(self.times[k - 1]), self._point(k - 1), start + float(self.times[k]), self._point(k), t
        )

    def __call__(self, t: float) -> State:
        """sample(t): an ActiveTrajectory is a reference for data/approach.py `splice` (which then samples
        it with sample_many)."""
        return self.sample(t)

    def sample_many(self, times: Sequence[float] | np.ndarray) -> State:
        """sample() at each of `times`: arrays (N, D) of positions, velocities and accelerations.

        The same cases and formulas as sample(), each applied to all the times it holds for at once (a
        splice samples ~20 times per target: one by one that was ~1 ms of small numpy calls, issue 41);
        equal to sample() but for rounding (numpy's powers and Python's differ in the last bit)."""
        t = np.asarray(times, dtype=float).reshape(-1)
        dims = self.dimensions
        pos, vel, acc = np.zeros((len(t), dims)), np.zeros((len(t), dims)), np.zeros((len(t), dims))

        def put(mask: np.ndarray, state: tuple[np.ndarray, np.ndarray | float, np.ndarray | float]) -> None:
            pos[mask], vel[mask], acc[mask] = state

        before = t < self.arrival
        b_pos, b_vel, b_acc = self.before
        put(before, (b_pos, 0.0 if b_vel is None else b_vel, 0.0 if b_acc is None else b_acc))
        start = self.start
        first = start + float(self.times[0])
        approach = ~before & (t < first)
        if approach.any():
            put(approach, _interpolate_many(self.arrival, self.before, first, self._point(0), t[approach]))
        rest = np.flatnonzero(~before & ~approach)
        k = np.searchsorted(self.times, t[rest] - start, side="right")  # the first point later than each
        played = k >= len(self.times)
        if played.any():  # played out: hold the last point
            last = len(self.times) - 1
            v, a = self.velocities, self.accelerations
            put(rest[played], (self.positions[last], 0.0 if v is None else v[last], 0.0 if a is None else a[last]))
        k, rest = k[~played], rest[~played]
        if len(k):
            put(
                rest,
                _interpolate_many(
                    start + self.times[k - 1], self._point(k - 1), start + self.times[k], self._point(k), t[rest]
                ),
            )
        return pos, vel, acc


def hold(position: np.ndarray, time_from_start: float = 0.0) -> ReceivedTrajectory:
    """A one-point trajectory at `position`, started on receipt: what JTC holds at activation and after
    a stop (a point at time_from_start > 0 makes the controller move there from its reference instead)."""
    position = np.asarray(position, dtype=float).reshape(1, -1)
    return ReceivedTrajectory(stamp=0.0, times=np.array([float(time_from_start)]), positions=position)


class TrajectoryController:
    """What a joint_trajectory_controller does with the trajectories it receives, for one joint group.

    Each accepted trajectory replaces the active one and is sampled from the reference the controller
    had when it arrived (before any trajectory: the position it was given, at rest, as JTC holds the
    current position at activation). A rejected one changes nothing.
    """

    def __init__(self, joints: Sequence[str], allow_nonzero_velocity_at_end: bool = False) -> None:
        self.joints = tuple(joints)
        self.allow_nonzero_velocity_at_end = allow_nonzero_velocity_at_end
        self.active: ActiveTrajectory | None = None

    def receive(self, received: ReceivedTrajectory, now: float, position: np.ndarray) -> str:
        """Take `received` at controller time `now` ('' when accepted, else why it was rejected);
        `position` is the joints' position, used when no trajectory was active."""
        problem = check_received(received, len(self.joints), now, self.allow_nonzero_velocity_at_end)
        if problem:
            return problem
        if self.active is not None:
            state = self.active.sample(now)
        else:
            position = np.asarray(position, dtype=float).reshape(-1)
            state = (position, np.zeros_like(position), np.zeros_like(position))
        self.active = ActiveTrajectory(received, now, state)
        return ""

    def reference(self, t: float) -> State | None:
        """The reference (pos, vel, acc) at controller time t; None before any trajectory."""
        return None if self.active is None else self.active.sample(t)

    def release(self) -> None:
        """Forget the active trajectory (the next one starts from the position it is given)."""
        self.active = None
