"""Repair crashed recordings: the equivalent of `ros2 bag reindex` for this project's bags.

A recorder killed outright (SIGKILL, the OOM killer, a power cut) leaves a bag that neither
rosbags nor mcap's default (indexed) reader opens: recorder_node's `<name>.partial` folder has
no metadata.yaml and its .mcap ends without a summary, possibly inside a chunk; a bag another
tool was writing may have the same damage under its final name. Repairing copies every complete
record (chunk CRCs checked) into a new, finished bag with metadata.yaml and the MCAP summary and
index, keeps the task label and the topics' offered QoS, and drops the unfinished tail
(corr_transfer.data.bag_recovery.recover_bag). The copy is made beside the damaged bag and renamed when
complete; only then is the damaged one removed, so a repair that crashes loses nothing.

`corr-transfer repair PATH` runs `repair` on a bag, a `.partial` folder or a folder of bags;
recorder_node runs `repair_folder` on its output folder at start and at every ~/start.
"""

from __future__ import annotations

import re
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import yaml

from corr_transfer.data.bag_recovery import recover_bag, unfinished_bags
from corr_transfer.data.bags import PARTIAL_SUFFIX, RECOVERING_SUFFIX, BagError, BagInUseError

# A bag under its final name whose .mcap changed this recently may still be open in a recorder we
# cannot see (only corr_transfer's own writers hold a lock that says so): leave it unless forced.
RECENT_WRITE = 5.0  # seconds

REPAIRED, COMPLETE, EMPTY, IN_USE, FAILED = "repaired", "complete", "empty", "in use", "failed"


@dataclass
class RepairOutcome:
    """What repair did with one bag folder."""

    path: Path  # the folder looked at
    status: str  # REPAIRED, COMPLETE (nothing to do), EMPTY (held no message: removed), IN_USE, FAILED
    text: str  # one line for the user
    bag: Path | None = None  # the readable bag afterwards (None for EMPTY, IN_USE, FAILED)

    @property
    def ok(self) -> bool:
        return self.status in (REPAIRED, COMPLETE, EMPTY)


def bag_problem(path: str | Path) -> str | None:
    """Why a bag folder is not readable by both rosbags and mcap's default reader; None if it is."""
    from mcap.reader import make_reader
    from rosbags.rosbag2 import Reader

    path = Path(path)
    files = sorted(path.glob("*.mcap"))
    if not files:
        return "holds no .mcap file"
    if not (path / "metadata.yaml").is_file():
        return "no metadata.yaml"
    try:
        with Reader(path):
            pass
    except Exception as exc:  # rosbags raises several kinds for a damaged bag
        return f"rosbags cannot open it: {exc}"
    for file in files:
        try:
            with open(file, "rb") as f:
                summary = make_reader(f).get_summary()
        except Exception as exc:  # truncated: mcap raises while looking for the footer
            return f"{file.name} is cut short (mcap: {exc})"
        if summary is None:
            return f"{file.name} has no summary (its writer never finished it)"
    return None


def _custom_data(path: Path) -> dict[str, str]:
    """custom_data of a metadata.yaml that is still readable (a bag damaged after it was written)."""
    try:
        meta = yaml.safe_load((path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        return {str(k): str(v) for k, v in dict(meta.get("custom_data") or {}).items()}
    except (OSError, yaml.YAMLError, KeyError, TypeError, ValueError, AttributeError):
        return {}


def _from_recovery(partial: Path, dest: Path | None = None, custom: dict[str, str] | None = None) -> RepairOutcome:
    # A recorder's own partial with nothing in it goes (as the recorder always did); a bag the user had
    # under its final name is never deleted, even when no complete message can be read from it.
    result = recover_bag(partial, dest, custom_data=custom, remove_empty=dest is None)
    if result.path is None:
        return RepairOutcome(partial, EMPTY, result.describe())
    return RepairOutcome(partial, REPAIRED, result.describe(), result.path)


def repair_bag(path: str | Path, force: bool = False) -> RepairOutcome:
    """Make one bag folder readable by rosbags and mcap's default reader (see the module's text).

    - `<name>.partial` (a recorder died writing it): recovered into `<name>` (or `<name>_recovered`
      if that is taken); a partial a live recorder holds raises BagInUseError.
    - `<name>.recovering` left alone by an interrupted repair: its `.partial` is repaired instead.
    - a bag under its final name: left as it is when both readers open it (COMPLETE); otherwise
      (no metadata.yaml, an .mcap cut short) it is repaired in place under the same name, its
      metadata's custom_data kept. One whose .mcap changed in the last RECENT_WRITE seconds may
      still be being written and raises BagInUseError unless `force`.

    Raises BagError when it cannot be repaired (not an MCAP bag, several .mcap files, no complete
    message in a bag under its final name, ...); the damaged bag is then left as it was.
    """
    path = Path(path)
    if not path.is_dir():
        raise BagError(f"{path}: no such bag folder")
    if path.name.endswith(PARTIAL_SUFFIX):
        return _from_recovery(path)
    if path.name.endswith(RECOVERING_SUFFIX):
        base = path.name[: -len(RECOVERING_SUFFIX)]
        # The copy is named after the bag it was becoming: `<name>`, `<name>_recovered` or `<name>_recovered_N`.
        names = {base, base.removesuffix("_recovered"), re.sub(r"_recovered_\d+$", "", base)}
        partial = next((p for p in unfinished_bags(path.parent) if p.name[: -len(PARTIAL_SUFFIX)] in names), None)
        if partial is not None:  # recover_bag replaces the stale copy as it goes
            return _from_recovery(partial)
        raise BagError(
            f"{path}: a copy left by an interrupted repair whose .partial is gone; nothing to "
            f"repair it from (rename it to {base}{PARTIAL_SUFFIX} to recover what it holds)"
        )
    problem = bag_problem(path)
    if problem is None:
        return RepairOutcome(path, COMPLETE, f"{path}: complete, readable by rosbags and mcap; nothing to do", path)
    files = sorted(path.glob("*.mcap"))
    if not files:
        raise BagError(f"{path}: {problem}; nothing to repair it from")
    if len(files) > 1:
        raise BagError(f"{path}: holds {len(files)} .mcap files (a split bag); repair handles one")
    age = time.time() - files[0].stat().st_mtime
    if age < RECENT_WRITE and not force:
        raise BagInUseError(
            f"{path}: {files[0].name} changed {age:.1f} s ago: a recorder may still be writing "
            f"it; stop it first (or force the repair)"
        )
    custom = _custom_data(path)
    partial = path.with_name(path.name + PARTIAL_SUFFIX)
    if partial.exists():
        raise BagError(f"{path}: {partial.name} is in the way; repair that first")
    # Under the .partial name the damaged bag is what a killed recorder leaves: a crash from here on
    # leaves a partial the next repair (or recorder start) finishes, never a bag that reads as whole.
    path.rename(partial)
    try:
        outcome = _from_recovery(partial, dest=path, custom=custom)
    except BaseException:
        if partial.exists() and not path.exists():
            partial.rename(path)  # refused or failed before anything was made: as it was
        raise
    outcome.path = path
    outcome.text = f"{problem}; repaired: " + outcome.text
    return outcome


def _attempt(path: Path, force: bool = False) -> RepairOutcome:
    try:
        return repair_bag(path, force=force)
    except BagInUseError as exc:
        return RepairOutcome(path, IN_USE, str(exc))
    except (BagError, OSError) as exc:
        return RepairOutcome(path, FAILED, str(exc))


def repair_folder(folder: str | Path, skip: Iterable[Path] = ()) -> list[RepairOutcome]:
    """Recover every `.partial` bag in `folder` (what recorder_node runs at start and at ~/start).

    Partials in `skip` (the caller's own recording) and those a live recorder holds are left alone
    (IN_USE); one that cannot be recovered is left as it is (FAILED). Never raises for a bag.
    """
    folder = Path(folder)
    skip = {Path(p) for p in skip}
    try:
        partials = unfinished_bags(folder)
    except OSError as exc:
        return [RepairOutcome(folder, FAILED, f"cannot look for unfinished bags in {folder}: {exc}")]
    return [_attempt(p) for p in partials if p not in skip]


def repair(path: str | Path, force: bool = False) -> list[RepairOutcome]:
    """`corr-transfer repair PATH`: a bag or `.partial` folder, or a folder of them (each unfinished or
    damaged bag in it is repaired, complete ones are left as they are)."""
    path = Path(path)
    if not path.is_dir():
        raise BagError(f"{path}: no such bag folder")
    if (
        path.name.endswith((PARTIAL_SUFFIX, RECOVERING_SUFFIX))
        or any(path.glob("*.mcap"))
        or (path / "metadata.yaml").is_file()
    ):
        return [_attempt(path, force)]
    children = sorted(p for p in path.iterdir() if p.is_dir())
    bags = [
        p
        for p in children
        if p.name.endswith(PARTIAL_SUFFIX) or (not p.name.endswith(RECOVERING_SUFFIX) and any(p.glob("*.mcap")))
    ]
    if not bags:
        raise BagError(f"{path}: neither a bag nor a folder of bags (no .mcap file in it or its sub-folders)")
    outcomes = []
    for bag in bags:
        if not bag.exists():  # an earlier repair in this loop renamed or removed it
            continue
        outcomes.append(_attempt(bag, force))
    return outcomes
