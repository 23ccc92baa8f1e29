"""Leave-one-out transfer accuracy of a training regime, beside the closed-form predictors and the mean demonstration.

The demo scores experiment A on its 2 test configurations and the ACNMP experiment-4 data (real
data from another group) on its 1 test task, so a training regime chosen on them can be chosen
for them. This leaves each task out in turn, trains on all the others, transfers to the task left
out and prints the error, for `corr-transfer train --recipe auto` (its search run inside each fold, on
the fold's training tasks only, within --search-budget) and each named preset of config/train/ (the
paper's settings, the project's defaults, experiment A's), side by side in one run:

    python benchmarks/bench_leave_one_out.py --data acnmp4 --regimes auto # auto alone: 13 folds, about 15 min
    python benchmarks/bench_leave_one_out.py --data acnmp4 --seeds 0      # 13 folds, about 40 min
    python benchmarks/bench_leave_one_out.py --data A --seeds 0           # 8 folds, about 15 min
    python benchmarks/bench_leave_one_out.py --data acnmp4 --quick        # no training: seconds

Beside the trained regimes, every fold fits the predictors that need no training, each choosing
its own hyperparameters by leave-one-out inside the fold's training demonstrations: the
linear-Gaussian head (model/linear_gaussian.py, when present), the GP (model/gp_regression.py),
the ridge regression of model/baselines.py, and the joint ProMP (tuned; also at its former fixed
noise 1e-3 and ridge 1e-4, to show what the tuning changes).

acnmp4: 3-DOF -> 4-DOF on the test protocol's 11 observation steps, with `corr-transfer train`'s
held-out selection (12 training tasks per fold). A: both directions on the paper's 4 phases, every
demonstration trained on, as the demo does (7 per fold). Errors are mean squared, in rad^2 (joints)
and the base's mixed units (x, y in m, yaw in rad), as the demo's tables.
"""

from __future__ import annotations

import machine_load  # noqa: F401  (prints the load average at start and end)
import pinned  # noqa: F401  (first: the CPU kernels are pinned before numpy and torch load)

# isort: split
import argparse
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from corr_transfer import settings
from corr_transfer.data import external
from corr_transfer.data.demonstration import Demonstration
from corr_transfer.demo import DEFAULT_STEPS, eval_every
from corr_transfer.demo.external_data import external_transfer_mse, simple_predictors
from corr_transfer.demo.runner import DemoSettings, experiment_data
from corr_transfer.demo.transfers import MeanDemonstration, transfer_mse
from corr_transfer.model.baselines import RidgeRegression
from corr_transfer.model.config import SearchConfig, TrainConfig
from corr_transfer.model.gp_regression import GaussianProcessTransfer
from corr_transfer.model.linear_gaussian import LinearGaussianHead
from corr_transfer.model.presets import load_preset
from corr_transfer.model.promp_baseline import JointProMP
from corr_transfer.model.search import search_and_train
from corr_transfer.model.training import train
from corr_transfer.robots import RobotSet

from bench_common import Transferring

AUTO = "auto"
MEAN = "mean demonstration"
PROMP = "ProMP (noise and ridge by leave-one-out)"


def regime(name: str, seed: int, validation_fraction: float) -> TrainConfig:
    """A preset of config/train/ by name, as `corr-transfer train --recipe NAME` trains it."""
    values = load_preset(name)
    return settings.build(
        TrainConfig,
        values,
        {
            "seed": seed,
            "validation_fraction": validation_fraction,
            "eval_every": eval_every(values.get("steps", TrainConfig().steps)),
        },
    )


def auto_model(demos: list[Demonstration], robots: RobotSet, seed: int, budget: float) -> tuple[object, str, str]:
    """(model, row label, what it chose) of `corr-transfer train --recipe auto --search-budget BUDGET`."""
    search = SearchConfig(search_budget=budget, search_jobs=1)
    result = search_and_train(demos, robots, search, {"seed": seed}, progress=False)
    choice = result.summary["search"]["choice"]
    return result.model, f"auto (budget {budget:.0f} s a fold), seed {seed}", f" (chose {choice['chosen']})"


Score = Callable[[object, list[Demonstration], Demonstration], dict[str, float]]
# Predictors that are not models (the external section's ridge regression): fold -> name -> target -> error.
Extra = Callable[[list[Demonstration], Demonstration], dict[str, dict[str, float]]]


def acnmp4_folds() -> tuple[RobotSet, list[Demonstration], Score, Extra, float]:
    data = external.load()

    def score(predictor, train_demos, left_out) -> dict[str, float]:
        fold = external.AcnmpExperiment4(data.robots, train_demos, left_out)
        return {"arm4": external_transfer_mse(predictor, fold)}

    def extra(train_demos, left_out) -> dict[str, dict[str, float]]:
        found = simple_predictors(external.AcnmpExperiment4(data.robots, train_demos, left_out))
        return {name: {"arm4": mse} for name, mse in found.items() if not name.startswith("mean")}

    return data.robots, data.train + [data.test], score, extra, TrainConfig().validation_fraction


def a_folds(cache: Path) -> tuple[RobotSet, list[Demonstration], Score, Extra, float]:
    _, robots, train_demos, test_demos, _, _ = experiment_data(
        "A", DemoSettings(steps=DEFAULT_STEPS, cache=cache, progress=False)
    )

    def score(predictor, _train, left_out) -> dict[str, float]:
        return transfer_mse(predictor, [left_out], robots)

    return robots, train_demos + test_demos, score, lambda _train, _left_out: {}, 0.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", choices=("acnmp4", "A"), default="acnmp4")
    parser.add_argument("--seeds", default="0", help="comma-separated training seeds")
    parser.add_argument(
        "--regimes",
        default="auto,paper,defaults,experiment_a",
        help="comma-separated presets of config/train/, or auto (`train --recipe auto`) (default: %(default)s)",
    )
    parser.add_argument(
        "--search-budget", type=float, default=60.0, help="auto's search budget per fold, s (default: %(default)s)"
    )
    parser.add_argument("--folds", default=None, help="comma-separated tasks to leave out, from 1 (default: all)")
    parser.add_argument("--quick", action="store_true", help="no trained regime: only the predictors without training")
    parser.add_argument(
        "--cache",
        type=Path,
        default=Path.home() / ".cache" / "corr_transfer",
        help="the demo's dataset cache (experiment A's bags are built there if missing)",
    )
    args = parser.parse_args()
    robots, tasks, score, extra, validation = acnmp4_folds() if args.data == "acnmp4" else a_folds(args.cache)
    seeds = [int(s) for s in args.seeds.split(",")]
    regimes = [] if args.quick else [r for r in args.regimes.split(",") if r]
    folds = [int(f) - 1 for f in args.folds.split(",")] if args.folds else range(len(tasks))
    rows: dict[str, list[dict[str, float]]] = {}
    for i in folds:
        left_out = tasks[i]
        rest = [t for j, t in enumerate(tasks) if j != i]
        rows.setdefault(PROMP, []).append(score(JointProMP(robots).fit(rest), rest, left_out))
        fixed = JointProMP(robots, observation_noise=1e-3, weight_ridge=1e-4).fit(rest)
        rows.setdefault("ProMP, fixed noise 1e-3 and ridge 1e-4", []).append(score(fixed, rest, left_out))
        rows.setdefault(MEAN, []).append(score(MeanDemonstration(rest, robots), rest, left_out))
        fitted = Transferring(LinearGaussianHead.fit(rest, robots))
        rows.setdefault("linear-Gaussian head", []).append(score(fitted, rest, left_out))
        gp = GaussianProcessTransfer.from_demonstrations(rest, robots)
        rows.setdefault("GP (linear + RBF)", []).append(score(gp, rest, left_out))
        rows.setdefault("ridge (LOO lambda)", []).append(score(RidgeRegression(rest, robots), rest, left_out))
        for name, errors in extra(rest, left_out).items():
            rows.setdefault(name, []).append(errors)
        for name in regimes:
            for seed in seeds:
                t0 = time.perf_counter()
                if name == AUTO:
                    model, label, chose = auto_model(rest, robots, seed, args.search_budget)
                else:
                    model = train(rest, robots, regime(name, seed, validation), progress=False).model
                    label, chose = f"blend, preset {name}, seed {seed}", ""
                errors = score(model, rest, left_out)
                rows.setdefault(label, []).append(errors)
                figures = ", ".join(f"{k} {v:.5f}" for k, v in errors.items())
                print(
                    f"fold {i + 1}/{len(tasks)} ({left_out.task}) {name} seed {seed}: {figures}{chose} "
                    f"({time.perf_counter() - t0:.0f} s)",
                    flush=True,
                )
    targets = list(rows[PROMP][0])
    print(f"\n{args.data}: {len(folds)} of {len(tasks)} folds, mean squared transfer error on the task left out")
    print(
        "| predictor | "
        + " | ".join(
            f"{t}: mean over folds | folds under the mean demonstration | folds under the ProMP" for t in targets
        )
        + " |"
    )
    print("|---|" + "---|---|---|" * len(targets))
    for name, fold_scores in rows.items():
        cells = []
        for t in targets:
            errors = np.array([r[t] for r in fold_scores])
            cells += [f"{errors.mean():.5f}"] + [
                f"{int((errors < np.array([r[t] for r in rows[other]])).sum())} of {len(errors)}"
                for other in (MEAN, PROMP)
            ]
        print(f"| {name} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
