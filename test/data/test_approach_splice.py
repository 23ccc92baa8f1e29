"""data/approach.py's splice and defaults, against data/jtc.py's JTC sampling: what transfer_node sends
starts where the controller's reference is, blends into the prediction, and is what JTC accepts."""

from __future__ import annotations

import math

import numpy as np

from corr_transfer.data.approach import (
    DEFAULT_JOINT_VELOCITY,
    DEFAULT_MAX_START_JUMP,
    check_velocities,
    hold,
    splice,
)
from corr_transfer.data.jtc import ActiveTrajectory, ReceivedTrajectory, check_received
from corr_transfer.data.trajectory import GeneratedTrajectory
from corr_transfer.robots import robot_set_from_dict

ROBOTS = robot_set_from_dict(
    {
        "robots": [
            {"name": "b", "kind": "mobile", "state_topic": "/b/odom", "command_topic": "/b/plan"},
            {
                "name": "a",
                "kind": "manipulator",
                "joints": ["j1", "j2"],
                "state_topic": "/a/js",
                "command_topic": "/a/jt",
            },
        ]
    }
)
ARM = ROBOTS["a"]


def prediction(offset=0.0, seconds=4.0, points=41):
    times = np.linspace(0.0, seconds, points)
    mean = np.column_stack([0.2 * np.sin(times) + offset, 0.1 * times])
    return GeneratedTrajectory("a", times / seconds, times, mean, np.full_like(mean, 0.01))


def as_sent(spliced, stamp):
    return ReceivedTrajectory(stamp, spliced.times, spliced.mean, spliced.velocities, spliced.accelerations)


def test_a_first_trajectory_starts_at_the_state_and_joins_the_prediction():
    here = np.array([0.1, -0.1])
    out = splice(ARM, prediction(), origin=100.0, stamp=100.0, reference=hold(here), lead=0.1, approach_time=1.0)
    t = out.trajectory
    assert not out.refused and "starts where it is" in out.note
    assert math.isclose(t.times[0], 0.1) and np.allclose(t.mean[0], here) and np.allclose(t.velocities[0], 0.0)
    late, p = t.times > 1.15, prediction()
    want = np.column_stack([np.interp(t.times[late], p.times, p.mean[:, d]) for d in range(2)])
    assert np.allclose(t.mean[late], want, atol=1e-12)  # the prediction itself after lead + approach
    assert np.all(t.velocities[-1] == 0.0) and np.all(t.accelerations[-1] == 0.0)
    assert check_received(as_sent(t, 100.0), 2) == ""


def test_a_republication_continues_the_reference_without_a_step():
    """The last trajectory sampled as JTC samples it: the next one, from a changed prediction, starts
    exactly there, with its velocity; switching at its arrival moves the reference by nothing."""
    first = splice(ARM, prediction(), 100.0, 100.0, hold(np.array([0.1, -0.1])), 0.1, 1.0).trajectory
    sent = ActiveTrajectory(as_sent(first, 100.0), 100.0, (np.array([0.1, -0.1]), np.zeros(2), np.zeros(2)))
    now = 100.6
    again = splice(ARM, prediction(offset=0.05), 100.0, now, sent.sample, 0.1, 1.0, from_state=False)
    assert "spliced onto its last trajectory" in again.note, again.note
    t = again.trajectory
    pos, vel, acc = sent.sample(now + 0.1)
    assert np.allclose(t.mean[0], pos) and np.allclose(t.velocities[0], vel) and np.allclose(t.accelerations[0], acc)
    new = ActiveTrajectory(as_sent(t, now), now, sent.sample(now))
    ticks = np.arange(now, now + 1.5, 0.01)
    old_ref = np.array([sent.sample(x)[0] for x in ticks[:1]])
    new_ref = np.array([new.sample(x)[0] for x in ticks])
    assert np.allclose(new_ref[0], old_ref[0])  # no step at the switch
    assert np.abs(np.diff(new_ref, axis=0)).max() < 0.01  # within 1 rad/s at 100 Hz: no jump anywhere
    # The prediction's end on the same time line (origin 100 s + 4 s).
    assert math.isclose(now + t.times[-1], 104.0)


def test_the_defaults_apply_where_the_robot_set_says_nothing():
    far = splice(ARM, prediction(), 0.0, 0.0, hold(np.array([DEFAULT_MAX_START_JUMP + 0.1, 0.0])), 0.1, 1.0)
    assert far.refused and "max_start_jump 0.5 rad, the default" in far.note, far.note
    # 0.45 rad within 0.2 s: faster than pi rad/s.
    quick = splice(ARM, prediction(points=401), 0.0, 0.0, hold(np.array([0.45, 0.0])), 0.1, 0.2)
    reason = check_velocities(ARM, quick.trajectory)
    assert f"velocity_limits {DEFAULT_JOINT_VELOCITY:g}, the default" in reason, reason
    assert check_velocities(ARM, splice(ARM, prediction(), 0.0, 0.0, hold(np.zeros(2)), 0.1, 1.0).trajectory) == ""


def test_a_prediction_already_past_goes_to_its_end_within_the_approach():
    t = splice(ARM, prediction(), origin=0.0, stamp=10.0, reference=hold(np.zeros(2)), lead=0.1, approach_time=1.0)
    assert len(t.trajectory.times) == 2 and math.isclose(t.trajectory.times[-1], 1.1)
    assert np.allclose(t.trajectory.mean[-1], prediction().mean[-1])


def test_an_active_trajectory_as_reference_splices_as_its_sample_does():
    """transfer_node passes the last trajectory itself (sampled at all of a splice's approach times at
    once, ActiveTrajectory.sample_many) where it used to pass its `sample`, called time by time: the same
    trajectory, to rounding, for arms and bases, approach times short and long."""
    rng = np.random.default_rng(5)
    for robot in (ARM, ROBOTS["b"]):
        dims = robot.state_size
        for approach_time in (0.0, 0.3, 1.0, 10.0):
            first = splice(robot, prediction_of(robot, rng), 100.0, 100.0, hold(np.zeros(dims)), 0.1, 1.0).trajectory
            sent = ActiveTrajectory(as_sent(first, 100.0), 100.0, (np.zeros(dims), np.zeros(dims), np.zeros(dims)))
            args = (robot, prediction_of(robot, rng), 100.0, 100.4, None, 0.1, approach_time, False)
            whole = splice(*args[:4], sent, *args[5:])
            by_time = splice(*args[:4], sent.sample, *args[5:])
            assert whole.note == by_time.note and math.isclose(whole.jump, by_time.jump, abs_tol=1e-12)
            for field in ("times", "mean", "std", "velocities", "accelerations"):
                a, b = getattr(whole.trajectory, field), getattr(by_time.trajectory, field)
                assert a.shape == b.shape and np.allclose(a, b, rtol=1e-12, atol=1e-12), (robot.name, field)


def prediction_of(robot, rng, seconds=4.0, points=41):
    times = np.linspace(0.0, seconds, points)
    mean = 0.2 * np.sin(times[:, None] + rng.uniform(0, 3, robot.state_size))
    return GeneratedTrajectory(robot.name, times / seconds, times, mean, np.full_like(mean, 0.01))
