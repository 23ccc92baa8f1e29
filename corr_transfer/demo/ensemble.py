"""The demo's goals for the average of its seeds' models (`corr-transfer demo --seeds`).

After every seed has trained and saved its models, each experiment's test tasks are transferred
by the average of those models (model/ensemble.py) and executed as the sections execute theirs,
and the goals are computed as the sections compute them.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from corr_transfer.demo.ceiling import demonstrated_runs
from corr_transfer.demo.goals import Goal, a_goals, b_goal, c_goals
from corr_transfer.demo.runner import DemoSettings, experiment_data, transfer_all
from corr_transfer.demo.transfers import transfer_mse
from corr_transfer.model.checkpoint import load_model
from corr_transfer.model.ensemble import ModelEnsemble
from corr_transfer.model.promp_baseline import JointProMP

ENSEMBLE_SECTIONS = ("A", "B", "C")  # the sections whose goals rest on a trained blend model


def _ensemble(folders: list[Path], name: str) -> ModelEnsemble:
    return ModelEnsemble([load_model(folder / name) for folder in folders])


def ensemble_goals(section: str, folders: list[Path], settings: DemoSettings) -> list[Goal]:
    """`section`'s goals for the average of the models the seeds' runs saved in `folders`."""
    if section not in ENSEMBLE_SECTIONS:
        raise ValueError(f"section '{section}' has no trained model to average (choose from {ENSEMBLE_SECTIONS})")
    exp, robots, train_demos, test_demos, tasks, folder = experiment_data(section, settings)
    if section == "A":
        mse = {
            method: transfer_mse(predictor, test_demos, robots)
            for method, predictor in (
                ("blend", _ensemble(folders, "A_blend.safetensors")),
                ("acnmp", _ensemble(folders, "A_acnmp.safetensors")),
                ("promp", JointProMP(robots).fit(train_demos)),
            )
        }
        return a_goals(*((m["base"], m["arm"]) for m in (mse["blend"], mse["acnmp"], mse["promp"])))
    model = _ensemble(folders, f"{section}_blend.safetensors")
    runs = transfer_all(exp, {"ensemble": model}, test_demos, tasks, settings)
    own = demonstrated_runs(exp, folder, test_demos, robots, settings.progress)  # cached by the seeds' runs
    goals = []
    for target in robots.names:
        outcomes = [r.outcome for r in runs if r.target == target]
        ceiling = [r.outcome for r in own if r.target == target]
        if section == "B":
            goals.append(b_goal(target, _mean(outcomes, "goal_error_m"), _mean(ceiling, "goal_error_m")))
        else:
            goals += c_goals(
                target,
                _mean(outcomes, "direction_error_deg"),
                _mean(outcomes, "goal_error_m"),
                _mean(ceiling, "direction_error_deg"),
                _mean(ceiling, "goal_error_m"),
            )
    return goals


def _mean(outcomes: list, key: str) -> float:
    return float(np.mean([getattr(o, key) for o in outcomes]))
