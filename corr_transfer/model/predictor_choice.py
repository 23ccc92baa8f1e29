"""The choice of predictor, and its sentence in the training summary: the closed forms (the linear-Gaussian
head, the GP and their mix) scored on the search's folds, one of them kept by leave-one-demonstration-out,
and the simplest predictor within RICHER_MARGIN of the lowest cross-validated score (model/search.py)."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from corr_transfer.data.demonstration import Demonstration
from corr_transfer.model.closed_form_mix import MARGIN, MixedHead
from corr_transfer.model.folds import fold_config, fold_curve, folds_std_scale
from corr_transfer.robots import RobotSet

# The closed-form candidates, scored on the same folds before any network trains (seconds, not minutes),
# reported to on_trial as trials -1, -2 and -3. From the simplest predictor to the richest:
CLOSED_FORM = ("head", "gp", "mix")
SIMPLICITY = ("head", "gp", "mix", "head+network", "network")
# A richer predictor wins only if its cross-validated error is below the simpler one's by this share:
# three-fold scores on ten demonstrations move by far more than that between splits (fixed a priori,
# not chosen on any result).
RICHER_MARGIN = 0.2
CLOSED_FORM_RULE = (
    f"one by leave-one-out (the mix's weight: the even mix when the head and the GP score within {MARGIN:.0%} of "
    "each other, else the lower alone)"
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
