"""`--recipe auto`: training settings chosen by cross-validation over the training demonstrations.

Each trial is one set of settings, scored by K-fold cross-validation over whole demonstrations:
train on K-1 folds, transfer every source robot's observations of each held-out demonstration to
the other robots, and measure the squared error in units of each dimension's spread over the
training demonstrations (a unit that does not depend on the trial's normalisation, so that trials
with different normalisations compare). The trial's score is the lowest, over evaluation steps,
of that error averaged over the folds; the step it falls at is the step the refit stops at.

Optuna's TPE sampler proposes settings; the presets under config/train/ are its first trials (the
cheapest first) and are never pruned, so the winner is never worse on this score than the best
preset that fitted in the budget. Pruning is by whole folds: any other trial whose score after its
first k folds is worse than the median of earlier trials' after k folds ends there. (Pruning within
a fold, by the error at each training step, ended slow starters such as a long squared-error
warm-up at their first evaluation, before their error meant much.)

The lowest of many noisy scores is biased low (the winner's curse): with ten demonstrations a trial
can win by the luck of its folds. So the best `search_confirm` trials are scored again on a second
fold split, seeded apart from the first, and the winner is the best on the mean of both splits
(its step too), once at least twice as many trials have completed (re-scoring costs no more than a
third of the trials' work). The trials leave that second split its time: from then on they stop
once the budget left would not cover the finalists' own durations. Then the winning settings train
once on all demonstrations up to the chosen step.

Before any network trains, the closed forms (the linear-Gaussian head, the GP and their mix,
model/closed_form_mix.py) are scored on the same folds. Three folds of ten demonstrations can put a
far worse head within the margin of the GP, so one closed form goes on to the choice: the one that
leave-one-demonstration-out picks (cheap in closed form), by the mix's weight. The chosen predictor
is the simplest within RICHER_MARGIN of the lowest cross-validated score.

Settings the user gave (flags, --set, --config) are fixed, not searched. A trial's folds after the
first train in `search_jobs - 1` worker processes beside it, each on one thread, so the scores do
not depend on how many there are. Deterministic for a seed when the trial limit, not the time
budget, ends the search (and, with a shared study, when one process runs it).


The parts, one idea each: search_space.py (the space, as data), folds.py (the folds and a trial's scores
on them), fold_pool.py (the worker processes), predictor_choice.py (the closed forms and the choice of
predictor) and search_study.py (the Optuna study); the Search class here runs them in order.
"""

from __future__ import annotations

import os
import socket
import sys
import time
from dataclasses import dataclass, field
from typing import Any, cast

import numpy as np
import optuna
import torch
from tqdm import tqdm

from corr_transfer import settings
from corr_transfer.data.demonstration import Demonstration
from corr_transfer.model.callbacks import NO_CALLBACKS, TrainingCallbacks
from corr_transfer.model.config import SearchConfig, TrainConfig
from corr_transfer.model.confirmation import closed_forms_again, confirms, second_split
from corr_transfer.model.device import resolve_device
from corr_transfer.model.fold_pool import FoldPool
from corr_transfer.model.folds import (
    FoldCurve,
    SearchError,
    another_split,
    fold_config,
    fold_trainer,
    folds,
    folds_std_scale,
    held_out_parts,
    score_folds,
)
from corr_transfer.model.folds import fold_curve as fold_curve  # re-exported, as PRESET_TRIALS, for benchmarks
from corr_transfer.model.predictor_choice import (
    CLOSED_FORM,
    CLOSED_FORM_RULE,
    RICHER_MARGIN,
    SIMPLICITY,
    _closed_form_scores,
    choose_predictor,
    closed_form_choice,
    closed_form_loo,
    selection_text,
)
from corr_transfer.model.search_space import PRESET_TRIALS as PRESET_TRIALS
from corr_transfer.model.search_space import SPACE, suggest
from corr_transfer.model.search_study import (
    best_value,
    enqueue_presets,
    open_study,
    study_name,
    trial_record,
    wait_for_running,
)
from corr_transfer.model.std_calibration import STD_SCALE_RANGE, calibrated
from corr_transfer.model.training import TrainResult, train
from corr_transfer.progress import progress_bar
from corr_transfer.robots import RobotSet


@dataclass
class SearchOutcome:
    config: TrainConfig  # the winner, as the refit trains it
    stop_at: int  # the evaluation step the refit stops at
    std_scale: dict[str, float] = field(default_factory=dict)  # the folds' std calibration at that step
    record: dict = field(default_factory=dict)  # every trial, the winner, the budget used


class Search:
    """One settings search over `demos` (module docstring): Search(...).run(), once.

    `fixed`: settings the user gave, kept as they are. `callbacks.on_trial(status)` is called after every
    fold with {"trial", "trials", "fold", "folds", "score", "best"}; `callbacks.should_stop()` is asked at
    every evaluation: True ends the running trial and the search (the trainer node's cancel).
    """

    def __init__(
        self,
        demos: list[Demonstration],
        robots: RobotSet,
        search: SearchConfig | None = None,
        fixed: dict[str, Any] | None = None,
        progress: bool = True,
        data_digest: str = "",
        callbacks: TrainingCallbacks | None = None,
    ) -> None:
        self.demos, self.robots, self.progress, self.data_digest = demos, robots, progress, data_digest
        self.search = search or SearchConfig()
        self.fixed = dict(fixed or {})
        self.callbacks = callbacks or NO_CALLBACKS
        self.base = settings.build(TrainConfig, self.fixed)  # checks the fixed settings before any work
        resolve_device(self.base.device)  # a device this machine lacks fails here, not in every trial
        self.splits = folds(len(demos), self.search.folds, self.base.seed)
        self.grid = np.linspace(0.0, 1.0, self.base.grid_size)
        self.fold_data = held_out_parts(demos, self.splits, robots.names, self.grid)
        self.cancelled = False  # should_stop() said so: remembered, the search ends
        self.candidates: dict[str, dict[str, Any]] = {}  # the closed forms' cross-validated scores
        self.start = time.monotonic()
        self.study: optuna.Study
        self.pool: FoldPool | None = None

    def run(self) -> SearchOutcome:
        search, fixed = self.search, self.fixed
        self.start = time.monotonic()
        closed = [k for k in CLOSED_FORM if fixed.get("predictor") in (None, k)]
        self._score_closed_forms(closed)
        loo = closed_form_loo(self.demos, self.robots, self.base.grid_size, closed)
        if loo is not None and self.progress:
            tqdm.write(
                "search: leave-one-out over the closed forms: "
                + ", ".join(f"{k} {v:.4g}" for k, v in loo["scores"].items())
                + f" (the mix's weight on the head {loo['weight']:g}; {loo['seconds']:.1f} s)",
                file=sys.stderr,
            )
        networks = fixed.get("predictor") in (None, "network", "head+network")
        optuna.logging.set_verbosity(optuna.logging.WARNING)
        name = search.study_name or study_name(self.demos, self.robots, self.base.method, fixed, self.data_digest)
        self.study = open_study(name, search.study_storage, self.base.seed)
        enqueue_presets(self.study, fixed)
        self.bar = progress_bar(
            total=search.search_trials,
            desc=f"search {self.base.method}",
            disable=not self.progress,
            unit="trial",
            dynamic_ncols=True,
        )
        jobs = min(search.search_jobs, len(self.splits))
        self.pool = FoldPool(jobs - 1, self.demos, self.robots, self.data_digest) if jobs > 1 else None
        threads = torch.get_num_threads()
        torch.set_num_threads(1)  # every fold on one thread, here as in the workers: the same bits either way
        try:
            ranked = self._network_trials(networks)
            confirmation, second = None, another_split(len(self.demos), search.folds, self.base.seed, self.splits)
            if confirms(search, len(ranked)) and not self.cancelled:
                if second is not None:  # None: leave-one-out folds, of which every split is the same
                    confirmation = second_split(self, ranked[: search.search_confirm], second)
        finally:
            self.bar.close()
            torch.set_num_threads(threads)
            if self.pool:
                self.pool.close()
        return self._outcome(name, closed, loo, ranked, confirmation, second)

    def _score_closed_forms(self, closed: list[str]) -> None:
        """The closed forms' scores on the folds, reported as trials -1, -2 and -3."""
        for number, kind in enumerate(closed, start=1):
            self.candidates[kind] = entry = _closed_form_scores(
                kind, self.demos, self.robots, self.fixed, self.fold_data, self.grid, self.data_digest
            )
            if self.progress:  # a model at least this good exists from here on, whatever the budget does
                tqdm.write(
                    f"search: {kind} scored {entry['score']:.4g} by {len(self.fold_data)}-fold cross-validation "
                    f"in {entry['seconds']:.1f} s ({time.monotonic() - self.start:.1f} s into the search)",
                    file=sys.stderr,
                )
            self.callbacks.on_trial(
                {
                    "trial": -number,
                    "trials": self.search.search_trials,
                    "fold": len(self.fold_data),
                    "folds": len(self.fold_data),
                    "score": entry["score"],
                    "best": min(c["score"] for c in self.candidates.values()),
                }
            )

    def _network_trials(self, networks: bool) -> list[optuna.trial.FrozenTrial]:
        """The network trials, best first (none when the user fixed a closed form)."""
        search, study = self.search, self.study
        if networks:
            study.optimize(
                self._objective, n_trials=search.search_trials, callbacks=[self._after_trial], catch=(ValueError,)
            )
        self.bar.close()
        if search.study_storage and networks:
            wait_for_running(study, search.search_budget)
        complete = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE] if networks else []
        if not complete and not self.candidates:
            raise SearchError(
                "the settings search was cancelled before any trial completed"
                if self.cancelled
                else "no trial of the settings search completed (raise --search-budget)"
            )
        return sorted(complete, key=lambda t: (t.value, t.number))

    def stopped(self) -> bool:
        """Whether the search was told to stop (remembered, as the trials' check does)."""
        if not self.cancelled and self.callbacks.should_stop():
            self.cancelled = True
        return self.cancelled

    def _trials_over(self) -> bool:
        """Past the budget, less the second split's time: what the trials it would re-score took."""
        spent = time.monotonic() - self.start
        done = sorted(
            (t for t in self.study.trials if t.state == optuna.trial.TrialState.COMPLETE),
            key=lambda t: (t.value, t.number),
        )
        finalists = done[: self.search.search_confirm] if confirms(self.search, len(done)) else []
        return spent > self.search.search_budget - sum(t.user_attrs.get("seconds", 0.0) for t in finalists)

    def _fold_status(self, trial: optuna.Trial, curves: list[FoldCurve], began: float) -> float:
        """Record the folds scored so far on the trial; report them; return the trial's score so far."""
        steps = sorted(set.intersection(*(set(c.error) for c in curves)))
        mean = {s: float(np.mean([c.error[s] for c in curves])) for s in steps}
        best_step = min(mean, key=mean.__getitem__)
        trial.set_user_attr("fold_scores", [min(c.error.values()) for c in curves])
        trial.set_user_attr("best_step", best_step)
        trial.set_user_attr("step_scores", {str(k): v for k, v in mean.items()})  # JSON keys: strings
        trial.set_user_attr("std_scale", folds_std_scale(curves, best_step, self.robots.names))
        trial.set_user_attr("seconds", round(time.monotonic() - began, 1))
        best = best_value(self.study)
        self.callbacks.on_trial(
            {
                "trial": trial.number,
                "trials": self.search.search_trials,
                "fold": len(curves),
                "folds": len(self.splits),
                "score": mean[best_step],
                "best": mean[best_step] if best is None else min(best, mean[best_step]),
            }
        )
        return mean[best_step]

    def _objective(self, trial: optuna.Trial) -> float:
        began = time.monotonic()
        config = fold_config(self.fixed, suggest(trial, self.fixed, self.base.method))
        trial.set_user_attr("settings", settings.changed(config))
        trial.set_user_attr("worker", f"{socket.gethostname()}:{os.getpid()}")

        def check(step: int, score: float | None = None) -> None:
            """At every evaluation of the folds trained here: cancel and budget."""
            if self.callbacks.should_stop():
                self.cancelled = True
                raise optuna.TrialPruned()
            if self._trials_over() and (best_value(self.study) is not None or self.candidates):
                raise optuna.TrialPruned()  # over budget, and a completed trial (or a head) to fall back on

        scores: list[float] = []
        preset = trial.user_attrs.get("preset")  # a preset runs all its folds: the winner is never worse

        def scored(curves: list[FoldCurve]) -> None:
            """After each fold: the score so far, against earlier trials' after as many folds (pruning)."""
            scores.append(self._fold_status(trial, curves, began))
            if len(curves) < len(self.fold_data):
                trial.report(scores[-1], len(curves))
                if preset is None and trial.should_prune():
                    raise optuna.TrialPruned()

        trainer = fold_trainer(self.demos, self.robots, config, self.grid, self.data_digest, check)
        score_folds(self.pool, config, self.fold_data, trial.number, trainer, scored)
        return scores[-1]

    def _after_trial(self, study: optuna.Study, trial: optuna.trial.FrozenTrial) -> None:
        self.bar.update(1)
        best = best_value(study)
        if best is not None:
            self.bar.set_postfix(best=f"{best:.4g}")
        done = [t for t in study.trials if t.state.is_finished()]
        if self.cancelled or len(done) >= self.search.search_trials or self._trials_over():
            study.stop()

    def _outcome(
        self,
        name: str,
        closed: list[str],
        loo: dict[str, Any] | None,
        ranked: list[optuna.trial.FrozenTrial],
        confirmation: dict | None,
        second: list[list[int]] | None,
    ) -> SearchOutcome:
        """The winner among the network trials, the closed form the margin rule sees, the choice between
        them, and the search record."""
        demos, fixed, search, candidates = self.demos, self.fixed, self.search, self.candidates
        network_score, winner, stop_at = None, None, 0
        if ranked:
            winner, stop_at = ranked[0], int(ranked[0].user_attrs["best_step"])
            network_score = float(cast(float, winner.value))
            if confirmation is not None:
                chosen = min(confirmation["trials"], key=lambda e: (e["combined"], e["number"]))
                confirmation["winner"] = chosen["number"]
                winner, stop_at = next(t for t in ranked if t.number == chosen["number"]), chosen["best_step"]
                network_score = float(chosen["combined"])
                assert second is not None  # a confirmation ran on it
                closed_forms_again(self, second)
        scores = {kind: entry.get("combined", entry["score"]) for kind, entry in candidates.items()}
        if winner is not None and network_score is not None:
            scores[fold_config(winner.user_attrs["settings"], fixed).predictor] = network_score
        rule = f"the simplest of {' < '.join(SIMPLICITY)} within {RICHER_MARGIN:.0%} of the lowest score"
        considered = scores
        if loo is not None:
            # One closed form goes on to the margin rule, chosen by leave-one-out (module docstring).
            kept = closed_form_choice(loo["weight"])
            considered = {k: v for k, v in scores.items() if k not in CLOSED_FORM or k == kept}
            rule = f"of the closed forms the {CLOSED_FORM_RULE}; then {rule}"
        chosen_kind = choose_predictor(considered)
        choice = {"scores": scores, "chosen": chosen_kind, "rule": rule}
        if loo is not None:
            choice["loo"] = loo
        if chosen_kind in CLOSED_FORM:
            config = fold_config(fixed, {"predictor": chosen_kind})
            winner_record = {
                "number": -(closed.index(chosen_kind) + 1),
                "state": "COMPLETE",
                "params": {},
                "score": scores[chosen_kind],
                "preset": None,
                "best_step": 0,
                "settings": {"predictor": chosen_kind},
                "predictor": chosen_kind,
            }
            stop_at = 0
        else:
            assert winner is not None
            config = fold_config(winner.user_attrs["settings"], fixed)
            winner_record = {**trial_record(winner), "predictor": config.predictor}
        record = {
            "study": name,
            "storage": search.study_storage or None,
            "folds": len(self.splits),
            "fold_members": [[demos[i].task for i in held] for held in self.splits],
            "budget_s": search.search_budget,
            "trial_limit": search.search_trials,
            "seconds": round(time.monotonic() - self.start, 1),
            "fixed": {k: list(v) if isinstance(v, tuple) else v for k, v in fixed.items()},
            "space": SPACE,
            "score": "cross-validated transfer MSE, each dimension in units of its spread over the "
            "training folds' demonstrations",
            "winner": winner_record,
            "closed_form": candidates,
            "choice": choice,
            "confirmation": confirmation,
            "cancelled": self.cancelled,
            "trials": [trial_record(t) for t in self.study.trials if t.state.is_finished()],
        }
        # A network's std scaled as its folds' held-out demonstrations ask. A closed form keeps the std its own
        # leave-one-out gives: a factor from about three held-out demonstrations per fold, observed at other
        # phases, is noise at its size (CHANGELOG 2026-12-25), so it is recorded but not applied.
        folds_scale = {} if chosen_kind in CLOSED_FORM or winner is None else winner.user_attrs.get("std_scale", {})
        std_scale = (
            {n: float(np.clip(v, *STD_SCALE_RANGE)) for n, v in folds_scale.items()} if config.calibrate_std else {}
        )
        return SearchOutcome(config, stop_at, record=record, std_scale=std_scale)


def search_and_train(
    demos: list[Demonstration],
    robots: RobotSet,
    search: SearchConfig | None = None,
    fixed: dict[str, Any] | None = None,
    progress: bool = True,
    data_digest: str = "",
    callbacks: TrainingCallbacks | None = None,
    **train_options: Any,
) -> TrainResult:
    """The Search, then the winner trained on every demonstration up to its chosen step.

    `callbacks` hear of the search and of the refit; `train_options` go to train() for the refit
    (checkpoint, resume). The search record is in the result's summary (and so in the model file's
    metadata) under "search".
    """
    outcome = Search(demos, robots, search, fixed, progress, data_digest, callbacks).run()
    result = train(
        demos,
        robots,
        outcome.config,
        progress=progress,
        data_digest=data_digest,
        stop_at=outcome.stop_at,
        callbacks=callbacks,
        **train_options,
    )
    result.summary["selection"] = selection_text(outcome.record, len(demos), outcome.stop_at)
    choice = outcome.record["choice"]
    score = choice["scores"][choice["chosen"]]
    result.summary["kept_step"] = outcome.stop_at
    result.summary["held_out_error"] = score
    result.summary["search"] = outcome.record
    result.summary["std_scale"] = outcome.std_scale or None
    calibrated(result.model, outcome.std_scale)
    result.model.info = result.summary
    return result
