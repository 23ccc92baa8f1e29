"""Run the demo's sections, in parallel worker processes when there is more than one CPU.

The sections share nothing but the dataset cache (B and B-promp the same folder: the
first to need it builds it, the other waits; demo/datasets.py).
One process per core with one torch thread each uses a small machine better than one
process with several threads (CHANGELOG.md has the timings).
Sections start in SCHEDULE's order: the longest first, except that B-promp comes before C because
it executes the ceiling B reads after its training (demo/ceiling.py).
"""

from __future__ import annotations

import multiprocessing
import time
from collections.abc import Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from corr_transfer import progress

if TYPE_CHECKING:
    from multiprocessing.sharedctypes import Synchronized
    from multiprocessing.synchronize import RLock

    from corr_transfer.demo.runner import DemoSettings

# The longest sections first (CHANGELOG.md has a default run's section times).
SCHEDULE = ("B", "A", "B-promp", "C", "external")


@dataclass
class SectionResult:
    lines: list[str]
    goals: list = field(default_factory=list)
    seconds: float = 0.0
    choices: list[str] = field(default_factory=list)  # rows of the table of what `--recipe auto` chose


def run_section(section: str, settings: DemoSettings) -> SectionResult:
    """One section in this process: report lines, its goals and seconds."""
    import torch

    from corr_transfer.demo.experiment_a import experiment_a
    from corr_transfer.demo.experiment_b import experiment_b, experiment_b_promp
    from corr_transfer.demo.experiment_c import experiment_c
    from corr_transfer.demo.external_data import run_external

    # One thread: these networks are small, and on a shared machine two threads wait on each other.
    torch.set_num_threads(1)
    progress.set_prefix(f"{section}: ")
    start = time.perf_counter()
    experiments = {
        "A": experiment_a,
        "B": experiment_b,
        "B-promp": experiment_b_promp,
        "C": experiment_c,
        "external": run_external,
    }
    lines, goals, choices = experiments[section](settings)
    return SectionResult(lines, goals, time.perf_counter() - start, choices)


def _init_worker(lines: Synchronized[int], lock: RLock) -> None:
    from tqdm import tqdm

    tqdm.set_lock(lock)  # one lock for all workers' bars, which share the terminal
    with lines.get_lock():
        line = lines.value
        lines.value += 1
    progress.set_worker_line(line)


def run_sections(work: list[tuple[str, DemoSettings]], jobs: int) -> Iterator[tuple[int, SectionResult]]:
    """(index into `work`, result) as each (section, settings) pair finishes; with jobs == 1 in this
    process, in the given order. Several seeds are several pairs of the same section."""
    several = len({settings.seed for _, settings in work}) > 1
    label = {
        i: f"{section} (seed {settings.seed})" if several else section for i, (section, settings) in enumerate(work)
    }
    if jobs == 1 or len(work) == 1:
        for i, (section, settings) in enumerate(work):
            print(f"[demo] {label[i]} ...", flush=True)
            yield i, run_section(section, settings)
        return

    # spawn, not fork: PyBullet and torch keep threads and global state a fork would copy half-made.
    context = multiprocessing.get_context("spawn")
    # The longest sections first, each over all its seeds (sorted() keeps the seeds' order).
    order = sorted(
        range(len(work)), key=lambda i: SCHEDULE.index(work[i][0]) if work[i][0] in SCHEDULE else len(SCHEDULE)
    )
    with ProcessPoolExecutor(
        jobs, mp_context=context, initializer=_init_worker, initargs=(context.Value("i", 0), context.RLock())
    ) as pool:
        pending: dict[Future, int] = {}
        for i in order:
            print(f"[demo] {label[i]} ...", flush=True)
            pending[pool.submit(run_section, *work[i])] = i
        while pending:
            finished, _ = wait(pending, return_when=FIRST_COMPLETED)
            for future in finished:
                i = pending.pop(future)
                try:
                    result = future.result()
                except BaseException:
                    for other in pending:
                        other.cancel()
                    raise
                yield i, result
