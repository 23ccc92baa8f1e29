"""corr_transfer.data.jtc: trajectories sampled as Jazzy's joint_trajectory_controller samples them."""

from __future__ import annotations

import numpy as np
import pytest

from corr_transfer.data.jtc import (
    ActiveTrajectory,
    ReceivedTrajectory,
    TrajectoryController,
    check_received,
    from_joint_trajectory,
    hold,
    interpolate,
)

REST = (np.zeros(2), np.zeros(2), np.zeros(2))


def received(times, positions, velocities=None, accelerations=None, stamp=0.0):
    def arr(v):
        return None if v is None else np.asarray(v, dtype=float)

    return ReceivedTrajectory(
        stamp, np.asarray(times, dtype=float), arr(positions), arr(velocities), arr(accelerations)
    )


def test_linear_between_points_and_the_last_point_held():
    traj = ActiveTrajectory(received([0.0, 1.0, 3.0], [[0, 0], [1, 2], [1, 0]]), 10.0, REST)
    assert traj.start == 10.0 and traj.end == 13.0
    pos, vel, acc = traj.sample(10.5)
    assert np.allclose(pos, [0.5, 1.0]) and np.allclose(vel, [1.0, 2.0]) and np.allclose(acc, 0.0)
    pos, vel, _ = traj.sample(12.0)  # halfway through the second segment
    assert np.allclose(pos, [1.0, 1.0]) and np.allclose(vel, [0.0, -1.0])
    pos, vel, acc = traj.sample(20.0)  # played out: the last point, at rest (the message gave no velocities)
    assert np.allclose(pos, [1.0, 0.0]) and np.allclose(vel, 0.0) and np.allclose(acc, 0.0)


def test_cubic_and_quintic_segments_meet_their_ends():
    times = [0.0, 0.7, 1.5]
    pos = [[0.0, 1.0], [0.4, 0.2], [1.0, -0.5]]
    vel = [[0.0, 0.0], [0.8, -1.1], [0.0, 0.0]]
    acc = [[0.0, 0.0], [-0.5, 2.0], [0.3, 0.1]]
    for accelerations in (None, acc):
        traj = ActiveTrajectory(received(times, pos, vel, accelerations), 0.0, REST)
        for k, t in enumerate(times):
            for eps in (1e-9, -1e-9):
                if t + eps < 0 or t + eps > times[-1]:
                    continue
                p, v, a = traj.sample(t + eps)
                assert np.allclose(p, pos[k], atol=1e-6) and np.allclose(v, vel[k], atol=1e-6)
                if accelerations is not None:
                    assert np.allclose(a, acc[k], atol=1e-5)
        # The velocity is the position's derivative (a sampled central difference).
        t, h = 1.1, 1e-6
        slope = (traj.sample(t + h)[0] - traj.sample(t - h)[0]) / (2 * h)
        assert np.allclose(slope, traj.sample(t)[1], atol=1e-5)
        rate = (traj.sample(t + h)[1] - traj.sample(t - h)[1]) / (2 * h)
        assert np.allclose(rate, traj.sample(t)[2], atol=1e-4)


def test_cubic_is_the_hermite_spline():
    """JTC's cubic through (p0, v0) and (p1, v1) over T is the cubic Hermite interpolant."""
    p0, v0, p1, v1, span = np.array([0.3]), np.array([1.0]), np.array([-0.2]), np.array([0.5]), 0.8
    for s in np.linspace(0.0, 1.0, 7):
        h00, h10, h01, h11 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s, -2 * s**3 + 3 * s**2, s**3 - s**2
        expected = h00 * p0 + h10 * span * v0 + h01 * p1 + h11 * span * v1
        got = interpolate(2.0, (p0, v0, None), 2.0 + span, (p1, v1, None), 2.0 + s * span)[0]
        assert got == pytest.approx(expected, abs=1e-12)


def test_outside_a_segment_is_clamped_and_linear():
    a = (np.array([0.0]), np.array([5.0]), None)
    b = (np.array([1.0]), np.array([5.0]), None)
    pos, vel, _ = interpolate(0.0, a, 1.0, b, 2.0)
    assert pos == pytest.approx([1.0]) and vel == pytest.approx([1.0])  # linear: (1 - 0) / 1, not 5
    pos, _, _ = interpolate(0.0, a, 1.0, b, -1.0)
    assert pos == pytest.approx([0.0])


def test_before_the_first_point_it_interpolates_from_the_state_at_arrival():
    """Stamp 0: starts on receipt; the first point (time_from_start 1 s) is approached from the reference
    the controller had, continuing its velocity and acceleration when the points carry both."""
    state = (np.array([0.2, -0.1]), np.array([0.3, 0.0]), np.array([-1.0, 0.5]))
    traj = ActiveTrajectory(
        received([1.0, 2.0], [[1.0, 1.0], [2.0, 1.0]], [[0.5, 0.0], [0.0, 0.0]], [[0.0, 0.0], [0.0, 0.0]]),
        5.0,
        state,
    )
    assert traj.start == 5.0
    p, v, a = traj.sample(5.0)
    assert np.allclose(p, state[0]) and np.allclose(v, state[1]) and np.allclose(a, state[2])
    p, v, _ = traj.sample(6.0)
    assert np.allclose(p, [1.0, 1.0]) and np.allclose(v, [0.5, 0.0])
    # Positions only: a straight line from the state at arrival to the first point.
    lin = ActiveTrajectory(received([1.0, 2.0], [[1.0, 1.0], [2.0, 1.0]]), 5.0, state)
    assert np.allclose(lin.sample(5.5)[0], (state[0] + [1.0, 1.0]) / 2)
    # A state without velocities (a controller without velocity state interfaces): linear too.
    nov = ActiveTrajectory(traj.received, 5.0, (state[0], None, None))
    assert np.allclose(nov.sample(5.5)[0], (state[0] + [1.0, 1.0]) / 2)
    # Asked before its arrival (JTC refuses to sample then): the state at arrival.
    assert np.allclose(traj.sample(4.0)[0], state[0])


def test_stamps_in_the_future_and_in_the_past():
    r = received([0.5, 1.5], [[1.0, 0.0], [2.0, 0.0]], stamp=12.0)
    # A start in the future is approached at once: the first point is reached at stamp + 0.5 s.
    future = ActiveTrajectory(r, 10.0, REST)
    assert future.start == 12.0 and future.end == 13.5
    assert np.allclose(future.sample(11.25)[0], [0.5, 0.0])
    assert np.allclose(future.sample(12.5)[0], [1.0, 0.0])
    # A start in the past is sampled at now: the reference is wherever the trajectory is then,
    # not where the controller was (a step of 1.5 rad here).
    past = ActiveTrajectory(r, 13.0, REST)
    assert np.allclose(past.sample(13.0)[0], [1.5, 0.0])


def test_a_spliced_replacement_does_not_step_the_reference():
    """A trajectory starting where the reference is when it lands, first point at time_from_start > 0,
    moves the reference by no more than its velocity allows per tick; one starting elsewhere steps it."""
    first = ActiveTrajectory(received([0.0, 2.0], [[0.0, 0.0], [1.0, -1.0]]), 0.0, REST)
    arrival = 0.8
    state = first.sample(arrival)
    tick, limit = 0.01, 1.0  # s; rad/s: no trajectory here moves faster
    spliced = ActiveTrajectory(received([0.3, 1.3], [[0.6, -0.2], [0.6, -0.2]]), arrival, state)
    ticks = np.arange(0.0, 3.0, tick)
    reference = np.vstack(
        [first.sample_many(ticks[ticks < arrival])[0], spliced.sample_many(ticks[ticks >= arrival])[0]]
    )
    assert np.abs(np.diff(reference, axis=0)).max() <= limit * tick + 1e-12
    jumped = ActiveTrajectory(received([0.0, 1.0], [[0.6, -0.2], [0.6, -0.2]]), arrival, state)
    reference = np.vstack(
        [first.sample_many(ticks[ticks < arrival])[0], jumped.sample_many(ticks[ticks >= arrival])[0]]
    )
    assert np.abs(np.diff(reference, axis=0)).max() > 0.1  # the test can fail: a jump shows


def test_hold_is_a_single_point_held():
    traj = ActiveTrajectory(hold(np.array([0.3, 0.4])), 1.0, REST)
    for t in (1.0, 5.0):
        pos, vel, acc = traj.sample(t)
        assert np.allclose(pos, [0.3, 0.4]) and np.allclose(vel, 0.0) and np.allclose(acc, 0.0)
    soft = ActiveTrajectory(hold(np.array([0.3, 0.4]), 0.5), 1.0, REST)
    assert np.allclose(soft.sample(1.25)[0], [0.15, 0.2])


@pytest.mark.parametrize(
    ("trajectory", "now", "reason"),
    [
        (received(np.zeros(0), np.zeros((0, 2))), None, "empty trajectory"),
        (received([0.0, 1.0, 1.0], np.zeros((3, 2))), None, "strictly increase between points 1 and 2"),
        (received([0.0, 1.0], np.zeros((2, 3))), None, "positions have shape (2, 3)"),
        (received([0.0, 1.0], [[0, 0], [np.nan, 0]]), None, "non-finite"),
        (received([-0.5, 1.0], np.zeros((2, 2))), None, "negative time_from_start"),
        (received([0.0, 1.0], np.zeros((2, 2)), [[0, 0], [0.1, 0]]), None, "last point's velocity is not zero"),
        (received([0.0, 1.0], np.zeros((2, 2)), None, np.zeros((2, 2))), None, "accelerations without velocities"),
        (received([0.0, 1.0], np.zeros((2, 2)), np.zeros((3, 2))), None, "velocities have shape"),
        (received([0.0, 1.0], np.zeros((2, 2)), stamp=5.0), 6.5, "ends in the past"),
    ],
)
def test_check_received_says_why_a_controller_would_reject(trajectory, now, reason):
    assert reason in check_received(trajectory, 2, now=now)
    if now is None:  # the controller's clock is needed to tell a trajectory has ended
        with pytest.raises(ValueError):
            ActiveTrajectory(trajectory, 0.0, REST)


def test_check_received_accepts_what_a_controller_accepts():
    assert check_received(received([0.0, 1.0], np.zeros((2, 2)), stamp=5.0), 2, now=5.5) == ""
    assert check_received(received([0.0, 1.0], np.zeros((2, 2)), stamp=0.0), 2, now=100.0) == ""  # 0: on receipt
    moving = received([0.0, 1.0], np.zeros((2, 2)), [[0, 0], [0.1, 0]])
    assert check_received(moving, 2, allow_nonzero_velocity_at_end=True) == ""


def message(names, points, stamp=(0, 0)):
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

    msg = JointTrajectory()
    msg.header.stamp.sec, msg.header.stamp.nanosec = stamp
    msg.joint_names = list(names)
    for t, fields in points:
        p = JointTrajectoryPoint()
        p.time_from_start.sec, p.time_from_start.nanosec = int(t), int(round((t % 1) * 1e9))
        for key, values in fields.items():
            setattr(p, key, [float(v) for v in values])
        msg.points.append(p)
    return msg


def test_from_joint_trajectory_orders_joints_by_name():
    msg = message(
        ["b", "a"],
        [(0.5, {"positions": [2, 1], "velocities": [0.2, 0.1]}), (1.5, {"positions": [4, 3], "velocities": [0, 0]})],
        stamp=(7, 500_000_000),
    )
    r = from_joint_trajectory(msg, ["a", "b"])
    assert r.stamp == pytest.approx(7.5) and np.allclose(r.times, [0.5, 1.5])
    assert np.allclose(r.positions, [[1, 2], [3, 4]]) and np.allclose(r.velocities, [[0.1, 0.2], [0, 0]])
    assert r.accelerations is None
    assert check_received(r, 2) == ""
    empty = from_joint_trajectory(message(["a", "b"], []), ["a", "b"])
    assert "empty" in check_received(empty, 2)


@pytest.mark.parametrize(
    ("names", "points", "reason"),
    [
        (["a"], [(0.5, {"positions": [1]})], "missing ['b']"),
        (["a", "c"], [(0.5, {"positions": [1, 2]})], "unknown ['c']"),
        ([], [], "empty joint names"),
        (["a", "b"], [(0.5, {"positions": [1]})], "1 positions for 2 joints"),
        (["a", "b"], [(0.5, {"velocities": [1, 2]})], "point 0 has no positions"),
        (
            ["a", "b"],
            [(0.5, {"positions": [1, 2], "velocities": [0, 0]}), (1.0, {"positions": [1, 2]})],
            "point 1 has no velocities",
        ),
        (["a", "b"], [(0.5, {"positions": [1, 2], "effort": [1, 1]})], "efforts"),
    ],
)
def test_from_joint_trajectory_refuses_what_it_cannot_carry(names, points, reason):
    with pytest.raises(ValueError) as info:
        from_joint_trajectory(message(names, points), ["a", "b"])
    assert reason in str(info.value)


def test_a_controller_replaces_its_trajectory_from_the_reference_it_has():
    controller = TrajectoryController(["a", "b"])
    assert controller.reference(0.0) is None
    # The first trajectory starts from the position given, at rest.
    assert controller.receive(received([1.0], [[1.0, 0.0]]), 0.0, np.array([0.0, 0.0])) == ""
    assert np.allclose(controller.reference(0.5)[0], [0.5, 0.0])
    # A rejected one changes nothing; the reason says why.
    assert "empty" in controller.receive(received(np.zeros(0), np.zeros((0, 2))), 0.5, np.zeros(2))
    assert "ends in the past" in controller.receive(received([0.1], [[5.0, 5.0]], stamp=0.2), 0.5, np.zeros(2))
    assert np.allclose(controller.reference(0.5)[0], [0.5, 0.0])
    # A replacement starts from the reference (pos, vel) at its arrival, not from the position given.
    assert controller.receive(received([1.0], [[0.5, 1.0]], [[0.0, 0.0]]), 0.5, np.array([9.0, 9.0])) == ""
    pos, vel, _ = controller.reference(0.5)
    assert np.allclose(pos, [0.5, 0.0]) and np.allclose(vel, [1.0, 0.0])
    assert np.allclose(controller.reference(1.5)[0], [0.5, 1.0])
    controller.release()
    assert controller.reference(2.0) is None


def test_sample_many_is_sample_at_each_time():
    """The vectorised sample_many against sample() time by time: before the arrival, on the way to the
    first point, between points (linear, cubic, quintic), played out; states with and without velocities."""
    rng = np.random.default_rng(0)
    for trial in range(300):
        points, dims = int(rng.integers(1, 8)), int(rng.integers(1, 4))
        times = np.cumsum(rng.uniform(0.05, 1.0, points))
        velocities = None if trial % 3 == 0 else rng.normal(size=(points, dims))
        if velocities is not None:
            velocities[-1] = 0.0
        accelerations = rng.normal(size=(points, dims)) if trial % 3 == 2 else None
        stamp = 0.0 if trial % 4 == 0 else 10.0 + rng.uniform(-2.0, 2.0)
        before = (rng.normal(size=dims), None if trial % 5 == 0 else rng.normal(size=dims), rng.normal(size=dims))
        traj = ActiveTrajectory(
            received(times, rng.normal(size=(points, dims)), velocities, accelerations, stamp), 10.0, before
        )
        at = np.concatenate([rng.uniform(8.0, traj.end + 2.0, 50), [traj.arrival, traj.start + times[0], traj.end]])
        many = traj.sample_many(at)
        for i in range(3):
            one = np.array([traj.sample(float(t))[i] for t in at])
            assert many[i].shape == one.shape and np.allclose(many[i], one, rtol=1e-9, atol=1e-9), (trial, i)
    assert traj.sample_many([])[0].shape == (0, traj.dimensions)
    assert all(np.array_equal(a, b) for a, b in zip(traj(11.0), traj.sample(11.0)))  # a reference for splice
