"""Reading rosbag2 MCAP bags with rosbags: a dataset's bags, a bag's task label, topics and messages.

Unfinished bags (`.partial`, `.recovering`) are refused, or skipped when listing a
folder: they are not complete demonstrations.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import yaml
from rosbags.rosbag2 import Reader

from corr_transfer.data.bags import PARTIAL_SUFFIX, RECOVERING_SUFFIX, TASK_KEY, TYPESTORE, BagError

_log = logging.getLogger(__name__)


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
        raise BagError(
            f"{path}: an unfinished bag (its writer stopped before closing it); make it readable "
            f"with `corr-transfer repair {path}`, or restart recorder_node on its folder"
        )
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
        _log.warning(
            "%s: skipping unfinished bag(s) %s (a recorder stopped without closing them; "
            "`corr-transfer repair %s`, or restarting recorder_node on this folder, "
            "turns them into complete bags)",
            folder,
            ", ".join(unfinished),
            folder,
        )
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
                yield BagMessage(conn.topic, conn.msgtype, stamp, TYPESTORE.deserialize_cdr(raw, conn.msgtype))
    except BagError:
        raise
    except Exception as exc:
        raise BagError(f"{path}: cannot read bag: {exc}") from None
