"""rosbag2 MCAP bags: written with the `mcap` library, read with rosbags (no ROS installation needed).

A bag is a folder holding metadata.yaml and one .mcap file, as `ros2 bag record -s mcap`
writes it (same profile, schemas, channel metadata and metadata.yaml fields). Its metadata
`custom_data` may carry a task label under TASK_KEY, which pairs robots recorded in
different bags.

Writing is crash-safe: a bag grows in `<name>.partial/` and is renamed to `<name>` only
once complete, and with a `flush_period` every message reaches the file within that time.
A writer killed mid-bag leaves a `.partial` folder that `recover_bag` turns into a
complete bag (every message that reached the file; the unfinished tail is dropped);
corr_transfer.data.repair (`corr-transfer repair`) applies it to bags and folders.
"""

from __future__ import annotations

import logging
import math
import os
import shutil
import struct
import time
import uuid
import zlib
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from types import SimpleNamespace
from typing import BinaryIO

import numpy as np
import yaml
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, Header, Message, Metadata, Schema
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.rosbag2 import Reader
from rosbags.rosbag2.metadata import dump_qos_v9, parse_qos
from rosbags.typesys import Stores, TypesysError, get_typestore

try:
    import fcntl
except ImportError:  # not POSIX: no cross-process lock, so recovery cannot tell a live writer (see _try_lock)
    fcntl = None

TASK_KEY = "corr_transfer.task"
RECOVERED_FROM_KEY = "corr_transfer.recovered_from"  # custom_data of a recovered bag: the .partial it came from
RECORDING_ID_KEY = "corr_transfer.recording_id"  # ... and the id of the recording (tells a re-run it is done)
PARTIAL_SUFFIX = ".partial"  # a bag being written, or left behind by a writer that died
RECOVERING_SUFFIX = ".recovering"  # a recovered copy being written (the .partial is kept until it is complete)
RECORDING_RECORD = "corr_transfer.recording"  # MCAP metadata record written at open: what recovery needs
DEFAULT_FLUSH_PERIOD = 0.5  # recorder default, seconds; see BagWriter
TYPESTORE = get_typestore(Stores.ROS2_JAZZY)

_MAGIC = b"\x89MCAP0\r\n"
_LIBRARY = "corr_transfer (mcap python writer)"
_log = logging.getLogger(__name__)


class BagError(ValueError):
    """A bag cannot be read or written; the message names the bag and the cause."""


class BagInUseError(BagError):
    """The .partial bag is open in a live writer (or another recovery): leave it alone."""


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


# ------------------------------------------------------------------------ file helpers

def _try_lock(file: BinaryIO) -> bool:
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


def _fsync_dir(path: Path) -> None:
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

    def __init__(self, path: str | Path, task: str | None = None, overwrite: bool = False,
                 flush_period: float | None = None, custom_data: Mapping[str, str] | None = None,
                 *, staging_suffix: str = PARTIAL_SUFFIX) -> None:
        self.path = Path(path)
        if flush_period is not None and not (isinstance(flush_period, int | float) and flush_period >= 0
                                             and math.isfinite(flush_period)):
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
            if not _try_lock(self._file):
                raise BagInUseError(f"{self.staging}: another process took it while it was being created")
            # No compression: chunks are small when flushed often, and an uncompressed tail is what a
            # crash leaves; rosbag2 records uncompressed by default too.
            self._mcap = McapWriter(self._file, compression=CompressionType.NONE)
            self._mcap.start(profile="ros2", library=_LIBRARY)
            # First, and flushed at once: the task label and the bag's identity survive any later kill.
            self._mcap.add_metadata(RECORDING_RECORD, {
                "id": self.recording_id, "bag": self.path.name,
                "custom_data": yaml.safe_dump(self.custom_data, sort_keys=True)})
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
                raise BagError(f"{self.path}: topic {topic} is already {self._topics[topic].msgtype}, "
                               f"not {msgtype}")
            return
        try:
            msgdef, _ = TYPESTORE.generate_msgdef(msgtype, ros_version=2)
            digest = TYPESTORE.hash_rihs01(msgtype)
        except (KeyError, TypesysError):
            raise BagError(f"{self.path}: unknown message type {msgtype!r} for {topic}") from None
        encoding = "ros2idl" if msgdef.startswith("=" * 80 + "\nIDL: ") else "ros2msg"
        self._add_channel(topic, msgtype, encoding, msgdef.encode(),
                          {"offered_qos_profiles": _qos_text([qos]), "topic_type_hash": digest}, [qos], digest)

    def _add_channel(self, topic: str, msgtype: str, schema_encoding: str, schema_data: bytes,
                     metadata: dict[str, str], qos: list[Qos], digest: str, serialization: str = "cdr") -> None:
        self._check_open()
        if topic in self._topics:
            raise BagError(f"{self.path}: topic {topic} declared twice ({self._topics[topic].msgtype}, {msgtype})")
        if msgtype not in self._schemas:
            self._schemas[msgtype] = self._mcap.register_schema(msgtype, schema_encoding, schema_data)
        channel = self._mcap.register_channel(topic, serialization, self._schemas[msgtype], metadata)
        self._topics[topic] = _Topic(channel, msgtype, qos, digest, serialization)

    # ---------------------------------------------------------------- messages

    def write(self, topic: str, msg, stamp_ns: int) -> None:
        self.write_raw(topic, TYPESTORE.serialize_cdr(msg, self._topic(topic).msgtype), stamp_ns)

    def write_raw(self, topic: str, data: bytes, stamp_ns: int, publish_ns: int | None = None,
                  sequence: int | None = None) -> None:
        """A serialised message; `stamp_ns` is the record (receive) time, `publish_ns` the send time if known."""
        entry = self._topic(topic)
        self._check_open()
        stamp_ns = int(stamp_ns)
        self._mcap.add_message(entry.channel_id, log_time=stamp_ns, data=data,
                               publish_time=stamp_ns if publish_ns is None else int(publish_ns),
                               sequence=entry.count if sequence is None else int(sequence))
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
        if (self._pending and self.flush_period is not None and not self._closed
                and time.monotonic() - self._oldest >= self.flush_period):
            self.flush()
            return True
        return False

    # ----------------------------------------------------------------- closing

    def metadata(self) -> dict:
        """The bag's metadata.yaml content (rosbag2 version 9, as `ros2 bag record` writes it)."""
        count = sum(e.count for e in self._topics.values())
        start = self._start if count else 0
        duration = self._end - self._start if count else 0
        return {"rosbag2_bagfile_information": {
            "version": 9,
            "storage_identifier": "mcap",
            "duration": {"nanoseconds": duration},
            "starting_time": {"nanoseconds_since_epoch": start},
            "message_count": count,
            "topics_with_message_count": [
                {"topic_metadata": {"name": topic, "type": e.msgtype, "serialization_format": e.serialization,
                                    "offered_qos_profiles": dump_qos_v9(e.qos),
                                    "type_description_hash": e.digest},
                 "message_count": e.count}
                for topic, e in self._topics.items()],
            "compression_format": "",
            "compression_mode": "",
            "relative_file_paths": [self.file_name],
            "files": [{"path": self.file_name, "starting_time": {"nanoseconds_since_epoch": start},
                       "duration": {"nanoseconds": duration}, "message_count": count}],
            "custom_data": dict(self.custom_data),
            "ros_distro": "jazzy",
        }}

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
            _fsync_dir(self.path.parent)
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

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def _remove_abandoned(staging: Path, overwrite: bool) -> None:
    """A writer found an earlier unfinished folder of the bag it is about to write."""
    for file in sorted(staging.glob("*.mcap")):
        with open(file, "rb") as f:
            if not _try_lock(f):
                raise BagInUseError(f"{staging}: another writer is writing it")
    if not overwrite:
        raise BagError(f"{staging}: an unfinished earlier recording of this bag is in the way; "
                       f"recover it (corr_transfer.data.bags.recover_bag) or move it away")
    shutil.rmtree(staging)


# ----------------------------------------------------------------------- recovery

@dataclass
class _Scan:
    """What a tolerant pass over an MCAP file found."""

    size: int = 0
    good_end: int = 0  # offset just past the last complete top-level record of the data section
    complete: bool = False  # reached the data-end record (the writer finished the file)
    problem: str = ""  # why the scan stopped early, if it did
    header: Header | None = None
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    counts: dict[int, int] = field(default_factory=dict)  # channel id -> messages
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)

    @property
    def messages(self) -> int:
        return sum(self.counts.values())

    @property
    def dropped(self) -> int:
        return 0 if self.complete else self.size - self.good_end

    def recording(self) -> tuple[str | None, dict[str, str]]:
        """(recording id, custom_data) from the record BagWriter writes at open, or rosbag2's copy at close."""
        record = self.metadata.get(RECORDING_RECORD)
        if record is not None:
            try:
                custom = yaml.safe_load(record.get("custom_data", "")) or {}
            except yaml.YAMLError:
                custom = {}
            return record.get("id"), {str(k): str(v) for k, v in dict(custom).items()}
        try:
            info = yaml.safe_load(self.metadata.get("rosbag2", {}).get("serialized_metadata", "")) or {}
            custom = info.get("custom_data") or {}
            return None, {str(k): str(v) for k, v in dict(custom).items()}
        except (yaml.YAMLError, AttributeError, TypeError, ValueError):
            return None, {}


def _chunk_records(chunk: Chunk) -> list[tuple[int, bytes]]:
    """The (opcode, content) records inside a chunk, after checking its size and CRC."""
    if chunk.compression == "":
        data = chunk.data
    elif chunk.compression == "zstd":
        try:  # Python >= 3.14; before, rosbags' dependency backports.zstd (mcap's own path needs `zstandard`)
            from compression import zstd
        except ImportError:
            from backports import zstd

        data = zstd.decompress(chunk.data)
    elif chunk.compression == "lz4":
        import lz4.frame

        data = lz4.frame.decompress(chunk.data)
    else:
        raise ValueError(f"unsupported chunk compression {chunk.compression!r}")
    if len(data) != chunk.uncompressed_size:
        raise ValueError(f"chunk holds {len(data)} bytes, its header says {chunk.uncompressed_size}")
    if chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc:
        raise ValueError("chunk CRC mismatch")
    records = []
    pos = 0
    while pos < len(data):
        if len(data) - pos < 9:
            raise ValueError("chunk ends inside a record header")
        op, length = struct.unpack_from("<BQ", data, pos)
        if length > len(data) - pos - 9:
            raise ValueError("chunk record runs past the chunk")
        records.append((op, data[pos + 9:pos + 9 + length]))
        pos += 9 + length
    return records


def _records(f: BinaryIO, scan: _Scan) -> Iterator[Message]:
    """Messages of an MCAP data section in file order, filling `scan`; stops quietly at a broken tail.

    Every top-level record is framed (opcode, length, content) and taken only when all
    of it is in the file; a chunk only when its size and CRC check out. That is exactly
    what a writer killed at any byte leaves readable: every chunk it finished.
    """
    scan.size = os.fstat(f.fileno()).st_size
    f.seek(0)
    head = f.read(8)
    if head != _MAGIC:
        if _MAGIC.startswith(head):  # killed before the magic was out: nothing in it
            scan.good_end, scan.problem = len(head), "file ends inside the MCAP magic"
            return
        raise BagError(f"{getattr(f, 'name', 'file')}: not an MCAP file (bad magic {head[:8]!r})")
    pos = 8
    scan.good_end = pos
    while pos < scan.size:
        frame = f.read(9)
        if len(frame) < 9:
            scan.problem = f"file ends inside a record header at byte {pos}"
            return
        op, length = struct.unpack("<BQ", frame)
        if length > scan.size - pos - 9:
            scan.problem = f"record at byte {pos} (opcode {op:#04x}) is cut off: {length} bytes announced, " \
                           f"{scan.size - pos - 9} in the file"
            return
        content = f.read(length)
        if len(content) != length:
            scan.problem = f"short read at byte {pos}"
            return
        try:
            if op == Opcode.CHUNK:
                inner = _chunk_records(Chunk.read(ReadDataStream(BytesIO(content))))
            elif op in (Opcode.DATA_END, Opcode.FOOTER):
                scan.good_end, scan.complete = pos + 9 + length, True
                return
            else:
                inner = [(op, content)]
            parsed = [(o, _parse(o, c)) for o, c in inner]
        except (McapError, ValueError, struct.error, UnicodeDecodeError, OSError, RuntimeError) as exc:
            scan.problem = f"damaged record at byte {pos} (opcode {op:#04x}): {exc}"
            return
        pos += 9 + length
        scan.good_end = pos
        for o, record in parsed:
            if o == Opcode.HEADER:
                scan.header = record
            elif o == Opcode.SCHEMA:
                scan.schemas[record.id] = record
            elif o == Opcode.CHANNEL:
                scan.channels[record.id] = record
            elif o == Opcode.METADATA:
                scan.metadata[record.name] = record.metadata
            elif o == Opcode.MESSAGE:
                scan.counts[record.channel_id] = scan.counts.get(record.channel_id, 0) + 1
                yield record


def _parse(op: int, content: bytes):
    stream = ReadDataStream(BytesIO(content))
    if op == Opcode.MESSAGE:
        return Message.read(stream, len(content))
    if op == Opcode.SCHEMA:
        return Schema.read(stream)
    if op == Opcode.CHANNEL:
        return Channel.read(stream)
    if op == Opcode.METADATA:
        return Metadata.read(stream)
    if op == Opcode.HEADER:
        return Header.read(stream)
    return None  # indexes, attachments: rebuilt or not needed


@dataclass
class RecoveredBag:
    """What recover_bag did with one .partial folder."""

    source: Path
    path: Path | None  # the complete bag; None when the partial held no message (it was removed)
    counts: dict[str, int]  # topic -> messages in the bag
    task: str | None
    dropped_bytes: int  # unfinished tail of the file that could not be read (written at the kill)
    already: bool = False  # an earlier recovery had finished the bag but not removed the partial
    problem: str = ""  # where the readable data ended, if the file was cut

    def describe(self) -> str:
        if self.path is None:
            return f"{self.source}: held no complete message; removed"
        what = ", ".join(f"{topic} {n} messages" for topic, n in self.counts.items()) or "no messages"
        text = (f"{self.source} -> {self.path}: {what}"
                + (f" (task '{self.task}')" if self.task else " (no task label)"))
        if self.already:
            return text + "; it had been recovered before, removed the leftover partial"
        if self.dropped_bytes:
            text += f"; dropped {self.dropped_bytes} bytes of an unfinished tail"
        return text


def unfinished_bags(folder: str | Path) -> list[Path]:
    """`.partial` bag folders in `folder` (left by writers that did not finish, or still being written)."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    return sorted(p for p in folder.iterdir() if p.is_dir() and p.name.endswith(PARTIAL_SUFFIX))


def _bag_custom(path: Path) -> dict:
    try:
        meta = yaml.safe_load((path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        return {"custom": dict(meta.get("custom_data") or {}), "count": int(meta["message_count"]),
                "counts": {t["topic_metadata"]["name"]: int(t["message_count"])
                           for t in meta["topics_with_message_count"]}}
    except (OSError, yaml.YAMLError, KeyError, TypeError, ValueError, AttributeError):
        return {}


def _remove_partial(partial: Path, mcap_file: Path | None) -> None:
    """Remove a recovered (or empty) partial: its .mcap first, in one step, then what the writer put beside it."""
    if mcap_file is not None:
        mcap_file.unlink()
        _fsync_dir(partial)
    for name in ("metadata.yaml", "metadata.yaml.tmp"):
        (partial / name).unlink(missing_ok=True)
    try:
        partial.rmdir()
    except OSError as exc:  # something else lives there: not ours to delete
        _log.warning("%s: recovered, but left the folder (holds other files: %s)", partial, exc)


def recover_bag(partial: str | Path, dest: str | Path | None = None,
                custom_data: Mapping[str, str] | None = None, remove_empty: bool = True) -> RecoveredBag:
    """Turn a `.partial` bag left by a writer that died into a complete bag.

    Every complete record of the truncated .mcap is copied (schemas, channels with their
    offered QoS, messages with their times); the tail the writer was cutting when it died
    is dropped. The bag gets metadata.yaml with the real message counts and the partial's
    custom_data (task label), plus `corr_transfer.recovered_from`. It is written to
    `<dest>.recovering` and renamed when complete; only then is the partial removed, so a
    crash during recovery loses nothing (the next recovery starts again).

    `dest` defaults to the partial's name without `.partial`, or `<name>_recovered[_N]`
    if that is taken. Raises BagInUseError if a live writer holds the partial, and
    BagError if it is not a readable MCAP partial (it is then left untouched).
    A partial holding no complete message is removed and reported with path None (with
    `remove_empty` False it is left as it is and BagError raised). `custom_data` goes into the
    bag's custom_data over what the file itself records (a damaged bag's metadata.yaml, which a
    user may have edited: corr_transfer.data.repair).
    """
    partial = Path(partial)
    if not partial.is_dir():
        raise BagError(f"{partial}: no such bag folder")
    if dest is None and not partial.name.endswith(PARTIAL_SUFFIX):
        raise BagError(f"{partial}: not an unfinished bag (its name does not end in {PARTIAL_SUFFIX}); "
                       f"give the recovered bag a name")
    files = sorted(partial.glob("*.mcap"))
    if len(files) > 1:
        raise BagError(f"{partial}: holds {len(files)} .mcap files; recover_bag handles one")
    if not files:
        if any(p.name not in ("metadata.yaml", "metadata.yaml.tmp") for p in partial.iterdir()):
            raise BagError(f"{partial}: holds no .mcap file, but other files; left as it is")
        _remove_partial(partial, None)  # killed right after creating it, or after a recovery removed the .mcap
        return RecoveredBag(partial, None, {}, None, 0, problem="no .mcap file")
    source = files[0]
    try:
        f = open(source, "rb")
    except FileNotFoundError:
        raise BagInUseError(f"{partial}: its file went away (a writer finished it just now)") from None
    except OSError as exc:
        raise BagError(f"{partial}: cannot open {source.name}: {exc.strerror}") from None
    with f:
        if not _try_lock(f):
            raise BagInUseError(f"{partial}: a live writer (or another recovery) has it open")
        try:
            same = os.stat(source).st_ino == os.fstat(f.fileno()).st_ino
        except FileNotFoundError:
            same = False
        if not same:  # renamed between our open and our lock: its writer finished it
            raise BagInUseError(f"{partial}: a writer finished it just now")
        scan = _Scan()
        for _ in _records(f, scan):
            pass
        recording_id, custom = scan.recording()
        custom = {**custom, **{str(k): str(v) for k, v in (custom_data or {}).items()}}
        task = custom.get(TASK_KEY)
        if not scan.messages and not remove_empty:
            raise BagError(f"{partial}: holds no complete message to recover"
                           + (f" ({scan.problem})" if scan.problem else ""))
        if not scan.messages:
            _remove_partial(partial, source)
            return RecoveredBag(partial, None, {}, task, scan.dropped, problem=scan.problem)
        if scan.header is not None and scan.header.profile not in ("ros2", ""):
            raise BagError(f"{partial}: MCAP profile {scan.header.profile!r}, not a rosbag2 bag")
        counts = {scan.channels[c].topic: n for c, n in scan.counts.items() if c in scan.channels}
        if len(counts) < len(scan.counts):
            raise BagError(f"{partial}: messages on a channel the file never declares; left as it is")

        if dest is not None:
            dest = Path(dest)
            candidates: Iterable[Path] = [dest]
        else:
            base = partial.with_name(partial.name[:-len(PARTIAL_SUFFIX)])
            candidates = _names(base)
        for candidate in candidates:
            if candidate.exists():
                info = _bag_custom(candidate)
                theirs = info.get("custom", {})
                if (theirs.get(RECOVERED_FROM_KEY) == partial.name
                        and (theirs.get(RECORDING_ID_KEY) == recording_id if recording_id
                             else info.get("count") == scan.messages)):
                    _remove_partial(partial, source)
                    return RecoveredBag(partial, candidate, info.get("counts", counts), task, scan.dropped,
                                        already=True, problem=scan.problem)
                if dest is not None:
                    raise BagError(f"{dest}: already exists (refusing to overwrite)")
                continue
            staging = candidate.with_name(candidate.name + RECOVERING_SUFFIX)
            if staging.exists() and not _stale_copy_of(staging, partial.name, recording_id):
                if dest is not None:
                    raise BagError(f"{staging}: in the way (not a copy of {partial.name})")
                continue
            if staging.exists():
                shutil.rmtree(staging)  # an earlier recovery of this partial died half-way; the partial is intact
            break

        custom = {**custom, RECOVERED_FROM_KEY: partial.name}
        if recording_id:
            custom[RECORDING_ID_KEY] = recording_id
        writer = BagWriter(candidate, custom_data=custom, staging_suffix=RECOVERING_SUFFIX)
        try:
            _copy(f, scan, writer)
            writer.close()
        except BaseException:
            writer.abort()  # only the copy goes; the partial is untouched
            raise
        _remove_partial(partial, source)  # still under our lock: no second recovery can start in between
    return RecoveredBag(partial, candidate, counts, task, scan.dropped, problem=scan.problem)


def _names(base: Path) -> Iterator[Path]:
    yield base
    yield base.with_name(base.name + "_recovered")
    n = 2
    while True:
        yield base.with_name(f"{base.name}_recovered_{n}")
        n += 1


def _stale_copy_of(staging: Path, partial_name: str, recording_id: str | None) -> bool:
    """Is this .recovering folder an abandoned copy of `partial_name` (safe to delete)?"""
    files = sorted(staging.glob("*.mcap"))
    if not files:
        return not any(staging.iterdir())
    try:
        with open(files[0], "rb") as f:
            if not _try_lock(f):
                return False
            scan = _Scan()
            for _ in _records(f, scan):
                pass
    except (OSError, BagError):
        return False
    _, custom = scan.recording()
    return custom.get(RECOVERED_FROM_KEY) == partial_name and custom.get(RECORDING_ID_KEY) == recording_id


def _copy(f: BinaryIO, scan: _Scan, writer: BagWriter) -> None:
    """Second pass over the partial: every message the first pass found, into `writer`."""
    added: set[int] = set()
    again = _Scan()
    for message in _records(f, again):
        if again.good_end > scan.good_end:
            break  # the file cannot have grown (we hold its lock), but never copy past what was counted
        cid = message.channel_id
        if cid not in added:
            channel = scan.channels[cid]
            schema = scan.schemas.get(channel.schema_id)
            if schema is None:
                raise BagError(f"{writer.path}: channel {channel.topic} has no schema in the partial")
            metadata = dict(channel.metadata)
            qos = parse_qos(metadata.get("offered_qos_profiles", "")) if metadata.get("offered_qos_profiles") else []
            digest = metadata.get("topic_type_hash", "")
            if not digest and schema.name in TYPESTORE.types:
                digest = TYPESTORE.hash_rihs01(schema.name)
            writer._add_channel(channel.topic, schema.name, schema.encoding, schema.data, metadata, qos, digest,
                                channel.message_encoding)
            added.add(cid)
        writer.write_raw(scan.channels[cid].topic, message.data, message.log_time, message.publish_time,
                         message.sequence)


# ------------------------------------------------------------------------- reading

@dataclass
class BagMessage:
    topic: str
    msgtype: str
    stamp_ns: int  # when the bag received it
    msg: object


def is_bag(path: Path) -> bool:
    return (path / "metadata.yaml").is_file()


def _unfinished(path: Path) -> bool:
    return path.name.endswith((PARTIAL_SUFFIX, RECOVERING_SUFFIX))


def _refuse_unfinished(path: Path) -> None:
    if path.name.endswith(PARTIAL_SUFFIX):
        raise BagError(f"{path}: an unfinished bag (its writer stopped before closing it); make it readable "
                       f"with `corr-transfer repair {path}`, or restart recorder_node on its folder")
    if path.name.endswith(RECOVERING_SUFFIX):
        raise BagError(f"{path}: an interrupted recovery (the .partial it copies is still there)")


def find_bags(folder: str | Path) -> list[Path]:
    """Bags in a dataset folder (the folder itself, or its sub-folders), sorted by name.

    Unfinished bags (`.partial`, `.recovering`) are skipped with a warning: they are not
    complete demonstrations, and reading them as such would train on half a task.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise BagError(f"dataset folder not found: {folder}")
    _refuse_unfinished(folder)
    if is_bag(folder):
        return [folder]
    dirs = sorted(p for p in folder.iterdir() if p.is_dir())
    unfinished = [p.name for p in dirs if _unfinished(p)]
    if unfinished:
        _log.warning("%s: skipping unfinished bag(s) %s (a recorder stopped without closing them; "
                     "`corr-transfer repair %s`, or restarting recorder_node on this folder, "
                     "turns them into complete bags)", folder, ", ".join(unfinished), folder)
    bags = [p for p in dirs if not _unfinished(p) and is_bag(p)]
    if not bags:
        strays = [p.name for p in dirs if not _unfinished(p) and any(p.glob("*.mcap"))]
        hint = f" ({', '.join(strays)} hold .mcap files but no metadata.yaml)" if strays else ""
        if unfinished:
            hint += f"; unfinished: {', '.join(unfinished)}"
        raise BagError(f"{folder}: holds no rosbag2 bags (folders with metadata.yaml){hint}")
    return bags


def bag_task(path: Path) -> str | None:
    """The bag's `corr_transfer.task` label (metadata custom_data), or None."""
    _refuse_unfinished(Path(path))
    try:
        meta = yaml.safe_load((path / "metadata.yaml").read_text())
        custom = meta["rosbag2_bagfile_information"].get("custom_data") or {}
    except (OSError, yaml.YAMLError, KeyError, TypeError, AttributeError) as exc:
        raise BagError(f"{path}: unreadable metadata.yaml: {exc}") from None
    value = custom.get(TASK_KEY)
    return None if value is None else str(value)


def bag_topics(path: Path) -> dict[str, str]:
    """Topic -> message type of a bag."""
    _refuse_unfinished(Path(path))
    try:
        with Reader(path) as reader:
            return {c.topic: c.msgtype for c in reader.connections}
    except Exception as exc:
        raise BagError(f"{path}: cannot open bag: {exc}") from None


def read_messages(path: Path, topics: Iterable[str]) -> Iterator[BagMessage]:
    """Deserialised messages on the given topics, in bag order."""
    _refuse_unfinished(Path(path))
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
