"""The pipeline's ceiling, cached: every robot executing its own demonstration of each test task.

What a robot misses executing its own demonstration is lost to the controllers and the simulator.
Those outcomes depend only on the simulator and on the executed trajectories, so they are stored in
the dataset's folder under a digest of those trajectories: the demo's sections that report them
(B, C) execute them once, and B's companion section B-promp does so first, beside B's training, so
that they are off B's critical path. A change to how the trajectories are made changes the digest;
a change to the simulator changes the dataset's folder (datasets.sim_digest).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

from corr_transfer.data.demonstration import Demonstration
from corr_transfer.demo.datasets import cache_lock
from corr_transfer.demo.transfers import PlannedTransfer, TransferRun, planned_demonstrated
from corr_transfer.progress import progress_bar
from corr_transfer.sim.experiments import Experiment
from corr_transfer.sim.scoring import Outcome

if TYPE_CHECKING:
    import numpy as np

    from corr_transfer.robots import RobotSet

_NOT_STORED = ("executed_path", "image")  # arrays the reports do not use from the ceiling


def demonstrated_runs(
    experiment: Experiment, folder: Path, demos: list[Demonstration], robots: RobotSet, progress: bool = True
) -> list[TransferRun]:
    """Every robot of every demonstration executing its own demonstration (method "demonstrated"),
    read from `folder` if executed before, else executed and stored there."""
    planned = [p for demo in demos for p in planned_demonstrated(experiment, demo, robots)]
    path = folder / f"demonstrated_{_digest(planned)}.json"
    with cache_lock(folder / "demonstrated.lock"):
        outcomes = _stored(path, planned)
        if outcomes is None:
            outcomes = [
                experiment.execute(experiment.task(p.task), p.target, p.trajectory.times, p.trajectory.mean)
                for p in progress_bar(planned, desc="own demonstrations", disable=not progress)
            ]
            partial = path.with_suffix(".part")
            partial.write_text(json.dumps([_record(o) for o in outcomes], default=_plain))
            os.replace(partial, path)  # atomic: a killed run leaves no half-written file to read
    return [p.run(o) for p, o in zip(planned, outcomes)]


def _stored(path: Path, planned: list[PlannedTransfer]) -> list[Outcome] | None:
    """The outcomes stored at `path`, or None if there are none or the file is not one this module wrote
    for `planned` (damaged, edited): then they are executed again and the file replaced."""
    try:
        outcomes = [_outcome(record) for record in json.loads(path.read_text())]
    except (OSError, ValueError, TypeError, AttributeError):  # missing, not JSON, not records of outcomes
        return None
    same = len(outcomes) == len(planned) and all(
        (o.task, o.robot) == (p.task, p.target) for o, p in zip(outcomes, planned)
    )
    return outcomes if same else None


def _digest(planned: list[PlannedTransfer]) -> str:
    h = hashlib.sha256()
    for p in planned:
        h.update(f"{p.experiment}/{p.task}/{p.source}/{p.target}".encode())
        h.update(p.trajectory.times.tobytes())
        h.update(p.trajectory.mean.tobytes())
    return h.hexdigest()[:16]


def _record(outcome: Outcome) -> dict:
    return {f.name: getattr(outcome, f.name) for f in dataclasses.fields(outcome) if f.name not in _NOT_STORED}


def _plain(value: np.generic) -> Any:
    """numpy scalars (np.bool_ is not a float subclass) as Python ones."""
    return value.item()


def _outcome(record: dict) -> Outcome:
    # JSON has lists where the outcome has tuples; floats round-trip exactly (repr).
    return Outcome(**{k: tuple(v) if isinstance(v, list) else v for k, v in record.items()})
