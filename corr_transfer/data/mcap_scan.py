"""A tolerant pass over an MCAP file: every complete record that a writer killed at any byte left.

rosbags and mcap's default reader need the summary a finished file ends with; a crashed
writer's file has none and may end inside a record. bag_recovery copies what this finds.
"""

from __future__ import annotations

import os
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from io import BytesIO
from typing import BinaryIO

import yaml
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, Header, Message, Metadata, Schema

from corr_transfer.data.bags import RECORDING_RECORD, BagError

_MAGIC = b"\x89MCAP0\r\n"


@dataclass
class McapScan:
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
        records.append((op, data[pos + 9 : pos + 9 + length]))
        pos += 9 + length
    return records


def scan_messages(f: BinaryIO, scan: McapScan) -> Iterator[Message]:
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
            scan.problem = (
                f"record at byte {pos} (opcode {op:#04x}) is cut off: {length} bytes announced, "
                f"{scan.size - pos - 9} in the file"
            )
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
