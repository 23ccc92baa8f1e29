"""Writing rosbag2 MCAP bags with the `mcap` library, as `ros2 bag record -s mcap` writes them.

Crash-safe: a bag grows in `<name>.partial/` and is renamed to `<name>` only once
complete, and with a `flush_period` every message reaches the file within that time, so
a writer killed mid-bag leaves a `.partial` folder that bag_recovery.recover_bag turns
into a complete bag.

Also the standard deviation transfer_node publishes beside each command, `~/<robot>/std`
(std_msgs/Float64MultiArray): std_layout gives its arrays (the nodes fill rclpy's message
with them), std_message rosbags' message for a bag, on std_topic's name.
"""

from __future__ import annotations

import math
import os
import shutil
import time
import uuid
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import yaml
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from rosbags.interfaces import Qos
from rosbags.rosbag2.metadata import dump_qos_v9
from rosbags.typesys import TypesysError

from corr_transfer.data.bags import (
    PARTIAL_SUFFIX,
    RECORDING_RECORD,
    SENSOR_QOS,
    TASK_KEY,
    TYPESTORE,
    BagError,
    BagInUseError,
    fsync_dir,
    try_lock,
)

if TYPE_CHECKING:
    from types import TracebackType

    from corr_transfer.robots import Robot

DEFAULT_FLUSH_PERIOD = 0.5  # recorder default, seconds; see BagWriter
_LIBRARY = "corr_transfer (mcap python writer)"
STD_TYPE = "std_msgs/msg/Float64MultiArray"
STD_NODE = "transfer_node"  # the node whose ~/<robot>/std a bag's std topic is named after


def std_topic(robot: str, node: str = STD_NODE) -> str:
    """The resolved name of `node`'s ~/<robot>/std: /transfer_node/<robot>/std by default."""
    return f"/{node.strip('/')}/{robot}/std"


def std_layout(robot: Robot, std: np.ndarray) -> tuple[list[tuple[str, int, int]], np.ndarray]:
    """The arrays of a (points x dimensions) std's Float64MultiArray: its layout's dimensions as (label,
    size, stride), dim[0] "points" and dim[1] the robot's dimension names comma-separated, and the data,
    row i for point i (float64, flat)."""
    values = np.asarray(std, dtype=np.float64)
    if values.ndim != 2 or values.shape[1] != robot.state_size:
        raise ValueError(f"robot '{robot.name}': a std must be (points, {robot.state_size}), got {values.shape}")
    rows, cols = values.shape
    dims = [("points", rows, rows * cols), (",".join(robot.dimensions), cols, cols)]
    return dims, np.ascontiguousarray(values).ravel()


def std_message(robot: Robot, std: np.ndarray) -> Any:
    """rosbags' std_msgs/Float64MultiArray of a (points x dimensions) std, as transfer_node publishes it."""
    dims, data = std_layout(robot, std)
    dimension = TYPESTORE.types["std_msgs/msg/MultiArrayDimension"]
    layout = TYPESTORE.types["std_msgs/msg/MultiArrayLayout"](
        dim=[dimension(label=label, size=size, stride=stride) for label, size, stride in dims], data_offset=0
    )
    return TYPESTORE.types[STD_TYPE](layout=layout, data=data)


def _write_durable(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    tmp.replace(path)


def _qos_text(profiles: list[Qos]) -> str:
    """Offered QoS as rosbag2 stores it in MCAP channel metadata (a YAML string)."""
    return yaml.safe_dump(dump_qos_v9(profiles), default_flow_style=False, sort_keys=False).strip()


@dataclass
class _Topic:
    channel_id: int
    msgtype: str
    qos: list[Qos]
    digest: str
    serialization: str = "cdr"
    count: int = 0


class BagWriter:
    """Writes one rosbag2 MCAP bag; messages are rosbags objects or already serialised CDR.

    The bag goes to `<path>.partial` and is renamed to `path` on close, so a folder that
    has the final name is always complete. While it is open the writer holds a lock on
    the .mcap file, which tells `recover_bag` the partial is alive.

    `flush_period` (seconds) bounds what a crash can lose: a message waits at most that
    long in memory before its chunk is written to the file (checked on every write; a
    caller with quiet spells calls `flush_if_due` from a timer). 0 writes every message
    at once; None (the default, for bags written in one go) flushes only at 1 MiB chunks.
    Flushing hands the data to the OS, which is what survives the process being killed;
    only close() also fsyncs (a power cut can lose up to the OS's write-back delay).
    """

    def __init__(
        self,
        path: str | Path,
        task: str | None = None,
        overwrite: bool = False,
        flush_period: float | None = None,
        custom_data: Mapping[str, str] | None = None,
        *,
        staging_suffix: str = PARTIAL_SUFFIX,
    ) -> None:
        self.path = Path(path)
        if flush_period is not None and not (
            isinstance(flush_period, int | float) and flush_period >= 0 and math.isfinite(flush_period)
        ):
            raise BagError(f"{self.path}: flush_period must be a number of seconds >= 0, got {flush_period!r}")
        self.flush_period = flush_period
        if self.path.exists() and not overwrite:
            raise BagError(f"{self.path}: already exists (refusing to overwrite)")
        self.staging = self.path.with_name(self.path.name + staging_suffix)
        if self.staging.exists():
            _remove_abandoned(self.staging, overwrite)
        self.custom_data: dict[str, str] = {str(k): str(v) for k, v in (custom_data or {}).items()}
        if task is not None:
            self.custom_data[TASK_KEY] = str(task)
        self.recording_id = uuid.uuid4().hex
        self.file_name = f"{self.path.name}.mcap"
        self._topics: dict[str, _Topic] = {}
        self._schemas: dict[str, int] = {}
        self._start = 2**63 - 1
        self._end = 0
        self._pending = 0  # messages not yet handed to the OS
        self._oldest = 0.0  # monotonic time the oldest of them was written
        self._closed = False
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self.staging.mkdir()
        except FileExistsError:
            raise BagInUseError(f"{self.staging}: another writer created it just now") from None
        try:
            self._file = open(self.staging / self.file_name, "xb")
        except OSError:
            shutil.rmtree(self.staging, ignore_errors=True)
            raise
        try:
            if not try_lock(self._file):
                raise BagInUseError(f"{self.staging}: another process took it while it was being created")
            # No compression: chunks are small when flushed often, and an uncompressed tail is what a
            # crash leaves; rosbag2 records uncompressed by default too.
            self._mcap = McapWriter(self._file, compression=CompressionType.NONE)
            self._mcap.start(profile="ros2", library=_LIBRARY)
            # First, and flushed at once: the task label and the bag's identity survive any later kill.
            self._mcap.add_metadata(
                RECORDING_RECORD,
                {
                    "id": self.recording_id,
                    "bag": self.path.name,
                    "custom_data": yaml.safe_dump(self.custom_data, sort_keys=True),
                },
            )
            self._file.flush()
        except BaseException:
            self._file.close()
            shutil.rmtree(self.staging, ignore_errors=True)
            raise

    # ------------------------------------------------------------------ topics

    def add_topic(self, topic: str, msgtype: str, qos: Qos = SENSOR_QOS) -> None:
        """Declare a topic before writing to it; declaring it again with the same type does nothing."""
        if topic in self._topics:
            if self._topics[topic].msgtype != msgtype:
                raise BagError(f"{self.path}: topic {topic} is already {self._topics[topic].msgtype}, not {msgtype}")
            return
        try:
            msgdef, _ = TYPESTORE.generate_msgdef(msgtype, ros_version=2)
            digest = TYPESTORE.hash_rihs01(msgtype)
        except (KeyError, TypesysError):
            raise BagError(f"{self.path}: unknown message type {msgtype!r} for {topic}") from None
        encoding = "ros2idl" if msgdef.startswith("=" * 80 + "\nIDL: ") else "ros2msg"
        self._add_channel(
            topic,
            msgtype,
            encoding,
            msgdef.encode(),
            {"offered_qos_profiles": _qos_text([qos]), "topic_type_hash": digest},
            [qos],
            digest,
        )

    def _add_channel(
        self,
        topic: str,
        msgtype: str,
        schema_encoding: str,
        schema_data: bytes,
        metadata: dict[str, str],
        qos: list[Qos],
        digest: str,
        serialization: str = "cdr",
    ) -> None:
        self._check_open()
        if topic in self._topics:
            raise BagError(f"{self.path}: topic {topic} declared twice ({self._topics[topic].msgtype}, {msgtype})")
        if msgtype not in self._schemas:
            self._schemas[msgtype] = self._mcap.register_schema(msgtype, schema_encoding, schema_data)
        channel = self._mcap.register_channel(topic, serialization, self._schemas[msgtype], metadata)
        self._topics[topic] = _Topic(channel, msgtype, qos, digest, serialization)

    # ---------------------------------------------------------------- messages

    def write(self, topic: str, msg: Any, stamp_ns: int) -> None:
        self.write_raw(topic, bytes(TYPESTORE.serialize_cdr(msg, self._topic(topic).msgtype)), stamp_ns)

    def write_raw(
        self, topic: str, data: bytes, stamp_ns: int, publish_ns: int | None = None, sequence: int | None = None
    ) -> None:
        """A serialised message; `stamp_ns` is the record (receive) time, `publish_ns` the send time if known."""
        entry = self._topic(topic)
        self._check_open()
        stamp_ns = int(stamp_ns)
        self._mcap.add_message(
            entry.channel_id,
            log_time=stamp_ns,
            data=data,
            publish_time=stamp_ns if publish_ns is None else int(publish_ns),
            sequence=entry.count if sequence is None else int(sequence),
        )
        entry.count += 1
        self._start = min(self._start, stamp_ns)
        self._end = max(self._end, stamp_ns)
        if not self._pending:
            self._oldest = time.monotonic()
        self._pending += 1
        self.flush_if_due()

    def _topic(self, topic: str) -> _Topic:
        try:
            return self._topics[topic]
        except KeyError:
            raise BagError(f"{self.path}: topic {topic} was not added (call add_topic first)") from None

    def _check_open(self) -> None:
        if self._closed:
            raise BagError(f"{self.path}: the writer is closed")

    @property
    def counts(self) -> dict[str, int]:
        """Messages written so far, by topic."""
        return {t: e.count for t, e in self._topics.items()}

    @property
    def pending(self) -> int:
        """Messages written but not yet handed to the OS (what a kill now would lose)."""
        return self._pending

    def flush(self) -> None:
        """Write the open chunk to the file now (a complete MCAP chunk record and its index)."""
        self._check_open()
        self._mcap.flush()
        self._pending = 0

    def unflushed(self) -> tuple[int, float]:
        """(messages not yet handed to the OS, seconds the oldest of them has waited; 0 when none)."""
        return self._pending, (time.monotonic() - self._oldest) if self._pending else 0.0

    def flush_if_due(self) -> bool:
        """Flush if the oldest unflushed message has waited `flush_period`; True if it flushed."""
        if (
            self._pending
            and self.flush_period is not None
            and not self._closed
            and time.monotonic() - self._oldest >= self.flush_period
        ):
            self.flush()
            return True
        return False

    # ----------------------------------------------------------------- closing

    def metadata(self) -> dict:
        """The bag's metadata.yaml content (rosbag2 version 9, as `ros2 bag record` writes it)."""
        count = sum(e.count for e in self._topics.values())
        start = self._start if count else 0
        duration = self._end - self._start if count else 0
        return {
            "rosbag2_bagfile_information": {
                "version": 9,
                "storage_identifier": "mcap",
                "duration": {"nanoseconds": duration},
                "starting_time": {"nanoseconds_since_epoch": start},
                "message_count": count,
                "topics_with_message_count": [
                    {
                        "topic_metadata": {
                            "name": topic,
                            "type": e.msgtype,
                            "serialization_format": e.serialization,
                            "offered_qos_profiles": dump_qos_v9(e.qos),
                            "type_description_hash": e.digest,
                        },
                        "message_count": e.count,
                    }
                    for topic, e in self._topics.items()
                ],
                "compression_format": "",
                "compression_mode": "",
                "relative_file_paths": [self.file_name],
                "files": [
                    {
                        "path": self.file_name,
                        "starting_time": {"nanoseconds_since_epoch": start},
                        "duration": {"nanoseconds": duration},
                        "message_count": count,
                    }
                ],
                "custom_data": dict(self.custom_data),
                "ros_distro": "jazzy",
            }
        }

    def close(self) -> Path:
        """Finish the file (summary, footer), write metadata.yaml, fsync, and rename the folder to its name.

        If this fails, the .partial folder is left as it is for recover_bag.
        """
        self._check_open()
        try:
            meta = self.metadata()
            info = yaml.safe_dump(meta["rosbag2_bagfile_information"], sort_keys=False)
            # rosbag2 keeps a copy of the bag info in the file, for tools that read the .mcap alone.
            self._mcap.add_metadata("rosbag2", {"serialized_metadata": info, "ROS_DISTRO": "jazzy"})
            self._mcap.finish()
            self._file.flush()
            os.fsync(self._file.fileno())
            _write_durable(self.staging / "metadata.yaml", yaml.safe_dump(meta, sort_keys=False))
            if self.path.exists():  # overwrite=True was checked when opening
                shutil.rmtree(self.path)
            self.staging.rename(self.path)
            fsync_dir(self.path.parent)
        finally:
            # The lock goes only now: until the rename, a recovery must not take this folder for abandoned.
            self._closed = True
            self._file.close()
        return self.path

    def abort(self) -> None:
        """Close and delete the unfinished bag (its content is not wanted)."""
        if not self._closed:
            self._closed = True
            self._file.close()
        shutil.rmtree(self.staging, ignore_errors=True)

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def _remove_abandoned(staging: Path, overwrite: bool) -> None:
    """A writer found an earlier unfinished folder of the bag it is about to write."""
    for file in sorted(staging.glob("*.mcap")):
        with open(file, "rb") as f:
            if not try_lock(f):
                raise BagInUseError(f"{staging}: another writer is writing it")
    if not overwrite:
        raise BagError(
            f"{staging}: an unfinished earlier recording of this bag is in the way; "
            f"recover it (corr_transfer.data.bag_recovery.recover_bag) or move it away"
        )
    shutil.rmtree(staging)
