"""Experiment datasets: scripted demonstrations recorded as MCAP bags, cached on disk.

The cache key is a digest of the simulation's source, so changing a demonstrator
rebuilds the bags instead of reusing stale ones. Training reads the bags back
with the same reader `corr-transfer train` uses.
"""

from __future__ import annotations

import fcntl
import hashlib
import multiprocessing
import os
import shutil
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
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
    jobs = [("train", t) for t in experiment.train_tasks()] + [("test", t) for t in experiment.test_tasks()]
    paths = [folder / split / task.label for split, task in jobs]
    # One simulation per core, in the main process only: in a worker of the demo's parallel sections
    # the other sections already use the cores. Each demonstration is scripted, so the bags are the
    # same whichever process writes them.
    workers = min(os.cpu_count() or 1, len(jobs)) if multiprocessing.parent_process() is None else 1
    bar = progress_bar(total=len(jobs), desc="demonstrate", disable=not progress, unit="task")
    if workers <= 1:
        for path, (_, task) in zip(paths, jobs):
            _demonstrate(experiment, task, path)
            bar.update()
    else:
        # spawn, not fork: PyBullet keeps global state a fork would copy half-made
        context = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(workers, mp_context=context) as pool:
            for done in as_completed([pool.submit(_demonstrate, experiment, t, p) for p, (_, t) in zip(paths, jobs)]):
                done.result()
                bar.update()
    bar.close()
    (folder / _COMPLETE).write_text("ok\n")


def _demonstrate(experiment: Experiment, task: object, path: Path) -> None:
    write_demonstration(path, experiment.demonstrate(task), experiment.robot_set())


def load_split(experiment: Experiment, folder: Path) -> tuple[list[Demonstration], list[Demonstration]]:
    robots = experiment.robot_set()
    return read_dataset(folder / "train", robots), read_dataset(folder / "test", robots)
