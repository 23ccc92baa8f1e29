"""Robot states from ROS messages (each robot's kind reads its own: JointState by joint name, Odometry as
(x, y, yaw)), and a trajectory's angles kept on one turn.

These work on any object with the ROS field names: rclpy messages and the message
objects rosbags deserialises alike. The message helpers live with the kinds (robots/messages.py);
they are offered here too, where the rest of the core has always found them.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from corr_transfer.robots import Robot
from corr_transfer.robots.messages import (
    QUATERNION_TOLERANCE,
    StateError,
    check_quaternion,
    joint_positions,
    quaternion_from_yaw,
    split_all_seconds,
    split_seconds,
    stamp_seconds,
    yaw_from_quaternion,
)

__all__ = [
    "QUATERNION_TOLERANCE",
    "StateError",
    "align_turns",
    "check_quaternion",
    "joint_positions",
    "quaternion_from_yaw",
    "split_all_seconds",
    "split_seconds",
    "stamp_seconds",
    "state_from_message",
    "unwrap_angles",
    "yaw_from_quaternion",
]


def state_from_message(robot: Robot, msg: Any) -> tuple[float, np.ndarray]:
    """(header stamp in seconds, state vector) of one state message of the robot's kind (its state_type).

    Raises StateError (its `kind` says which fault) for a message that gives no state: the wrong
    type, a JointState lacking a joint, non-finite values, an Odometry orientation that is not a
    rotation (check_quaternion). This is the one check for every reader: the dataset reader,
    recorder_node and transfer_node all skip what it refuses.
    Angles (a base's yaw) are wrapped here; a sequence of states is unwrapped by the caller.
    """
    state = robot.kind_spec.read_state(robot, msg)
    if not np.all(np.isfinite(state)):
        raise StateError(f"non-finite state {state.tolist()} for robot '{robot.name}'", "non-finite state")
    return stamp_seconds(msg.header.stamp), state


def align_turns(robot: Robot, states: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """The robot's states (n, D) with each angle dimension (its kind's angle_dimensions: a base's yaw)
    moved by the whole turns (2 pi k, one k for the whole sequence) that bring it nearest that angle of
    `reference` ((D,) or (n, D) states) on average; a robot without angles' states as they are.

    An unwrapped yaw takes its branch from its first sample, and a heading of pi reads as +pi or
    -pi by the last bit of a quaternion: the same motion can come a full turn apart (experiment C's
    base starts facing pi: the demo's bags read +pi, bridge_node's odometry -pi)."""
    angles = list(robot.kind_spec.angle_dimensions(robot))
    if not angles or len(states) == 0:
        return states
    out = np.array(states, dtype=np.float64, copy=True)
    reference = np.asarray(reference, dtype=np.float64)
    for a in angles:
        out[:, a] += 2.0 * math.pi * np.round(np.mean(reference[..., a] - out[:, a]) / (2.0 * math.pi))
    return out


def unwrap_angles(robot: Robot, states: np.ndarray) -> np.ndarray:
    """Make the robot's angle dimensions (a base's yaw) continuous over a trajectory (no jumps at +-pi)."""
    angles = list(robot.kind_spec.angle_dimensions(robot))
    if not angles or len(states) == 0:
        return states
    out = np.array(states, dtype=np.float64, copy=True)
    for a in angles:
        out[:, a] = np.unwrap(out[:, a])
    return out
