"""Generated trajectories against the robot set's limits (corr_transfer.data.limits), without ROS."""

from __future__ import annotations

import numpy as np
import pytest

from corr_transfer.data.limits import check_trajectories, check_trajectory
from corr_transfer.data.trajectory import GeneratedTrajectory
from corr_transfer.robots import robot_set_from_dict

ROBOTS = robot_set_from_dict(
    {
        "robots": [
            {
                "name": "arm",
                "kind": "manipulator",
                "joints": ["a", "b"],
                "state_topic": "/arm/js",
                "command_topic": "/arm/jt",
                "joint_limits": {"a": [-1.0, 1.0]},
            },
            {
                "name": "rover",
                "kind": "mobile",
                "state_topic": "/rover/odom",
                "command_topic": "/rover/plan",
                "joint_limits": {"x": [0.0, 2.0]},
            },
        ]
    },
    "test",
)


def trajectory(name: str, mean) -> GeneratedTrajectory:
    mean = np.asarray(mean, dtype=float)
    phases = np.linspace(0, 1, len(mean))
    return GeneratedTrajectory(name, phases, 2.0 * phases, mean, np.full_like(mean, 0.1))


def test_within_limits_passes_untouched():
    t = trajectory("arm", [[0.0, 5.0], [0.5, -5.0]])  # b has no limits
    check = check_trajectory(ROBOTS["arm"], t)
    assert check.trajectory is t and check.note == "" and not check.clipped and not check.refused


def test_clip_names_the_joint_the_excess_and_the_points():
    t = trajectory("arm", [[0.0, 0.0], [1.5, 0.0], [-1.2, 0.0]])
    check = check_trajectory(ROBOTS["arm"], t, "clip")
    assert check.clipped
    assert check.note == "clipped to limits: a by up to 0.5 outside [-1, 1] at 2 of 3 points"
    assert np.allclose(check.trajectory.mean[:, 0], [0.0, 1.0, -1.0])
    assert np.array_equal(t.mean[:, 0], [0.0, 1.5, -1.2])  # the input is not changed


def test_refuse_and_non_finite():
    t = trajectory("arm", [[0.0, 0.0], [1.5, 0.0]])
    assert check_trajectory(ROBOTS["arm"], t, "refuse").refused
    nan = trajectory("arm", [[0.0, np.nan], [0.0, 0.0]])
    check = check_trajectory(ROBOTS["arm"], nan, "clip")
    assert check.refused and check.note == "refused: non-finite values in the mean"
    with pytest.raises(ValueError, match="limit policy"):
        check_trajectory(ROBOTS["arm"], t, "ignore")


def test_a_base_may_be_bounded_too():
    checks = check_trajectories(
        ROBOTS,
        {"rover": trajectory("rover", [[1.0, 0.0, 0.0], [2.5, 0.0, 3.0]]), "arm": trajectory("arm", [[0.0, 0.0]])},
    )
    assert checks["rover"].note.startswith("clipped to limits: x by up to 0.5")
    assert checks["arm"].note == ""
