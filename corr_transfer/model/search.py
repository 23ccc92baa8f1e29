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

Over 400 lines because the search, its fold workers and its shared study are one algorithm: the workers
must train a fold exactly as the search's own process does.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing
import os
import socket
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, cast

import numpy as np
import optuna
import torch
from tqdm import tqdm

from corr_transfer import settings
from corr_transfer.data.demonstration import Demonstration
from corr_transfer.model.choices import DECODER_LAYERS, ENCODER_LAYERS
from corr_transfer.model.closed_form_mix import MARGIN, MixedHead
from corr_transfer.model.config import SearchConfig, TrainConfig
from corr_transfer.model.device import resolve_device
from corr_transfer.model.evaluation import held_out_scores, state_scales
from corr_transfer.model.presets import load_preset, preset_names
from corr_transfer.model.training import RUN_ONLY, STD_SCALE_RANGE, TrainResult, calibrated, train
from corr_transfer.progress import progress_bar
from corr_transfer.robots import RobotSet

if TYPE_CHECKING:
    from multiprocessing.sharedctypes import Synchronized

    from corr_transfer.model.correspondence import CorrespondenceModel

# Network shapes the search chooses between: the paper's, and a smaller one (a third of the cost).
NETWORKS = {
    "paper": (ENCODER_LAYERS, DECODER_LAYERS),
    "small": ((64, 64, 64, 16), (128, 128, 128)),
}
STEPS = (500, 1000, 2000, 4000, 6000)
BATCH_SIZES = (16, 32, 48, 64)
# The space searched, for docs/method.md and the search record: setting -> how it is drawn.
SPACE = {
    "steps": f"one of {list(STEPS)}",
    "network": "encoder and decoder sizes, one of " + ", ".join(NETWORKS),
    "batch_size": f"one of {list(BATCH_SIZES)}",
    "learning_rate": "log-uniform in [3e-4, 3e-3]",
    "lr_decay": "uniform in [0, 0.3]",
    "normalization": "state, task or centred",
    "mixup": "uniform in [0, 1]",
    "mixup_neighbours": "one of [0, 2, 4]",
    "mse_warmup": "a share of the steps, uniform in [0, 1]",
    "isolate_std": "true or false",
    "aggregation": "mean or weighted",
    "phase_features": "one of [0, 3]",
    "linear_paths": "one of [0, 8]",
    "acnmp_lambda": "log-uniform in [0.01, 10] (acnmp only)",
    "predictor": "network or head+network (blend and binary; the head, the GP and their mix are scored apart, first)",
}
PRESET_TRIALS = ("defaults", "paper", "experiment_a", "experiment_b", "experiment_c")
# The closed-form candidates, scored on the same folds before any network trains (seconds, not minutes),
# reported to on_trial as trials -1, -2 and -3. From the simplest predictor to the richest:
CLOSED_FORM = ("head", "gp", "mix")
SIMPLICITY = ("head", "gp", "mix", "head+network", "network")
# A richer predictor wins only if its cross-validated error is below the simpler one's by this share:
# three-fold scores on ten demonstrations move by far more than that between splits (fixed a priori,
# not chosen on any result).
RICHER_MARGIN = 0.2
NETWORK_PREDICTORS = ("network", "head+network")  # what the network trials choose between
CLOSED_FORM_RULE = (
    f"one by leave-one-out (the mix's weight: the even mix when the head and the GP score within {MARGIN:.0%} of "
    "each other, else the lower alone)"
)


def training_cost(config: TrainConfig) -> float:
    """A training's work, in multiply-adds of its layers over all steps (up to a constant): the presets
    run cheapest first, so that a short budget tries as many of them as it can."""
    layers = sum(a * b for sizes in (config.encoder_layers, config.decoder_layers) for a, b in zip(sizes, sizes[1:]))
    return float(config.steps * config.batch_size * layers)


class SearchError(ValueError):
    """The search cannot run on this data (too few demonstrations for the folds)."""


@dataclass
class SearchOutcome:
    config: TrainConfig  # the winner, as the refit trains it
    stop_at: int  # the evaluation step the refit stops at
    std_scale: dict[str, float] = field(default_factory=dict)  # the folds' std calibration at that step
    record: dict = field(default_factory=dict)  # every trial, the winner, the budget used


def _suggest(trial: optuna.Trial, fixed: dict[str, Any], method: str) -> dict[str, Any]:
    """Values for every searched setting the user did not fix."""
    values: dict[str, Any] = {}

    def pick(name: str, draw: Callable[[], Any]) -> None:
        if name not in fixed:
            values[name] = draw()

    pick("steps", lambda: trial.suggest_categorical("steps", STEPS))
    if method != "acnmp":  # acnmp decodes each robot's own latent: no head conditioning to be the residual of
        pick("predictor", lambda: trial.suggest_categorical("predictor", NETWORK_PREDICTORS))
    if "encoder_layers" not in fixed and "decoder_layers" not in fixed:
        encoder, decoder = NETWORKS[trial.suggest_categorical("network", tuple(NETWORKS))]
        values.update(encoder_layers=encoder, decoder_layers=decoder)
    pick("batch_size", lambda: trial.suggest_categorical("batch_size", BATCH_SIZES))
    pick("learning_rate", lambda: trial.suggest_float("learning_rate", 3e-4, 3e-3, log=True))
    pick("lr_decay", lambda: trial.suggest_float("lr_decay", 0.0, 0.3))
    pick("normalization", lambda: trial.suggest_categorical("normalization", ("state", "task", "centred")))
    pick("mixup", lambda: trial.suggest_float("mixup", 0.0, 1.0))
    pick("mixup_neighbours", lambda: trial.suggest_categorical("mixup_neighbours", (0, 2, 4)))
    if "mse_warmup" not in fixed:
        steps = values.get("steps", fixed.get("steps", TrainConfig().steps))
        values["mse_warmup"] = round(trial.suggest_float("warmup_share", 0.0, 1.0) * steps)
    pick("isolate_std", lambda: trial.suggest_categorical("isolate_std", (False, True)))
    pick("aggregation", lambda: trial.suggest_categorical("aggregation", ("mean", "weighted")))
    pick("phase_features", lambda: trial.suggest_categorical("phase_features", (0, 3)))
    pick("linear_paths", lambda: trial.suggest_categorical("linear_paths", (0, 8)))
    if method == "acnmp":
        pick("acnmp_lambda", lambda: trial.suggest_float("acnmp_lambda", 0.01, 10.0, log=True))
    return values


def _preset_params(values: dict[str, Any], fixed: dict[str, Any]) -> dict[str, Any]:
    """A preset as the trial parameters that reproduce it (for enqueue_trial), its values clamped into
    the space; the settings the user fixed are left to the user."""
    config = TrainConfig().model_copy(update={k: v for k, v in values.items() if k in TrainConfig.model_fields})
    params: dict[str, Any] = {
        "steps": min(STEPS, key=lambda s: abs(s - config.steps)),
        "batch_size": min(BATCH_SIZES, key=lambda b: abs(b - config.batch_size)),
        "learning_rate": float(np.clip(config.learning_rate, 3e-4, 3e-3)),
        "lr_decay": float(np.clip(config.lr_decay, 0.0, 0.3)),
        "normalization": config.normalization,
        "mixup": config.mixup,
        "mixup_neighbours": min((0, 2, 4), key=lambda k: abs(k - config.mixup_neighbours)),
        "warmup_share": min(1.0, config.mse_warmup / config.steps),
        "isolate_std": config.isolate_std,
        "aggregation": config.aggregation,
        "phase_features": 3 if config.phase_features else 0,
        "linear_paths": 8 if config.linear_paths else 0,
        "acnmp_lambda": float(np.clip(config.acnmp_lambda, 0.01, 10)),
        "predictor": config.predictor if config.predictor in NETWORK_PREDICTORS else "network",
    }
    network = [
        name
        for name, (enc, dec) in NETWORKS.items()
        if tuple(config.encoder_layers) == enc and tuple(config.decoder_layers) == dec
    ]
    if network:
        params["network"] = network[0]
    for name in fixed:
        params.pop(name, None)
    if "mse_warmup" in fixed:
        params.pop("warmup_share", None)
    return params


def folds(count: int, k: int, seed: int) -> list[list[int]]:
    """K seeded folds of demonstration indices, as even in size as they can be."""
    if count < k:
        raise SearchError(
            f"{k}-fold cross-validation needs at least {k} paired demonstrations, got {count} "
            f"(lower --folds, or train a fixed --recipe)"
        )
    order = np.random.default_rng(seed).permutation(count)
    return [sorted(order[i::k].tolist()) for i in range(k)]


def study_name(
    demos: list[Demonstration], robots: RobotSet, method: str, fixed: dict[str, Any], data_digest: str
) -> str:
    """A name that only the same data, robot set, method and fixed settings share."""
    key = json.dumps(
        {
            "data": data_digest or [d.task for d in demos],
            "robots": robots.to_dict(),
            "method": method,
            "fixed": {k: list(v) if isinstance(v, tuple) else v for k, v in sorted(fixed.items()) if k not in RUN_ONLY},
        },
        sort_keys=True,
        default=str,
    )
    return "corr_transfer-" + hashlib.sha256(key.encode()).hexdigest()[:16]


def _trial_record(trial: optuna.trial.FrozenTrial) -> dict[str, Any]:
    return {
        "number": trial.number,
        "state": trial.state.name,
        "params": trial.params,
        "score": trial.value,
        "preset": trial.user_attrs.get("preset"),
        "fold_scores": trial.user_attrs.get("fold_scores"),
        "best_step": trial.user_attrs.get("best_step"),
        "settings": trial.user_attrs.get("settings"),
        "seconds": trial.user_attrs.get("seconds"),
        "worker": trial.user_attrs.get("worker"),
        "std_scale": trial.user_attrs.get("std_scale"),
    }


def search_settings(
    demos: list[Demonstration],
    robots: RobotSet,
    search: SearchConfig | None = None,
    fixed: dict[str, Any] | None = None,
    progress: bool = True,
    data_digest: str = "",
    on_trial: Callable[[dict], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
) -> SearchOutcome:
    """Choose training settings by K-fold cross-validation over `demos` (module docstring).

    `fixed`: settings the user gave, kept as they are. `on_trial(status)` is called after every fold
    with {"trial", "trials", "fold", "folds", "score", "best"}. `should_stop()` is asked at every
    evaluation: True ends the running trial and the search (the trainer node's cancel).
    """
    search = search or SearchConfig()
    fixed = dict(fixed or {})
    base = settings.build(TrainConfig, fixed)  # checks the fixed settings before any work
    resolve_device(base.device)  # a device this machine lacks fails here, not in every trial
    splits = folds(len(demos), search.folds, base.seed)
    grid = np.linspace(0.0, 1.0, base.grid_size)
    names = robots.names
    fold_data = held_out_parts(demos, splits, names, grid)
    start = time.monotonic()
    stop = {"asked": False}
    fixed_predictor = fixed.get("predictor")
    closed = [k for k in CLOSED_FORM if fixed_predictor in (None, k)]
    candidates: dict[str, dict[str, Any]] = {}
    for number, kind in enumerate(closed, start=1):
        candidates[kind] = _closed_form_scores(kind, demos, robots, fixed, fold_data, grid, data_digest)
        if progress:  # a model at least this good exists from here on, whatever the budget does
            tqdm.write(
                f"search: {kind} scored {candidates[kind]['score']:.4g} by {len(fold_data)}-fold cross-validation "
                f"in {candidates[kind]['seconds']:.1f} s ({time.monotonic() - start:.1f} s into the search)",
                file=sys.stderr,
            )
        if on_trial is not None:
            on_trial(
                {
                    "trial": -number,
                    "trials": search.search_trials,
                    "fold": len(fold_data),
                    "folds": len(fold_data),
                    "score": candidates[kind]["score"],
                    "best": min(c["score"] for c in candidates.values()),
                }
            )
    loo = closed_form_loo(demos, robots, base.grid_size, closed)
    if loo is not None and progress:
        tqdm.write(
            "search: leave-one-out over the closed forms: "
            + ", ".join(f"{k} {v:.4g}" for k, v in loo["scores"].items())
            + f" (the mix's weight on the head {loo['weight']:g}; {loo['seconds']:.1f} s)",
            file=sys.stderr,
        )
    networks = fixed_predictor in (None, "network", "head+network")

    def trials_over() -> bool:
        """Past the budget, less the second split's time: what the trials it would re-score took."""
        spent = time.monotonic() - start
        done = sorted(
            (t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE), key=lambda t: (t.value, t.number)
        )
        finalists = done[: search.search_confirm] if _confirms(search, len(done)) else []
        return spent > search.search_budget - sum(t.user_attrs.get("seconds", 0.0) for t in finalists)

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    name = search.study_name or study_name(demos, robots, base.method, fixed, data_digest)
    study = _open_study(name, search.study_storage, base.seed)
    presets = sorted(
        (p for p in PRESET_TRIALS if p in preset_names()),
        key=lambda p: training_cost(settings.build(TrainConfig, load_preset(p), fixed)),
    )
    for preset in presets:
        study.enqueue_trial(
            _preset_params(load_preset(preset), fixed), user_attrs={"preset": preset}, skip_if_exists=True
        )
    bar = progress_bar(
        total=search.search_trials, desc=f"search {base.method}", disable=not progress, unit="trial", dynamic_ncols=True
    )

    def fold_status(trial: optuna.Trial, curves: list[FoldCurve], began: float) -> float:
        """Record the folds scored so far on the trial; report them; return the trial's score so far."""
        steps = sorted(set.intersection(*(set(c.error) for c in curves)))
        mean = {s: float(np.mean([c.error[s] for c in curves])) for s in steps}
        best_step = min(mean, key=mean.__getitem__)
        trial.set_user_attr("fold_scores", [min(c.error.values()) for c in curves])
        trial.set_user_attr("best_step", best_step)
        trial.set_user_attr("step_scores", {str(k): v for k, v in mean.items()})  # JSON keys: strings
        trial.set_user_attr("std_scale", folds_std_scale(curves, best_step, names))
        trial.set_user_attr("seconds", round(time.monotonic() - began, 1))
        best = _best_value(study)
        if on_trial is not None:
            on_trial(
                {
                    "trial": trial.number,
                    "trials": search.search_trials,
                    "fold": len(curves),
                    "folds": len(splits),
                    "score": mean[best_step],
                    "best": mean[best_step] if best is None else min(best, mean[best_step]),
                }
            )
        return mean[best_step]

    def objective(trial: optuna.Trial) -> float:
        began = time.monotonic()
        config = fold_config(fixed, _suggest(trial, fixed, base.method))
        trial.set_user_attr("settings", settings.changed(config))
        trial.set_user_attr("worker", f"{socket.gethostname()}:{os.getpid()}")

        def check(step: int, score: float | None = None) -> None:
            """At every evaluation of the folds trained here: cancel and budget."""
            if should_stop is not None and should_stop():
                stop["asked"] = True
                raise optuna.TrialPruned()
            if trials_over() and (_best_value(study) is not None or candidates):
                raise optuna.TrialPruned()  # over budget, and a completed trial (or a head) to fall back on

        scores: list[float] = []
        preset = trial.user_attrs.get("preset")  # a preset runs all its folds: the winner is never worse

        def scored(curves: list[FoldCurve]) -> None:
            """After each fold: the score so far, against earlier trials' after as many folds (pruning)."""
            scores.append(fold_status(trial, curves, began))
            if len(curves) < len(fold_data):
                trial.report(scores[-1], len(curves))
                if preset is None and trial.should_prune():
                    raise optuna.TrialPruned()

        score_folds(
            pool, config, fold_data, trial.number, fold_trainer(demos, robots, config, grid, data_digest, check), scored
        )
        return scores[-1]

    def after_trial(study: optuna.Study, trial: optuna.trial.FrozenTrial) -> None:
        bar.update(1)
        best = _best_value(study)
        if best is not None:
            bar.set_postfix(best=f"{best:.4g}")
        done = [t for t in study.trials if t.state.is_finished()]
        if stop["asked"] or len(done) >= search.search_trials or trials_over():
            study.stop()

    jobs = min(search.search_jobs, len(splits))
    pool = FoldPool(jobs - 1, demos, robots, data_digest) if jobs > 1 else None
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # every fold on one thread, here as in the workers: the same bits either way
    try:
        if networks:
            study.optimize(objective, n_trials=search.search_trials, callbacks=[after_trial], catch=(ValueError,))
        bar.close()
        if search.study_storage and networks:
            _wait_for_running(study, search.search_budget)
        complete = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE] if networks else []
        if not complete and not candidates:
            raise SearchError(
                "the settings search was cancelled before any trial completed"
                if stop["asked"]
                else "no trial of the settings search completed (raise --search-budget)"
            )
        ranked = sorted(complete, key=lambda t: (t.value, t.number))
        confirmation = None
        second = _another_split(len(demos), search.folds, base.seed, splits)
        if _confirms(search, len(ranked)) and not stop["asked"]:
            if second is not None:  # None: leave-one-out folds, of which every split is the same
                confirmation = _second_split(
                    ranked[: search.search_confirm],
                    second,
                    demos,
                    robots,
                    fixed,
                    grid,
                    data_digest,
                    pool,
                    lambda: _asked(stop, should_stop),
                    progress,
                    (lambda status: on_trial({**status, "trials": search.search_trials})) if on_trial else None,
                )
    finally:
        bar.close()
        torch.set_num_threads(threads)
        if pool:
            pool.close()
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
            for kind, entry in candidates.items():  # on both splits too, so that the scores compare
                again = _closed_form_scores(
                    kind, demos, robots, fixed, held_out_parts(demos, second, names, grid), grid, data_digest
                )
                entry["second"] = again["score"]
                entry["combined"] = (entry["score"] + again["score"]) / 2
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
        winner_record = {**_trial_record(winner), "predictor": config.predictor}
    record = {
        "study": name,
        "storage": search.study_storage or None,
        "folds": len(splits),
        "fold_members": [[demos[i].task for i in held] for held in splits],
        "budget_s": search.search_budget,
        "trial_limit": search.search_trials,
        "seconds": round(time.monotonic() - start, 1),
        "fixed": {k: list(v) if isinstance(v, tuple) else v for k, v in fixed.items()},
        "space": SPACE,
        "score": "cross-validated transfer MSE, each dimension in units of its spread over the "
        "training folds' demonstrations",
        "winner": winner_record,
        "closed_form": candidates,
        "choice": choice,
        "confirmation": confirmation,
        "cancelled": stop["asked"],
        "trials": [_trial_record(t) for t in study.trials if t.state.is_finished()],
    }
    # The chosen model's std scaled as its folds' held-out demonstrations ask. A closed-form head is also
    # calibrated inside (its own leave-one-out); this corrects what that misses, e.g. a GP's std on tasks
    # outside the training tasks.
    if chosen_kind in CLOSED_FORM:
        folds_scale = candidates[chosen_kind].get("std_scale", {})
    else:
        folds_scale = winner.user_attrs.get("std_scale", {}) if winner is not None else {}
    std_scale = {n: float(np.clip(v, *STD_SCALE_RANGE)) for n, v in folds_scale.items()} if config.calibrate_std else {}
    return SearchOutcome(config, stop_at, record=record, std_scale=std_scale)


def selection_text(record: dict, demos: int, stop_at: int) -> str:
    """What the search chose and by how much, in a sentence (the training summary's "selection")."""
    winner, confirmation, choice = record["winner"], record.get("confirmation"), record["choice"]
    chosen = choice["chosen"]
    others = ", ".join(f"{k} {v:.4g}" for k, v in sorted(choice["scores"].items(), key=lambda kv: kv[1]) if k != chosen)
    folds = f"{record['folds']}-fold cross-validation"
    if confirmation is not None:
        folds += f", the best {len(confirmation['trials'])} network trials and the closed-form heads on a second split"
    versus = (
        f"{chosen} scored {choice['scores'][chosen]:.4g} by {folds} (others: {others or 'none'}; "
        f"a richer predictor must be {RICHER_MARGIN:.0%} better)"
    )
    if loo := choice.get("loo"):
        kept = ", ".join(f"{k} {v:.4g}" for k, v in sorted(loo["scores"].items(), key=lambda kv: kv[1]))
        versus += f"; the closed forms by leave-one-out first ({kept}; the mix's weight {loo['weight']:g})"
    if chosen in CLOSED_FORM:
        return f"{versus}; fitted in closed form on all {demos} demonstrations"
    preset = f" (the preset '{winner['preset']}')" if winner.get("preset") else ""
    return (
        f"{versus}; the network of trial {winner['number']}{preset} of {len(record['trials'])}, refit on all "
        f"{demos} demonstrations to step {stop_at}"
    )


def choose_predictor(scores: dict[str, float]) -> str:
    """The simplest predictor (SIMPLICITY order) whose score is within RICHER_MARGIN of the lowest."""
    best = min(scores.values())
    return next(k for k in SIMPLICITY if k in scores and scores[k] <= best * (1.0 + RICHER_MARGIN))


def closed_form_loo(
    demos: list[Demonstration], robots: RobotSet, grid_size: int, closed: list[str]
) -> dict[str, Any] | None:
    """The closed forms' leave-one-demonstration-out scores and the mix's weight, from one mix fitted on every
    demonstration (model/closed_form_mix.py): its leave-one-out scores every weight, w = 1 being the head alone
    and w = 0 the GP alone, each part refitted without the demonstration it predicts, as a fold would. None
    when a user fixed the predictor or there are too few demonstrations to leave one out."""
    if set(closed) != set(CLOSED_FORM) or len(demos) < 3:
        return None
    began = time.monotonic()
    mix = MixedHead.fit(demos, robots, grid_size=grid_size)
    chosen = mix.selection
    return {
        "scores": {"head": chosen["head_loo"], "gp": chosen["gp_loo"], "mix": chosen["loo_error"]},
        "weight": mix.weight,
        "by_weight": chosen["loo"],
        "seconds": round(time.monotonic() - began, 1),
    }


def closed_form_choice(weight: float) -> str:
    """The closed form the margin rule considers: the one the mix's weight stands for (1 the head, 0 the GP)."""
    return {1.0: "head", 0.0: "gp"}.get(weight, "mix")


def _closed_form_scores(
    kind: str,
    demos: list[Demonstration],
    robots: RobotSet,
    fixed: dict[str, Any],
    fold_data: list[tuple[list[int], list[Demonstration], dict[str, np.ndarray]]],
    grid: np.ndarray,
    data_digest: str,
) -> dict[str, Any]:
    """A closed-form head's cross-validated score on `fold_data`'s folds, as a trial's is measured."""
    began = time.monotonic()
    config = fold_config(fixed, {"predictor": kind})
    curves = [
        fold_curve(demos, robots, config, held, held_demos, scales, grid, data_digest)
        for held, held_demos, scales in fold_data
    ]
    fold_scores = [c.error[0] for c in curves]
    return {
        "score": float(np.mean(fold_scores)),
        "fold_scores": fold_scores,
        "std_scale": folds_std_scale(curves, 0, robots.names),
        "seconds": round(time.monotonic() - began, 1),
    }


def folds_std_scale(curves: list[FoldCurve], step: int, names: list[str]) -> dict[str, float]:
    """The std calibration the folds' held-out demonstrations ask for at `step`: each robot's factor
    (evaluation.held_out_scores), the geometric mean over the folds."""
    return {
        n: float(np.exp(np.mean([np.log(max(c.std_scale[step][n], 1e-12)) for c in curves])))
        for n in names
        if all(n in c.std_scale.get(step, {}) for c in curves)
    }


# A fold trains once, on all its training part (its score is on the held-out demonstrations).
FOLD_ONLY = {"refit": False, "validation_fraction": 0.0}


def fold_config(*layers: dict[str, Any]) -> TrainConfig:
    """A trial's settings as its folds train them: `layers` in override order, then FOLD_ONLY."""
    return settings.build(TrainConfig, *layers, FOLD_ONLY)


def score_folds(
    pool: FoldPool | None,
    config: TrainConfig,
    data: list[tuple[list[int], list[Demonstration], dict[str, np.ndarray]]],
    trial: int,
    train_fold: Callable[[list[int], list[Demonstration], dict[str, np.ndarray]], FoldCurve],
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


def _confirms(search: SearchConfig, completed: int) -> bool:
    """Whether the best trials get a second split: at least two of them, and no more than a third of the
    trials' work (a short budget explores, presets first, instead of re-scoring its first few)."""
    return search.search_confirm >= 2 and completed >= 2 * search.search_confirm


def held_out_parts(
    demos: list[Demonstration], split: list[list[int]], names: list[str], grid: np.ndarray
) -> list[tuple[list[int], list[Demonstration], dict[str, np.ndarray]]]:
    """Per fold: (held-out indices, their demonstrations, the training part's state scales)."""
    data = []
    for held in split:
        train_part = [d for i, d in enumerate(demos) if i not in held]
        data.append((held, [demos[i] for i in held], state_scales(train_part, names, grid)))
    return data


def _another_split(count: int, k: int, seed: int, first: list[list[int]]) -> list[list[int]] | None:
    """folds() for the next seed after `seed` whose partition differs from `first` (None if none of 20 does)."""
    seen = sorted(map(tuple, first))
    for offset in range(1, 21):
        split = folds(count, k, seed + offset)
        if sorted(map(tuple, split)) != seen:
            return split
    return None


def _asked(stop: dict, should_stop: Callable[[], bool] | None) -> bool:
    """Whether the search was told to stop (remembered in `stop`, as the trials' check does)."""
    if not stop["asked"] and should_stop is not None and should_stop():
        stop["asked"] = True
    return stop["asked"]


def _second_split(
    finalists: list[optuna.trial.FrozenTrial],
    split: list[list[int]],
    demos: list[Demonstration],
    robots: RobotSet,
    fixed: dict[str, Any],
    grid: np.ndarray,
    data_digest: str,
    pool: FoldPool | None,
    stopped: Callable[[], bool],
    progress: bool,
    on_trial: Callable[[dict], None] | None = None,
) -> dict | None:
    """The finalists scored on a second fold split: per trial its first and second scores and, at the step
    where their mean is lowest, that mean ("combined"). None if fewer than two were scored (cancelled).
    `on_trial` hears of each finalist as search_settings' does of a trial, its score the combined one."""
    data = held_out_parts(demos, split, robots.names, grid)
    entries: list[dict[str, Any]] = []
    bar = progress_bar(total=len(finalists), desc="second split", disable=not progress, unit="trial")

    def check(step: int, score: float | None = None) -> None:
        if stopped():
            raise _FoldEnded  # fold_curve ends the fold there

    for trial in finalists:
        if stopped():
            break
        config = fold_config(trial.user_attrs["settings"], fixed)
        trainer = fold_trainer(demos, robots, config, grid, data_digest, check)
        curves = score_folds(pool, config, data, trial.number, trainer, stopped=stopped)
        if stopped():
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
        if on_trial is not None:
            best = min(e["combined"] for e in entries)
            on_trial(
                {
                    "trial": trial.number,
                    "fold": len(curves),
                    "folds": len(split),
                    "score": combined[best_step],
                    "best": best,
                }
            )
    bar.close()
    if len(entries) < 2:
        return None
    return {"fold_members": [[demos[i].task for i in held] for held in split], "trials": entries}


class _FoldEnded(Exception):
    """A worker's fold was told to stop: its trial was pruned or cancelled."""


@dataclass
class FoldCurve:
    """One fold's held-out scores at each evaluation step."""

    error: dict[int, float] = field(default_factory=dict)  # the transfer error the search minimises
    std_scale: dict[int, dict[str, float]] = field(default_factory=dict)  # evaluation.HeldOutScores.std_scale


def fold_trainer(
    demos: list[Demonstration],
    robots: RobotSet,
    config: TrainConfig,
    grid: np.ndarray,
    data_digest: str,
    check: Callable[[int, float | None], None],
) -> Callable[[list[int], list[Demonstration], dict[str, np.ndarray]], FoldCurve]:
    """score_folds' `train_fold` for the folds trained in this process: each with `check` at every evaluation."""
    return lambda held, held_demos, scales: fold_curve(
        demos, robots, config, held, held_demos, scales, grid, data_digest, check
    )


def fold_curve(
    demos: list[Demonstration],
    robots: RobotSet,
    config: TrainConfig,
    held: list[int],
    held_demos: list[Demonstration],
    scales: dict[str, np.ndarray],
    grid: np.ndarray,
    data_digest: str,
    check: Callable[[int, float | None], None] | None = None,
    ended: Callable[[], bool] | None = None,
) -> FoldCurve:
    """Train on every demonstration but `held`; the held-out scores at each evaluation step.
    `check(step, score)` may raise to end the trial (a fold trained in the search's own process);
    `ended()` ends a worker's fold."""
    curve = FoldCurve()

    def score(step: int, model: CorrespondenceModel) -> None:
        if ended is not None and ended():
            raise _FoldEnded
        if check is not None:
            check(step, None)
        scores = held_out_scores(model, held_demos, scales, config.eval_observations, grid)
        curve.error[step], curve.std_scale[step] = scores.error, scores.std_scale
        if check is not None:
            check(step, scores.error)

    try:
        train(demos, robots, config, progress=False, data_digest=data_digest, on_eval=score, held_out=held)
    except _FoldEnded:
        pass
    return curve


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


def _open_study(name: str, storage: str, seed: int) -> optuna.Study:
    """The named study, created or joined. Two processes creating one new SQLite storage at the same moment
    can both try to write its schema, and one fails: it then joins what the other made."""
    for attempt in range(5):
        try:
            return optuna.create_study(
                study_name=name,
                storage=storage or None,
                load_if_exists=True,
                direction="minimize",
                sampler=optuna.samplers.TPESampler(seed=seed, n_startup_trials=len(PRESET_TRIALS) + 3),
                pruner=optuna.pruners.MedianPruner(n_startup_trials=3, n_warmup_steps=0),
            )
        except Exception:
            if not storage or attempt == 4:
                raise
            time.sleep(0.5 + attempt)
    raise AssertionError("unreachable")


def _best_value(study: optuna.Study) -> float | None:
    done = optuna.trial.TrialState.COMPLETE
    values = [float(t.value) for t in study.trials if t.state == done and t.value is not None]
    return min(values) if values else None


def _wait_for_running(study: optuna.Study, budget: float) -> None:
    """With a shared study, wait until the other processes' trials have finished, so every process
    refits the same winner; a process that died leaves its trial RUNNING, so the wait is bounded."""
    deadline = time.monotonic() + max(60.0, budget)
    while time.monotonic() < deadline:
        if not study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.RUNNING,)):
            return
        time.sleep(1.0)


def search_and_train(
    demos: list[Demonstration],
    robots: RobotSet,
    search: SearchConfig | None = None,
    fixed: dict[str, Any] | None = None,
    progress: bool = True,
    data_digest: str = "",
    on_trial: Callable[[dict], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
    **train_options: Any,
) -> TrainResult:
    """search_settings, then the winner trained on every demonstration up to its chosen step.

    `train_options` go to train() for the refit (checkpoint, resume, on_step, on_eval). The search
    record is in the result's summary (and so in the model file's metadata) under "search".
    """
    outcome = search_settings(demos, robots, search, fixed, progress, data_digest, on_trial, should_stop)
    result = train(
        demos,
        robots,
        outcome.config,
        progress=progress,
        data_digest=data_digest,
        stop_at=outcome.stop_at,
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
