"""Cross-validation folds over whole demonstrations, and a trial's settings scored on them: each fold
trains on the others and is scored on its held-out demonstrations at every evaluation step."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from corr_transfer import settings
from corr_transfer.data.demonstration import Demonstration
from corr_transfer.model.callbacks import TrainingCallbacks
from corr_transfer.model.config import TrainConfig
from corr_transfer.model.evaluation import held_out_scores, state_scales
from corr_transfer.model.training import train
from corr_transfer.robots import RobotSet

if TYPE_CHECKING:
    from corr_transfer.model.correspondence import CorrespondenceModel
    from corr_transfer.model.fold_pool import FoldPool

# Per fold: (held-out indices, their demonstrations, the training part's state scales).
FoldData = list[tuple[list[int], list[Demonstration], dict[str, np.ndarray]]]
# A fold trained in the search's own process: (held-out indices, their demonstrations, scales) -> its curve.
FoldTrainer = Callable[[list[int], list[Demonstration], dict[str, np.ndarray]], "FoldCurve"]
# A fold checked at every evaluation, (step, score or None before scoring): may raise to end the trial.
FoldCheck = Callable[[int, float | None], None]


class SearchError(ValueError):
    """The search cannot run on this data (too few demonstrations for the folds)."""


def folds(count: int, k: int, seed: int) -> list[list[int]]:
    """K seeded folds of demonstration indices, as even in size as they can be."""
    if count < k:
        raise SearchError(
            f"{k}-fold cross-validation needs at least {k} paired demonstrations, got {count} "
            f"(lower --folds, or train a fixed --recipe)"
        )
    order = np.random.default_rng(seed).permutation(count)
    return [sorted(order[i::k].tolist()) for i in range(k)]


def another_split(count: int, k: int, seed: int, first: list[list[int]]) -> list[list[int]] | None:
    """folds() for the next seed after `seed` whose partition differs from `first` (None if none of 20 does)."""
    seen = sorted(map(tuple, first))
    for offset in range(1, 21):
        split = folds(count, k, seed + offset)
        if sorted(map(tuple, split)) != seen:
            return split
    return None


def held_out_parts(demos: list[Demonstration], split: list[list[int]], names: list[str], grid: np.ndarray) -> FoldData:
    """Per fold: (held-out indices, their demonstrations, the training part's state scales)."""
    data = []
    for held in split:
        train_part = [d for i, d in enumerate(demos) if i not in held]
        data.append((held, [demos[i] for i in held], state_scales(train_part, names, grid)))
    return data


class FoldEnded(Exception):
    """A fold was told to stop: its trial was pruned or cancelled."""


@dataclass
class FoldCurve:
    """One fold's held-out scores at each evaluation step."""

    error: dict[int, float] = field(default_factory=dict)  # the transfer error the search minimises
    std_scale: dict[int, dict[str, float]] = field(default_factory=dict)  # evaluation.HeldOutScores.std_scale


# A fold trains once, on all its training part (its score is on the held-out demonstrations).
FOLD_ONLY = {"refit": False, "validation_fraction": 0.0}


def fold_config(*layers: dict[str, Any]) -> TrainConfig:
    """A trial's settings as its folds train them: `layers` in override order, then FOLD_ONLY."""
    return settings.build(TrainConfig, *layers, FOLD_ONLY)


class _FoldScoring(TrainingCallbacks):
    """A fold's training scored on its held-out demonstrations at every evaluation, into `curve`."""

    def __init__(
        self,
        config: TrainConfig,
        held_demos: list[Demonstration],
        scales: dict[str, np.ndarray],
        grid: np.ndarray,
        check: FoldCheck | None,
        ended: Callable[[], bool] | None,
    ) -> None:
        self.curve = FoldCurve()
        self._config, self._held_demos, self._scales, self._grid = config, held_demos, scales, grid
        self._check, self._ended = check, ended

    def on_model(self, step: int, model: CorrespondenceModel) -> None:
        if self._ended is not None and self._ended():
            raise FoldEnded
        if self._check is not None:
            self._check(step, None)
        scores = held_out_scores(model, self._held_demos, self._scales, self._config.eval_observations, self._grid)
        self.curve.error[step], self.curve.std_scale[step] = scores.error, scores.std_scale
        if self._check is not None:
            self._check(step, scores.error)


def fold_curve(
    demos: list[Demonstration],
    robots: RobotSet,
    config: TrainConfig,
    held: list[int],
    held_demos: list[Demonstration],
    scales: dict[str, np.ndarray],
    grid: np.ndarray,
    data_digest: str,
    check: FoldCheck | None = None,
    ended: Callable[[], bool] | None = None,
) -> FoldCurve:
    """Train on every demonstration but `held`; the held-out scores at each evaluation step.
    `check(step, score)` may raise to end the trial (a fold trained in the search's own process);
    `ended()` ends a worker's fold."""
    scoring = _FoldScoring(config, held_demos, scales, grid, check, ended)
    try:
        train(demos, robots, config, progress=False, data_digest=data_digest, callbacks=scoring, held_out=held)
    except FoldEnded:
        pass
    return scoring.curve


def fold_trainer(
    demos: list[Demonstration],
    robots: RobotSet,
    config: TrainConfig,
    grid: np.ndarray,
    data_digest: str,
    check: FoldCheck,
) -> FoldTrainer:
    """score_folds' `train_fold` for the folds trained in this process: each with `check` at every evaluation."""
    return lambda held, held_demos, scales: fold_curve(
        demos, robots, config, held, held_demos, scales, grid, data_digest, check
    )


def folds_std_scale(curves: list[FoldCurve], step: int, names: list[str]) -> dict[str, float]:
    """The std calibration the folds' held-out demonstrations ask for at `step`: each robot's factor
    (evaluation.held_out_scores), the geometric mean over the folds."""
    return {
        n: float(np.exp(np.mean([np.log(max(c.std_scale[step][n], 1e-12)) for c in curves])))
        for n in names
        if all(n in c.std_scale.get(step, {}) for c in curves)
    }


def score_folds(
    pool: FoldPool | None,
    config: TrainConfig,
    data: FoldData,
    trial: int,
    train_fold: FoldTrainer,
    scored: Callable[[list[FoldCurve]], None] = lambda curves: None,
    stopped: Callable[[], bool] = lambda: False,
) -> list[FoldCurve]:
    """One trial's fold curves: the first fold (every fold, without a pool) by `train_fold(...)` in this
    process, where it can end the trial by raising; the others in the pool's workers, sent at once.
    `scored(curves)` after each fold; once `stopped()`, the workers' folds are not waited for. Whatever
    happens, the workers' folds of this trial stop at their next evaluation."""
    pending = (
        [pool.submit(settings.record(config), held, scales, trial) for held, _, scales in data[1:]] if pool else []
    )
    curves: list[FoldCurve] = []
    try:
        for held, held_demos, scales in data[:1] if pool else data:
            curves.append(train_fold(held, held_demos, scales))
            scored(curves)
        for future in pending:
            if stopped():
                break
            curves.append(future.result())
            scored(curves)
    finally:
        if pool:
            pool.end_trial()
            for future in pending:
                future.exception()
    return curves
