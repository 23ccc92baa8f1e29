"""The winner's curse, answered: the best trials scored again on a second fold split, seeded apart from
the first, and the closed forms with them, so that the winner is the best on the mean of both splits."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
import optuna

from corr_transfer.model.config import SearchConfig
from corr_transfer.model.folds import FoldEnded, fold_config, fold_trainer, held_out_parts, score_folds
from corr_transfer.model.predictor_choice import _closed_form_scores
from corr_transfer.progress import progress_bar

if TYPE_CHECKING:
    from corr_transfer.model.search import Search


def confirms(config: SearchConfig, completed: int) -> bool:
    """Whether the best trials get a second split: at least two of them, and no more than a third of the
    trials' work (a short budget explores, presets first, instead of re-scoring its first few)."""
    return config.search_confirm >= 2 and completed >= 2 * config.search_confirm


def second_split(search: Search, finalists: list[optuna.trial.FrozenTrial], split: list[list[int]]) -> dict | None:
    """The finalists scored on a second fold split: per trial its first and second scores and, at the step
    where their mean is lowest, that mean ("combined"). None if fewer than two were scored (cancelled).
    on_trial hears of each finalist as of a trial, its score the combined one."""
    data = held_out_parts(search.demos, split, search.robots.names, search.grid)
    entries: list[dict[str, Any]] = []
    bar = progress_bar(total=len(finalists), desc="second split", disable=not search.progress, unit="trial")

    def check(step: int, score: float | None = None) -> None:
        if search.stopped():
            raise FoldEnded  # fold_curve ends the fold there

    for trial in finalists:
        if search.stopped():
            break
        config = fold_config(trial.user_attrs["settings"], search.fixed)
        trainer = fold_trainer(search.demos, search.robots, config, search.grid, search.data_digest, check)
        curves = score_folds(search.pool, config, data, trial.number, trainer, stopped=search.stopped)
        if search.stopped():
            break
        # A trial from a study an older version ran has no step scores: its score at its own step.
        kept = trial.user_attrs.get("step_scores") or {str(trial.user_attrs["best_step"]): trial.value}
        first = {int(k): float(v) for k, v in kept.items()}
        steps = sorted(set(first).intersection(*(set(c.error) for c in curves)))
        if not steps:
            continue
        again = {s: float(np.mean([c.error[s] for c in curves])) for s in steps}
        combined = {s: (first[s] + again[s]) / 2 for s in steps}
        best_step = min(combined, key=combined.__getitem__)
        entries.append(
            {
                "number": trial.number,
                "first": trial.value,
                "second": min(again.values()),
                "combined": combined[best_step],
                "best_step": best_step,
            }
        )
        bar.update(1)
        search.callbacks.on_trial(
            {
                "trial": trial.number,
                "fold": len(curves),
                "folds": len(split),
                "score": combined[best_step],
                "best": min(e["combined"] for e in entries),
                "trials": search.search.search_trials,
            }
        )
    bar.close()
    if len(entries) < 2:
        return None
    return {"fold_members": [[search.demos[i].task for i in held] for held in split], "trials": entries}


def closed_forms_again(search: Search, second: list[list[int]]) -> None:
    """The closed forms' scores on the second split too, so that they compare with the finalists' means:
    each candidate's "second" and "combined" (the mean of both splits)."""
    demos, robots = search.demos, search.robots
    for kind, entry in search.candidates.items():
        again = _closed_form_scores(
            kind,
            demos,
            robots,
            search.fixed,
            held_out_parts(demos, second, robots.names, search.grid),
            search.grid,
            search.data_digest,
        )
        entry["second"] = again["score"]
        entry["combined"] = (entry["score"] + again["score"]) / 2
