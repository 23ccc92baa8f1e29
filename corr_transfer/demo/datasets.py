"""Experiment datasets: scripted demonstrations recorded as MCAP bags, cached on disk.

The cache key is a digest of the simulation's source, so changing a demonstrator
rebuilds the bags instead of reusing stale ones. Training reads the bags back
with the same reader `corr-transfer train` uses.
"""

from __future__ import annotations

import fcntl
import hashlib
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from corr_transfer.data.dataset import read_dataset, write_demonstration
from corr_transfer.data.demonstration import Demonstration
from corr_transfer.progress import progress_bar
from corr_transfer.sim.experiments import Experiment

SIM_SOURCE = Path(__file__).resolve().parent.parent / "sim"
_COMPLETE = "COMPLETE"


def sim_digest() -> str:
    h = hashlib.sha256()
    for path in sorted(SIM_SOURCE.glob("*.py")):
        h.update(path.name.encode())
        h.update(path.read_bytes())
    return h.hexdigest()[:12]


def experiment_dataset(experiment: Experiment, cache: Path, progress: bool = True) -> Path:
    """Folder with train/ and test/ bags of the experiment (built once, then reused).

    Processes sharing a cache (the demo's parallel sections, two demos at once) build a
    folder once: the first holds a lock on it while building, the others wait for it.
    """
    folder = cache / f"experiment_{experiment.name}_{sim_digest()}"
    if (folder / _COMPLETE).is_file():
        return folder
    cache.mkdir(parents=True, exist_ok=True)
    with cache_lock(cache / f"{folder.name}.lock"):
        if not (folder / _COMPLETE).is_file():
            _build(experiment, folder, progress)
    return folder


@contextmanager
def cache_lock(path: Path) -> Iterator[None]:
    """Hold an exclusive lock on `path` (created if missing): one process builds, the others wait."""
    with open(path, "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes, also if this process dies
        yield


def _build(experiment: Experiment, folder: Path, progress: bool) -> None:
    if folder.exists():
        shutil.rmtree(folder)  # an interrupted build: start again
    robots = experiment.robot_set()
    jobs = [("train", t) for t in experiment.train_tasks()] + [("test", t) for t in experiment.test_tasks()]
    for split, task in progress_bar(jobs, desc="demonstrate", disable=not progress, unit="task"):
        write_demonstration(folder / split / task.label, experiment.demonstrate(task), robots)
    (folder / _COMPLETE).write_text("ok\n")


def load_split(experiment: Experiment, folder: Path) -> tuple[list[Demonstration], list[Demonstration]]:
    robots = experiment.robot_set()
    return read_dataset(folder / "train", robots), read_dataset(folder / "test", robots)
