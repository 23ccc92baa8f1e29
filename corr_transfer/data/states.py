"""Robot states from ROS messages: JointState by joint name, Odometry as (x, y, yaw).

These work on any object with the ROS field names: rclpy messages and the message
objects rosbags deserialises alike.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from corr_transfer.robots import MOBILE, Robot

# What tf2's buffer core accepts as a rotation (QUATERNION_NORMALIZATION_TOLERANCE = 10e-3, on the
# squared norm): an orientation whose squared norm is further than this from 1 is refused, not
# normalised; within it the yaw is read scale-free (yaw_from_quaternion), so it is exact.
QUATERNION_TOLERANCE = 1e-2


class StateError(ValueError):
    """A message cannot give the robot's state; the message says why.

    `kind` names the fault in a few stable words (the same for every message with that fault), for
    counting skipped messages by kind and throttling their warnings one kind at a time.
    """

    def __init__(self, text: str, kind: str = "bad message") -> None:
        super().__init__(text)
        self.kind = kind


def stamp_seconds(stamp: Any) -> float:
    """builtin_interfaces/Time as float seconds."""
    return float(stamp.sec) + float(stamp.nanosec) * 1e-9


def split_seconds(seconds: float) -> tuple[int, int]:
    """(sec, nanosec) with 0 <= nanosec < 1e9, as builtin_interfaces wants."""
    total = int(round(seconds * 1e9))
    return total // 1_000_000_000, total % 1_000_000_000


def yaw_from_quaternion(x: float, y: float, z: float, w: float) -> float:
    """Heading (rotation about z) of a quaternion; the same for any positive scale of it."""
    return math.atan2(2.0 * (w * z + x * y), w * w + x * x - y * y - z * z)


def check_quaternion(x: float, y: float, z: float, w: float, robot: str = "") -> None:
    """Raise StateError unless (x, y, z, w) is a rotation: finite, its squared norm within
    QUATERNION_TOLERANCE of 1 (as tf2 checks a transform's rotation).

    Without the check, a quaternion with an infinite component reads as yaw 2.356 (3 pi / 4), a zero
    quaternion as yaw 0, and one scaled by 2 turns 90 deg into 126.9 deg: numbers, but no heading.
    The kinds: "non-finite quaternion", "zero quaternion", "non-unit quaternion".
    """
    who = f" for robot '{robot}'" if robot else ""
    values = (float(x), float(y), float(z), float(w))
    shown = "(" + ", ".join(f"{v:g}" for v in values) + ")"
    if not all(math.isfinite(v) for v in values):
        raise StateError(f"non-finite orientation quaternion (x, y, z, w) = {shown}{who}", "non-finite quaternion")
    norm2 = math.fsum(v * v for v in values)
    if norm2 == 0.0:
        raise StateError(f"zero orientation quaternion (x, y, z, w) = {shown}{who}: no rotation", "zero quaternion")
    if abs(norm2 - 1.0) > QUATERNION_TOLERANCE:
        raise StateError(
            f"orientation quaternion (x, y, z, w) = {shown}{who} has norm {math.sqrt(norm2):.4g}; "
            f"a rotation has norm 1 (squared norm within {QUATERNION_TOLERANCE:g} of 1, as tf2 "
            f"accepts)",
            "non-unit quaternion",
        )


def quaternion_from_yaw(yaw: float) -> tuple[float, float, float, float]:
    return 0.0, 0.0, math.sin(yaw / 2.0), math.cos(yaw / 2.0)


def joint_positions(names: Sequence[str], positions: Sequence[float], joints: Sequence[str]) -> np.ndarray:
    """Positions of `joints`, looked up by name (the message's order does not matter)."""
    if len(names) != len(positions):
        raise StateError(
            f"JointState has {len(names)} names but {len(positions)} positions", "names and positions differ in length"
        )
    index = {name: i for i, name in enumerate(names)}
    missing = [j for j in joints if j not in index]
    if missing:
        raise StateError(f"JointState lacks joint(s) {missing} (has {list(names)})", "missing joints")
    return np.array([positions[index[j]] for j in joints], dtype=np.float64)


def state_from_message(robot: Robot, msg: Any) -> tuple[float, np.ndarray]:
    """(header stamp in seconds, state vector) of one JointState or Odometry message.

    Raises StateError (its `kind` says which fault) for a message that gives no state: the wrong
    type, a JointState lacking a joint, non-finite values, an Odometry orientation that is not a
    rotation (check_quaternion). This is the one check for every reader: the dataset reader,
    recorder_node and transfer_node all skip what it refuses.
    Yaw is wrapped here; a sequence of states is unwrapped by the caller.
    """
    if robot.kind == MOBILE:
        if not hasattr(msg, "pose") or not hasattr(msg.pose, "pose"):
            raise StateError(f"expected nav_msgs/Odometry for robot '{robot.name}'", "wrong message type")
        p = msg.pose.pose.position
        q = msg.pose.pose.orientation
        check_quaternion(q.x, q.y, q.z, q.w, robot.name)
        state = np.array([p.x, p.y, yaw_from_quaternion(q.x, q.y, q.z, q.w)], dtype=np.float64)
    else:
        if not hasattr(msg, "name") or not hasattr(msg, "position"):
            raise StateError(f"expected sensor_msgs/JointState for robot '{robot.name}'", "wrong message type")
        state = joint_positions(list(msg.name), list(msg.position), robot.joints)
    if not np.all(np.isfinite(state)):
        raise StateError(f"non-finite state {state.tolist()} for robot '{robot.name}'", "non-finite state")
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
