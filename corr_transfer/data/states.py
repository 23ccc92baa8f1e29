"""Robot states from ROS messages: JointState by joint name, Odometry as (x, y, yaw).

These work on any object with the ROS field names: rclpy messages and the message
objects rosbags deserialises alike.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from corr_transfer.robots import MOBILE, Robot


class StateError(ValueError):
    """A message cannot give the robot's state; the message says why."""


def stamp_seconds(stamp) -> float:
    """builtin_interfaces/Time as float seconds."""
    return float(stamp.sec) + float(stamp.nanosec) * 1e-9


def split_seconds(seconds: float) -> tuple[int, int]:
    """(sec, nanosec) with 0 <= nanosec < 1e9, as builtin_interfaces wants."""
    total = int(round(seconds * 1e9))
    return total // 1_000_000_000, total % 1_000_000_000


def yaw_from_quaternion(x: float, y: float, z: float, w: float) -> float:
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def quaternion_from_yaw(yaw: float) -> tuple[float, float, float, float]:
    return 0.0, 0.0, math.sin(yaw / 2.0), math.cos(yaw / 2.0)


def joint_positions(names: Sequence[str], positions: Sequence[float], joints: Sequence[str]) -> np.ndarray:
    """Positions of `joints`, looked up by name (the message's order does not matter)."""
    if len(names) != len(positions):
        raise StateError(f"JointState has {len(names)} names but {len(positions)} positions")
    index = {name: i for i, name in enumerate(names)}
    missing = [j for j in joints if j not in index]
    if missing:
        raise StateError(f"JointState lacks joint(s) {missing} (has {list(names)})")
    return np.array([positions[index[j]] for j in joints], dtype=np.float64)


def state_from_message(robot: Robot, msg) -> tuple[float, np.ndarray]:
    """(header stamp in seconds, state vector) of one JointState or Odometry message.

    Yaw is wrapped here; a sequence of states is unwrapped by the caller.
    """
    if robot.kind == MOBILE:
        if not hasattr(msg, "pose") or not hasattr(msg.pose, "pose"):
            raise StateError(f"expected nav_msgs/Odometry for robot '{robot.name}'")
        p = msg.pose.pose.position
        q = msg.pose.pose.orientation
        state = np.array([p.x, p.y, yaw_from_quaternion(q.x, q.y, q.z, q.w)], dtype=np.float64)
    else:
        if not hasattr(msg, "name") or not hasattr(msg, "position"):
            raise StateError(f"expected sensor_msgs/JointState for robot '{robot.name}'")
        state = joint_positions(list(msg.name), list(msg.position), robot.joints)
    if not np.all(np.isfinite(state)):
        raise StateError(f"non-finite state {state.tolist()} for robot '{robot.name}'")
    return stamp_seconds(msg.header.stamp), state


YAW = 2  # index of yaw in a mobile robot's state (x, y, yaw)


def align_yaw(robot: Robot, states: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """A mobile robot's states (n, D) with the yaw moved by the whole turns (2 pi k, one k for the
    whole sequence) that bring it nearest the yaw of `reference` ((D,) or (n, D) states) on average;
    other robots' states as they are.

    An unwrapped yaw takes its branch from its first sample, and a heading of pi reads as +pi or
    -pi by the last bit of a quaternion: the same motion can come a full turn apart (experiment C's
    base starts facing pi: the demo's bags read +pi, bridge_node's odometry -pi)."""
    if robot.kind != MOBILE or len(states) == 0:
        return states
    out = np.array(states, dtype=np.float64, copy=True)
    reference_yaw = np.asarray(reference, dtype=np.float64)[..., YAW]
    out[:, YAW] += 2.0 * math.pi * np.round(np.mean(reference_yaw - out[:, YAW]) / (2.0 * math.pi))
    return out


def unwrap_yaw(robot: Robot, states: np.ndarray) -> np.ndarray:
    """Make a mobile robot's yaw continuous over a trajectory (no jumps at +-pi)."""
    if robot.kind != MOBILE or len(states) == 0:
        return states
    out = np.array(states, dtype=np.float64, copy=True)
    out[:, YAW] = np.unwrap(out[:, YAW])
    return out
