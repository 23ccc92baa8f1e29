"""The search's Optuna study: its name, opening or joining it, the presets queued as its first trials,
and its trials as the search record lists them."""

from __future__ import annotations

import hashlib
import json
import time
from typing import Any

import optuna

from corr_transfer import settings
from corr_transfer.data.demonstration import Demonstration
from corr_transfer.model.config import TrainConfig
from corr_transfer.model.presets import load_preset, preset_names
from corr_transfer.model.search_space import PRESET_TRIALS, preset_params, training_cost
from corr_transfer.model.training import RUN_ONLY
from corr_transfer.robots import RobotSet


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


def trial_record(trial: optuna.trial.FrozenTrial) -> dict[str, Any]:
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


def open_study(name: str, storage: str, seed: int) -> optuna.Study:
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


def best_value(study: optuna.Study) -> float | None:
    done = optuna.trial.TrialState.COMPLETE
    values = [float(t.value) for t in study.trials if t.state == done and t.value is not None]
    return min(values) if values else None


def wait_for_running(study: optuna.Study, budget: float) -> None:
    """With a shared study, wait until the other processes' trials have finished, so every process
    refits the same winner; a process that died leaves its trial RUNNING, so the wait is bounded."""
    deadline = time.monotonic() + max(60.0, budget)
    while time.monotonic() < deadline:
        if not study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.RUNNING,)):
            return
        time.sleep(1.0)


def enqueue_presets(study: optuna.Study, fixed: dict[str, Any]) -> None:
    """The presets as the study's first trials, cheapest first (a preset already in the study is not queued again)."""
    presets = sorted(
        (p for p in PRESET_TRIALS if p in preset_names()),
        key=lambda p: training_cost(settings.build(TrainConfig, load_preset(p), fixed)),
    )
    for preset in presets:
        study.enqueue_trial(
            preset_params(load_preset(preset), fixed), user_attrs={"preset": preset}, skip_if_exists=True
        )
