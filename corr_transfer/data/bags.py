"""What the bag modules share: custom_data keys, folder suffixes, errors, the type store, QoS records.

A bag is a folder holding metadata.yaml and one .mcap file, as `ros2 bag record -s mcap`
writes it (same profile, schemas, channel metadata and metadata.yaml fields). Its metadata
`custom_data` may carry a task label under TASK_KEY, which pairs robots recorded in
different bags. bag_writer writes bags, bag_reader reads them, and bag_recovery turns the
`.partial` folder of a writer that died into a complete bag; none needs a ROS installation.
"""

from __future__ import annotations

import os
from pathlib import Path
from types import SimpleNamespace
from typing import BinaryIO

import numpy as np
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.typesys import Stores, get_typestore

try:
    import fcntl
except ImportError:  # not POSIX: no cross-process lock, so recovery cannot tell a live writer (see try_lock)
    fcntl = None  # type: ignore[assignment]

TASK_KEY = "corr_transfer.task"
PARTIAL_SUFFIX = ".partial"  # a bag being written, or left behind by a writer that died
RECOVERING_SUFFIX = ".recovering"  # a recovered copy being written (the .partial is kept until it is complete)
RECORDING_RECORD = "corr_transfer.recording"  # MCAP metadata record written at open: what recovery needs
TYPESTORE = get_typestore(Stores.ROS2_JAZZY)


class BagError(ValueError):
    """A bag cannot be read or written; the message names the bag and the cause."""


class BagInUseError(BagError):
    """The .partial bag is open in a live writer (or another recovery): leave it alone."""


def _t(name: str):
    return TYPESTORE.types[name]


# Message classes for the robot kinds' message builders (robots/kinds.py), in rosbags' flavour.
BAG_TYPES = SimpleNamespace(
    Header=_t("std_msgs/msg/Header"),
    Time=_t("builtin_interfaces/msg/Time"),
    Duration=_t("builtin_interfaces/msg/Duration"),
    JointTrajectory=_t("trajectory_msgs/msg/JointTrajectory"),
    JointTrajectoryPoint=_t("trajectory_msgs/msg/JointTrajectoryPoint"),
    Path=_t("nav_msgs/msg/Path"),
    PoseStamped=_t("geometry_msgs/msg/PoseStamped"),
    Pose=_t("geometry_msgs/msg/Pose"),
    Point=_t("geometry_msgs/msg/Point"),
    Quaternion=_t("geometry_msgs/msg/Quaternion"),
    JointState=_t("sensor_msgs/msg/JointState"),
    Odometry=_t("nav_msgs/msg/Odometry"),
    PoseWithCovariance=_t("geometry_msgs/msg/PoseWithCovariance"),
    TwistWithCovariance=_t("geometry_msgs/msg/TwistWithCovariance"),
    Twist=_t("geometry_msgs/msg/Twist"),
    Vector3=_t("geometry_msgs/msg/Vector3"),
    float_array=lambda values: np.asarray(values, dtype=np.float64),
)

_INFINITE = QosTime(sec=2147483647, nsec=4294967295)


def qos_profile(reliable: bool, transient_local: bool = False, depth: int = 10) -> Qos:
    """A rosbag2 QoS record (what `ros2 bag play` uses to offer the topic again)."""
    return Qos(
        history=QosHistory.KEEP_LAST,
        depth=depth,
        reliability=QosReliability.RELIABLE if reliable else QosReliability.BEST_EFFORT,
        durability=QosDurability.TRANSIENT_LOCAL if transient_local else QosDurability.VOLATILE,
        deadline=_INFINITE,
        lifespan=_INFINITE,
        liveliness=QosLiveliness.AUTOMATIC,
        liveliness_lease_duration=_INFINITE,
        avoid_ros_namespace_conventions=False,
    )


SENSOR_QOS = qos_profile(reliable=False, depth=5)
LATCHED_QOS = qos_profile(reliable=True, transient_local=True, depth=1)


# ------------------------------------------------------------------------ file helpers


def try_lock(file: BinaryIO) -> bool:
    """Take an exclusive advisory lock on an open file; False if someone holds it.

    flock locks belong to the open file and vanish when the process dies (SIGKILL too),
    so a held lock means a live writer; a .partial nobody holds was abandoned.
    """
    if fcntl is None:
        return True
    try:
        fcntl.flock(file.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return False
    return True


def fsync_dir(path: Path) -> None:
    """Make a rename or a new entry in `path` durable (POSIX; a no-op where directories cannot be opened)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
