"""The base's path tracker (corr_transfer.data.tracking) and starting from where a robot is
(corr_transfer.data.approach), without ROS: a kinematic differential-drive base with a lagging
drive stands in for the real one."""

from __future__ import annotations

import math

import numpy as np
import pytest

from corr_transfer.data.approach import check_velocities, start_from
from corr_transfer.data.tracking import DONE, PathTracker, TrackerLimits, wrap
from corr_transfer.data.trajectory import GeneratedTrajectory
from corr_transfer.robots import robot_set_from_dict

LIMITS = TrackerLimits(linear_speed=0.5, angular_speed=1.2, linear_accel=1.0, angular_accel=2.5)


def drive(tracker, pose, seconds, rate=20.0, lag=0.1, substeps=10):
    """Run the tracker at `rate` Hz against a unicycle whose speeds follow the command with a first-order lag."""
    pose = np.array(pose, dtype=float)
    v = w = 0.0
    commands = []
    for k in range(int(seconds * rate)):
        cmd = tracker.update(k / rate, pose)
        commands.append(cmd)
        for _ in range(substeps):
            h = 1.0 / rate / substeps
            v += (cmd[0] - v) * h / lag
            w += (cmd[1] - w) * h / lag
            pose += h * np.array([v * math.cos(pose[2]), v * math.sin(pose[2]), w])
    return pose, np.array(commands)


def s_curve(seconds=10.0, backwards=False):
    times = np.linspace(0.0, seconds, 101)
    s = times / seconds
    x = 2.0 * s
    y = 0.5 * np.sin(np.pi * s)
    heading = np.arctan2(np.gradient(y), np.gradient(x))
    if backwards:  # the same curve driven in reverse: yaw opposite to the motion
        heading = heading + np.pi
    return times, np.column_stack([x, y, heading])


@pytest.mark.parametrize("backwards", [False, True])
def test_follows_a_timed_path_from_an_offset_start_within_the_limits(backwards):
    times, states = s_curve(backwards=backwards)
    tracker = PathTracker(LIMITS)
    tracker.set_path(times, states, start=0.5)
    start = states[0] + np.array([-0.15, 0.1, 0.3])
    pose, commands = drive(tracker, start, 20.0)
    assert tracker.status == DONE
    assert math.hypot(*(pose[:2] - states[-1, :2])) < 0.05, pose
    assert abs(wrap(pose[2] - states[-1, 2])) < 0.1
    assert np.all(np.abs(commands[:, 0]) <= LIMITS.linear_speed + 1e-9)
    assert np.all(np.abs(commands[:, 1]) <= LIMITS.angular_speed + 1e-9)
    dv = np.abs(np.diff(commands, axis=0)) * 20.0
    assert np.all(dv[:, 0] <= LIMITS.linear_accel + 1e-6) and np.all(dv[:, 1] <= LIMITS.angular_accel + 1e-6)
    assert np.all(commands[-1] == 0.0)  # stopped
    if backwards:
        assert np.mean(commands[:, 0] < 0) > 0.5  # it drove the path backwards, as planned


def test_keeps_to_the_schedule():
    """Halfway through the time, the base is near the path's halfway pose (not racing ahead or lagging)."""
    times, states = s_curve()
    tracker = PathTracker(LIMITS)
    tracker.set_path(times, states, start=0.0)
    pose, _ = drive(tracker, states[0], 5.0)
    assert math.hypot(*(pose[:2] - states[50, :2])) < 0.15


def test_waits_for_its_start_and_stops_when_told():
    times, states = s_curve()
    tracker = PathTracker(LIMITS)
    assert tracker.update(0.0, states[0]) == (0.0, 0.0)  # no path: zero
    tracker.set_path(times, states, start=2.0)
    assert tracker.update(1.0, states[0]) == (0.0, 0.0) and tracker.status == "waiting"
    assert tracker.update(2.5, states[0])[0] > 0
    tracker.stop()
    assert not tracker.active


def test_a_goal_it_cannot_reach_times_out():
    tracker = PathTracker(TrackerLimits(linear_speed=0.01))
    tracker.set_path(np.array([0.0, 1.0]), np.array([[0.0, 0.0, 0.0], [3.0, 0.0, 0.0]]), start=0.0)
    drive(tracker, [0.0, 0.0, 0.0], 10.0)
    assert tracker.status == "timed out" and not tracker.active


def test_bad_paths_are_refused():
    tracker = PathTracker()
    with pytest.raises(ValueError):
        tracker.set_path(np.array([0.0, 0.0]), np.zeros((2, 3)), 0.0)
    with pytest.raises(ValueError):
        tracker.set_path(np.array([0.0, 1.0]), np.array([[0.0, np.nan, 0.0], [1, 1, 1]]), 0.0)


def test_limits_from_the_robot_set():
    robots = robot_set_from_dict(
        {
            "robots": [
                {
                    "name": "b",
                    "kind": "mobile",
                    "state_topic": "/b/odom",
                    "command_topic": "/b/plan",
                    "velocity_limits": {"linear": 0.3},
                    "acceleration_limits": {"angular": 4.0},
                },
                {"name": "a", "kind": "manipulator", "joints": ["j"], "state_topic": "/a/js", "command_topic": "/a/jt"},
            ]
        }
    )
    limits = TrackerLimits.of(robots["b"])
    assert (limits.linear_speed, limits.angular_speed, limits.angular_accel) == (0.3, 1.0, 4.0)


# --------------------------------------------------------------- starting from where the robot is

ARM = robot_set_from_dict(
    {
        "robots": [
            {
                "name": "b",
                "kind": "mobile",
                "state_topic": "/b/odom",
                "command_topic": "/b/plan",
                "max_start_jump": 0.2,
            },
            {
                "name": "a",
                "kind": "manipulator",
                "joints": ["j1", "j2"],
                "state_topic": "/a/js",
                "command_topic": "/a/jt",
                "velocity_limits": {"j1": 1.0},
                "max_start_jump": 0.5,
            },
        ]
    }
)


def arm_trajectory(seconds=4.0):
    times = np.linspace(0.0, seconds, 81)
    mean = np.column_stack([0.2 * np.sin(times), 0.1 * times])
    return GeneratedTrajectory("a", times / seconds, times, mean, np.full_like(mean, 0.01))


def test_starts_from_the_current_state_and_joins_the_path():
    robot, trajectory = ARM["a"], arm_trajectory()
    current = np.array([0.3, -0.2])
    check = start_from(robot, trajectory, current, approach_time=1.0)
    assert not check.refused and "joining it within 1.00 s" in check.note, check.note
    mean = check.trajectory.mean
    assert np.allclose(mean[0], current)
    after = trajectory.times >= 1.0
    assert np.array_equal(mean[after], trajectory.mean[after])  # exactly the generated path from then on
    assert check.trajectory.duration == trajectory.duration
    assert check_velocities(robot, check.trajectory) == ""
    # Already there: unchanged, no note.
    same = start_from(robot, trajectory, trajectory.mean[0], 1.0)
    assert same.trajectory is trajectory and same.note == ""


def test_too_far_or_too_fast_is_refused_with_the_reason():
    robot, trajectory = ARM["a"], arm_trajectory()
    far = start_from(robot, trajectory, np.array([0.0, 0.8]), 1.0)
    assert far.refused and "0.8 rad from where it is (j2; max_start_jump 0.5 rad)" in far.note, far.note
    # 0.45 rad joined within 0.2 s is faster than j1's 1 rad/s.
    quick = start_from(robot, trajectory, np.array([0.45, 0.0]), 0.2)
    assert not quick.refused
    reason = check_velocities(robot, quick.trajectory)
    assert reason.startswith("refused: j1 would move at up to") and "velocity_limits 1)" in reason, reason


def test_a_base_starts_where_its_odometry_is_the_short_way_round():
    robot = ARM["b"]
    times = np.linspace(0.0, 5.0, 51)
    mean = np.column_stack([times * 0.1, np.zeros_like(times), np.full_like(times, math.pi - 0.05)])
    trajectory = GeneratedTrajectory("b", times / 5.0, times, mean, np.zeros_like(mean))
    check = start_from(robot, trajectory, np.array([0.1, 0.0, -math.pi + 0.05]), 1.0)
    assert not check.refused and check.jump == pytest.approx(0.1)
    assert check.trajectory.mean[0, 2] == pytest.approx(math.pi + 0.05)  # +0.1 rad, not -2 pi + 0.1
    assert start_from(robot, trajectory, np.array([1.0, 0.0, math.pi]), 1.0).refused
