"""States from messages: an Odometry whose orientation is no rotation is refused with its own reason.

The flood of issue 28: quaternions that are zero, infinite or scaled by 2 were taken in as
observations (an infinite component read as yaw 2.356, a zero quaternion as yaw 0, one scaled
by 2 turned 90 deg into 126.9 deg); 166 of 1000 bad messages got in that way.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from corr_transfer.data import synthetic
from corr_transfer.data.bag_writer import BagWriter
from corr_transfer.data.dataset import read_robot, state_message
from corr_transfer.data.states import (
    QUATERNION_TOLERANCE,
    StateError,
    check_quaternion,
    quaternion_from_yaw,
    state_from_message,
    yaw_from_quaternion,
)

ROBOTS = synthetic.robot_set()
BASE, ARM = ROBOTS["base"], ROBOTS["arm2"]
INF, NAN = float("inf"), float("nan")
QZ, QW = math.sin(math.pi / 4), math.cos(math.pi / 4)  # 90 deg about z

# (x, y, z, w) -> the kind it is refused as
BAD_QUATERNIONS = {
    "zero": ((0.0, 0.0, 0.0, 0.0), "zero quaternion"),
    "infinite w": ((0.0, 0.0, 0.0, INF), "non-finite quaternion"),
    "infinite z and w": ((0.0, 0.0, INF, INF), "non-finite quaternion"),
    "NaN": ((0.0, 0.0, NAN, 1.0), "non-finite quaternion"),
    "scaled by 2": ((0.0, 0.0, 2 * QZ, 2 * QW), "non-unit quaternion"),
    "scaled by 0.5": ((0.0, 0.0, 0.5 * QZ, 0.5 * QW), "non-unit quaternion"),
    "tiny": ((0.0, 0.0, 1e-9, 1e-9), "non-unit quaternion"),
}


def odometry(yaw_or_quaternion, stamp: float = 1.0, x: float = 0.5, y: float = -0.25):
    msg = state_message(BASE, stamp, np.array([x, y, 0.0]))
    q = msg.pose.pose.orientation
    if isinstance(yaw_or_quaternion, tuple):
        q.x, q.y, q.z, q.w = yaw_or_quaternion
    else:
        q.x, q.y, q.z, q.w = quaternion_from_yaw(yaw_or_quaternion)
    return msg


def old_yaw(x, y, z, w):
    """The formula that read these before (unit quaternions assumed, nothing checked)."""
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def test_the_issues_figures_are_what_the_old_reading_gave():
    assert old_yaw(0.0, 0.0, INF, INF) == pytest.approx(2.356, abs=1e-3)
    assert old_yaw(0.0, 0.0, 0.0, 0.0) == 0.0
    assert math.degrees(old_yaw(0.0, 0.0, 2 * QZ, 2 * QW)) == pytest.approx(126.9, abs=0.05)


@pytest.mark.parametrize("case", list(BAD_QUATERNIONS))
def test_a_quaternion_that_is_no_rotation_is_refused_with_its_kind(case):
    quaternion, kind = BAD_QUATERNIONS[case]
    with pytest.raises(StateError) as info:
        state_from_message(BASE, odometry(quaternion))
    assert info.value.kind == kind
    assert "for robot 'base'" in str(info.value)
    assert "quaternion" in str(info.value)


def test_reasons_name_the_fault():
    with pytest.raises(StateError, match=r"zero orientation quaternion \(x, y, z, w\) = \(0, 0, 0, 0\)"):
        check_quaternion(0, 0, 0, 0)
    with pytest.raises(StateError, match=r"non-finite orientation quaternion .*\(0, 0, inf, inf\)"):
        check_quaternion(0, 0, INF, INF)
    with pytest.raises(StateError, match=r"has norm 2; a rotation has norm 1"):
        check_quaternion(0, 0, 2 * QZ, 2 * QW)


def test_unit_and_nearly_unit_quaternions_read_their_exact_yaw():
    for yaw in np.linspace(-math.pi, math.pi, 37):
        _, state = state_from_message(BASE, odometry(float(yaw)))
        assert state[2] == pytest.approx(math.atan2(math.sin(yaw), math.cos(yaw)), abs=1e-12)
        assert state[:2].tolist() == [0.5, -0.25]
    # Within tf2's tolerance (squared norm within 0.01 of 1): accepted, and the yaw does not depend on the scale.
    scale = math.sqrt(1.0 + 0.99 * QUATERNION_TOLERANCE)
    _, state = state_from_message(BASE, odometry((0.0, 0.0, scale * QZ, scale * QW)))
    assert math.degrees(state[2]) == pytest.approx(90.0, abs=1e-9)
    assert yaw_from_quaternion(0.0, 0.0, 2 * QZ, 2 * QW) == pytest.approx(math.pi / 2, abs=1e-12)
    scale = math.sqrt(1.0 + 1.01 * QUATERNION_TOLERANCE)
    with pytest.raises(StateError, match="norm"):
        state_from_message(BASE, odometry((0.0, 0.0, scale * QZ, scale * QW)))


def test_a_flood_of_bad_odometry_gets_nothing_in_and_counts_each_kind(tmp_path):
    """1000 bad messages among 200 good ones, in a bag: the dataset reader keeps exactly the good ones."""
    rng = np.random.default_rng(28)
    kinds = list(BAD_QUATERNIONS.values())
    good_yaws = np.linspace(0.0, 1.5, 200)
    bad_at = set(rng.choice(1200, size=1000, replace=False).tolist())
    expected: dict[str, int] = {}
    kept_yaws = []
    with BagWriter(tmp_path / "flood", task="flood") as w:
        w.add_topic(BASE.state_topic, BASE.state_type)
        good = 0
        for i in range(1200):
            stamp = 10.0 + 0.01 * i
            if i in bad_at:
                quaternion, kind = kinds[i % len(kinds)]
                msg = odometry(quaternion, stamp)
                expected[kind] = expected.get(kind, 0) + 1
            else:
                yaw = float(good_yaws[good])
                msg = odometry(yaw, stamp)
                kept_yaws.append(yaw)
                good += 1
            w.write(BASE.state_topic, msg, int(stamp * 1e9))
    recording = read_robot(tmp_path / "flood", BASE)
    assert len(recording.trajectory.stamps) == 200
    np.testing.assert_allclose(recording.trajectory.states[:, 2], kept_yaws, atol=1e-12)
    assert recording.skipped == expected
    assert sum(expected.values()) == 1000 and set(expected) == {k for _, k in kinds}


def test_joint_state_faults_have_kinds_too():
    msg = state_message(ARM, 1.0, np.array([0.1, 0.2]))
    msg.name = ["shoulder"]
    msg.position = np.array([0.1])
    with pytest.raises(StateError) as info:
        state_from_message(ARM, msg)
    assert info.value.kind == "missing joints"
    msg.name = ["shoulder", "elbow", "x"]
    with pytest.raises(StateError) as info:
        state_from_message(ARM, msg)
    assert info.value.kind == "names and positions differ in length"
    msg = state_message(ARM, 1.0, np.array([NAN, 0.2]))
    with pytest.raises(StateError) as info:
        state_from_message(ARM, msg)
    assert info.value.kind == "non-finite state"
    with pytest.raises(StateError) as info:
        state_from_message(BASE, msg)
    assert info.value.kind == "wrong message type"
    # A NaN position with a good orientation: the state check still refuses it.
    bad = odometry(0.3, x=NAN)
    with pytest.raises(StateError) as info:
        state_from_message(BASE, bad)
    assert info.value.kind == "non-finite state"
