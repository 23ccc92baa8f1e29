"""Messages as the robot kinds read and write them: a state message's fields (JointState by joint name,
Odometry's orientation as a heading) and builtin_interfaces times.

These work on any object with the ROS field names: rclpy messages and the message objects rosbags
deserialises alike. The robot kinds use them, and data/states.py offers them to the rest of the core.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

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


def split_all_seconds(seconds: np.ndarray) -> list[tuple[int, int]]:
    """split_seconds of every element at once: the same integers (round half to even of seconds * 1e9,
    exact for any float64 stamp a builtin_interfaces Time can hold), as Python ints; beyond int64
    nanoseconds, or not finite, element by element as split_seconds does it."""
    seconds = np.asarray(seconds, dtype=np.float64)
    if not (np.all(np.isfinite(seconds)) and np.all(np.abs(seconds) < 9e9)):
        return [split_seconds(float(x)) for x in seconds]
    total = np.rint(seconds * 1e9).astype(np.int64)
    return list(zip((total // 1_000_000_000).tolist(), (total % 1_000_000_000).tolist()))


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
