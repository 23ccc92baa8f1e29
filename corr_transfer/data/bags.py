"""rosbag2 MCAP bags, read and written with rosbags (no ROS installation needed).

A bag is a folder holding metadata.yaml and .mcap files, as `ros2 bag record -s mcap`
writes it. Its metadata `custom_data` may carry a task label under TASK_KEY, which
pairs robots recorded in different bags.
"""

from __future__ import annotations

import shutil
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import yaml
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.rosbag2 import Reader, StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

TASK_KEY = "corr_transfer.task"
TYPESTORE = get_typestore(Stores.ROS2_JAZZY)


class BagError(ValueError):
    """A bag cannot be read or written; the message names the bag and the cause."""


def _t(name: str):
    return TYPESTORE.types[name]


# Message classes for trajectory.build_command, in rosbags' flavour.
BAG_TYPES = SimpleNamespace(
    Header=_t("std_msgs/msg/Header"), Time=_t("builtin_interfaces/msg/Time"),
    Duration=_t("builtin_interfaces/msg/Duration"),
    JointTrajectory=_t("trajectory_msgs/msg/JointTrajectory"),
    JointTrajectoryPoint=_t("trajectory_msgs/msg/JointTrajectoryPoint"),
    Path=_t("nav_msgs/msg/Path"), PoseStamped=_t("geometry_msgs/msg/PoseStamped"),
    Pose=_t("geometry_msgs/msg/Pose"), Point=_t("geometry_msgs/msg/Point"),
    Quaternion=_t("geometry_msgs/msg/Quaternion"),
    float_array=lambda values: np.asarray(values, dtype=np.float64),
)

_ZERO = QosTime(sec=0, nsec=0)
_INFINITE = QosTime(sec=2147483647, nsec=4294967295)


def qos_profile(reliable: bool, transient_local: bool = False, depth: int = 10) -> Qos:
    """A rosbag2 QoS record (what `ros2 bag play` uses to offer the topic again)."""
    return Qos(history=QosHistory.KEEP_LAST, depth=depth,
               reliability=QosReliability.RELIABLE if reliable else QosReliability.BEST_EFFORT,
               durability=QosDurability.TRANSIENT_LOCAL if transient_local else QosDurability.VOLATILE,
               deadline=_INFINITE, lifespan=_INFINITE, liveliness=QosLiveliness.AUTOMATIC,
               liveliness_lease_duration=_INFINITE, avoid_ros_namespace_conventions=False)


SENSOR_QOS = qos_profile(reliable=False, depth=5)
LATCHED_QOS = qos_profile(reliable=True, transient_local=True, depth=1)


class BagWriter:
    """Writes one MCAP bag; messages are rosbags objects or already serialised CDR.

    The bag goes to `<path>.partial` and is renamed to `path` on close, so a folder
    that has the final name is always complete.
    """

    def __init__(self, path: str | Path, task: str | None = None, overwrite: bool = False):
        self.path = Path(path)
        if self.path.exists():
            if not overwrite:
                raise BagError(f"{self.path}: already exists (refusing to overwrite)")
        self._partial = self.path.with_name(self.path.name + ".partial")
        if self._partial.exists():
            shutil.rmtree(self._partial)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._writer = Writer(self._partial, version=9, storage_plugin=StoragePlugin.MCAP)
        if task is not None:
            self._writer.set_custom_data(TASK_KEY, str(task))
        self._writer.open()
        self._connections: dict[str, object] = {}

    def add_topic(self, topic: str, msgtype: str, qos: Qos = SENSOR_QOS) -> None:
        if topic not in self._connections:
            self._connections[topic] = self._writer.add_connection(
                topic, msgtype, typestore=TYPESTORE, offered_qos_profiles=[qos])

    def write(self, topic: str, msg, stamp_ns: int) -> None:
        conn = self._connections[topic]
        self._writer.write(conn, int(stamp_ns), TYPESTORE.serialize_cdr(msg, conn.msgtype))

    def write_raw(self, topic: str, data: bytes, stamp_ns: int) -> None:
        self._writer.write(self._connections[topic], int(stamp_ns), data)

    def close(self) -> Path:
        self._writer.close()
        if self.path.exists():
            shutil.rmtree(self.path)
        self._partial.rename(self.path)
        # rosbag2 names the storage file after the bag folder; keep that true after renaming.
        for old in self.path.glob(self._partial.name + "*.mcap"):
            old.rename(self.path / old.name.replace(self._partial.name, self.path.name, 1))
        meta = self.path / "metadata.yaml"
        meta.write_text(meta.read_text().replace(self._partial.name, self.path.name))
        return self.path

    def abort(self) -> None:
        self._writer.close()
        shutil.rmtree(self._partial, ignore_errors=True)

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


@dataclass
class BagMessage:
    topic: str
    msgtype: str
    stamp_ns: int  # when the bag received it
    msg: object


def is_bag(path: Path) -> bool:
    return (path / "metadata.yaml").is_file()


def find_bags(folder: str | Path) -> list[Path]:
    """Bags in a dataset folder (the folder itself, or its sub-folders), sorted by name."""
    folder = Path(folder)
    if not folder.is_dir():
        raise BagError(f"dataset folder not found: {folder}")
    if is_bag(folder):
        return [folder]
    bags = sorted(p for p in folder.iterdir() if p.is_dir() and is_bag(p))
    if not bags:
        strays = sorted(p.name for p in folder.iterdir() if p.is_dir() and any(p.glob("*.mcap")))
        hint = f" ({', '.join(strays)} hold .mcap files but no metadata.yaml)" if strays else ""
        raise BagError(f"{folder}: holds no rosbag2 bags (folders with metadata.yaml){hint}")
    return bags


def bag_task(path: Path) -> str | None:
    """The bag's `corr_transfer.task` label (metadata custom_data), or None."""
    try:
        meta = yaml.safe_load((path / "metadata.yaml").read_text())
        custom = meta["rosbag2_bagfile_information"].get("custom_data") or {}
    except (OSError, yaml.YAMLError, KeyError, TypeError, AttributeError) as exc:
        raise BagError(f"{path}: unreadable metadata.yaml: {exc}") from None
    value = custom.get(TASK_KEY)
    return None if value is None else str(value)


def bag_topics(path: Path) -> dict[str, str]:
    """Topic -> message type of a bag."""
    try:
        with Reader(path) as reader:
            return {c.topic: c.msgtype for c in reader.connections}
    except Exception as exc:
        raise BagError(f"{path}: cannot open bag: {exc}") from None


def read_messages(path: Path, topics: Iterable[str]) -> Iterator[BagMessage]:
    """Deserialised messages on the given topics, in bag order."""
    topics = set(topics)
    try:
        with Reader(path) as reader:
            conns = [c for c in reader.connections if c.topic in topics]
            if not conns:
                return
            for conn, stamp, raw in reader.messages(connections=conns):
                yield BagMessage(conn.topic, conn.msgtype, stamp,
                                 TYPESTORE.deserialize_cdr(raw, conn.msgtype))
    except BagError:
        raise
    except Exception as exc:
        raise BagError(f"{path}: cannot read bag: {exc}") from None
