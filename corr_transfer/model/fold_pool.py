"""Worker processes that train a trial's folds after the first beside the search's own process, each on
one thread (as the search's own fold), so the scores do not depend on which process trains a fold."""

from __future__ import annotations

import multiprocessing
import os
import threading
import time
from concurrent.futures import Future, ProcessPoolExecutor
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from corr_transfer.data.demonstration import Demonstration
from corr_transfer.model.config import TrainConfig
from corr_transfer.model.folds import FoldCurve, fold_curve
from corr_transfer.robots import RobotSet

if TYPE_CHECKING:
    from multiprocessing.sharedctypes import Synchronized

_WORKER: dict[str, Any] = {}


def _worker_start(
    demos: list[Demonstration], robots: RobotSet, data_digest: str, running: Synchronized[int], parent: int
) -> None:
    torch.set_num_threads(1)  # as the search's own fold: same results whichever process trains a fold
    _WORKER.update(demos=demos, robots=robots, data_digest=data_digest, running=running)
    threading.Thread(target=_exit_with_parent, args=(parent,), name="parent-watch", daemon=True).start()


def _exit_with_parent(parent: int) -> None:
    """End this worker when the search's process is gone (killed, say): an orphan would train on alone."""
    while os.getppid() == parent:
        time.sleep(1.0)
    os._exit(1)


def _worker_fold(record: dict, held: list[int], scales: dict[str, np.ndarray], trial: int) -> FoldCurve:
    demos, grid = _WORKER["demos"], np.linspace(0.0, 1.0, int(record["grid_size"]))
    running = _WORKER["running"]
    return fold_curve(
        demos,
        _WORKER["robots"],
        TrainConfig.model_validate(record),
        held,
        [demos[i] for i in held],
        scales,
        grid,
        _WORKER["data_digest"],
        ended=lambda: running.value != trial,
    )


class FoldPool:
    """Worker processes that train the folds after the first, so a trial's folds use every core.

    The number of the trial whose folds may run is shared with the workers (given them when they
    start, the only way multiprocessing shares a value with a pool); a fold of any other trial ends
    at its next evaluation."""

    def __init__(self, workers: int, demos: list[Demonstration], robots: RobotSet, data_digest: str) -> None:
        # spawn, not fork: torch keeps threads and state a fork would copy half-made.
        context = multiprocessing.get_context("spawn")
        self._running = context.Value("q", -1)
        self._executor = ProcessPoolExecutor(
            workers,
            mp_context=context,
            initializer=_worker_start,
            initargs=(demos, robots, data_digest, self._running, os.getpid()),
        )

    def submit(self, record: dict, held: list[int], scales: dict[str, np.ndarray], trial: int) -> Future:
        self._running.value = trial
        return self._executor.submit(_worker_fold, record, held, scales, trial)

    def end_trial(self) -> None:
        self._running.value = -1

    def close(self) -> None:
        self._executor.shutdown(wait=True, cancel_futures=True)
