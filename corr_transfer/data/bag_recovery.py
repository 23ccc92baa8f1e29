"""Recovering crashed recordings: the `.partial` bag of a writer that died -> a complete bag.

Every message that reached the file is kept (the unfinished tail is dropped). The copy
is written beside the partial and renamed when complete, and only then is the partial
removed, so a crash during recovery loses nothing. corr_transfer.data.repair
(`corr-transfer repair`) applies it to bags and folders.
"""

from __future__ import annotations

import logging
import os
import shutil
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import yaml
from rosbags.rosbag2.metadata import parse_qos

from corr_transfer.data.bag_writer import BagWriter
from corr_transfer.data.bags import (
    PARTIAL_SUFFIX,
    RECOVERING_SUFFIX,
    TASK_KEY,
    TYPESTORE,
    BagError,
    BagInUseError,
    fsync_dir,
    try_lock,
)
from corr_transfer.data.mcap_scan import McapScan, scan_messages

RECOVERED_FROM_KEY = "corr_transfer.recovered_from"  # custom_data of a recovered bag: the .partial it came from
RECORDING_ID_KEY = "corr_transfer.recording_id"  # ... and the id of the recording (tells a re-run it is done)

_log = logging.getLogger(__name__)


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
        text = f"{self.source} -> {self.path}: {what}" + (f" (task '{self.task}')" if self.task else " (no task label)")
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
        return {
            "custom": dict(meta.get("custom_data") or {}),
            "count": int(meta["message_count"]),
            "counts": {t["topic_metadata"]["name"]: int(t["message_count"]) for t in meta["topics_with_message_count"]},
        }
    except (OSError, yaml.YAMLError, KeyError, TypeError, ValueError, AttributeError):
        return {}


def _remove_partial(partial: Path, mcap_file: Path | None) -> None:
    """Remove a recovered (or empty) partial: its .mcap first, in one step, then what the writer put beside it."""
    if mcap_file is not None:
        mcap_file.unlink()
        fsync_dir(partial)
    for name in ("metadata.yaml", "metadata.yaml.tmp"):
        (partial / name).unlink(missing_ok=True)
    try:
        partial.rmdir()
    except OSError as exc:  # something else lives there: not ours to delete
        _log.warning("%s: recovered, but left the folder (holds other files: %s)", partial, exc)


def recover_bag(
    partial: str | Path,
    dest: str | Path | None = None,
    custom_data: Mapping[str, str] | None = None,
    remove_empty: bool = True,
) -> RecoveredBag:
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
        raise BagError(
            f"{partial}: not an unfinished bag (its name does not end in {PARTIAL_SUFFIX}); "
            f"give the recovered bag a name"
        )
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
        if not try_lock(f):
            raise BagInUseError(f"{partial}: a live writer (or another recovery) has it open")
        try:
            same = os.stat(source).st_ino == os.fstat(f.fileno()).st_ino
        except FileNotFoundError:
            same = False
        if not same:  # renamed between our open and our lock: its writer finished it
            raise BagInUseError(f"{partial}: a writer finished it just now")
        scan = McapScan()
        for _ in scan_messages(f, scan):
            pass
        recording_id, custom = scan.recording()
        custom = {**custom, **{str(k): str(v) for k, v in (custom_data or {}).items()}}
        task = custom.get(TASK_KEY)
        if not scan.messages and not remove_empty:
            raise BagError(
                f"{partial}: holds no complete message to recover" + (f" ({scan.problem})" if scan.problem else "")
            )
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
            base = partial.with_name(partial.name[: -len(PARTIAL_SUFFIX)])
            candidates = _names(base)
        for candidate in candidates:
            if candidate.exists():
                info = _bag_custom(candidate)
                theirs = info.get("custom", {})
                if theirs.get(RECOVERED_FROM_KEY) == partial.name and (
                    theirs.get(RECORDING_ID_KEY) == recording_id if recording_id else info.get("count") == scan.messages
                ):
                    _remove_partial(partial, source)
                    return RecoveredBag(
                        partial,
                        candidate,
                        info.get("counts", counts),
                        task,
                        scan.dropped,
                        already=True,
                        problem=scan.problem,
                    )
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
            if not try_lock(f):
                return False
            scan = McapScan()
            for _ in scan_messages(f, scan):
                pass
    except (OSError, BagError):
        return False
    _, custom = scan.recording()
    return custom.get(RECOVERED_FROM_KEY) == partial_name and custom.get(RECORDING_ID_KEY) == recording_id


def _copy(f: BinaryIO, scan: McapScan, writer: BagWriter) -> None:
    """Second pass over the partial: every message the first pass found, into `writer`."""
    added: set[int] = set()
    again = McapScan()
    for message in scan_messages(f, again):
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
            writer._add_channel(
                channel.topic,
                schema.name,
                schema.encoding,
                schema.data,
                metadata,
                qos,
                digest,
                channel.message_encoding,
            )
            added.add(cid)
        writer.write_raw(
            scan.channels[cid].topic, message.data, message.log_time, message.publish_time, message.sequence
        )
