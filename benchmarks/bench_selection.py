"""Held-out transfer error of automatic settings, every preset and the simple baselines, side by side.

On worlds generated fresh from this benchmark's own seed (corr_transfer/data/worlds.py: `planar`,
a linear correspondence; `reaching`, a nonlinear one) and on the external ACNMP experiment-4 data,
each predictor is fitted on the training demonstrations only and measured once on test tasks no
setting was chosen on (issue 27):

- `auto`: corr_transfer.model.search.search_and_train (settings chosen by cross-validation on the
  training demonstrations), when that module exists;
- each preset under config/train/ (paper, defaults, experiment_a, _b, _c), at its own steps
  unless --steps / --steps-scale / --quick say otherwise (presets.scaled_to);
- the mean training demonstration, the nearest one, and a ridge regression from the source's
  observed states to each target's trajectory (corr_transfer/model/baselines.py).

    python benchmarks/bench_selection.py --quick                      # a few minutes: short trainings
    python benchmarks/bench_selection.py --worlds planar --steps 2000 # every preset at 2000 steps
    python benchmarks/bench_selection.py                              # every preset at its own steps (long)

Generated worlds: every robot is the source in turn, observed at the paper's 4 phases (its
recorded samples nearest 0, 29/127, 59/127, 1); each cell is the target's mean squared error in
its own units on 100 phases (rad^2 for arms; m^2 and rad^2 mixed for bases) / the task-space
error in cm where the trajectory ends (World.task_error: arm tips in the task plane, bases on the
floor). acnmp4: its protocol, arm3 -> arm4 on the 11 original observation steps of its one test
task, mean squared joint error in rad^2 (one task: a noisy figure). Seconds: fitting plus
transferring every test task.
"""

from __future__ import annotations

import pinned  # noqa: F401  (first: the CPU kernels are pinned before numpy and torch load)

# isort: split
import argparse
import inspect
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from corr_transfer import settings
from corr_transfer.cli.main import search_summary
from corr_transfer.data import external
from corr_transfer.data.conditioning import nearest_indices
from corr_transfer.data.demonstration import Demonstration
from corr_transfer.data.worlds import WORLDS, World, world
from corr_transfer.model.baselines import MeanDemonstration, NearestDemonstration, RidgeRegression
from corr_transfer.model.config import SearchConfig, TrainConfig
from corr_transfer.model.presets import load_preset, scaled_to
from corr_transfer.model.training import train
from corr_transfer.robots import RobotSet

BENCH_SEED = 271828  # this benchmark's own stream: not 0, not the demo's TEST_TASK_SEED
PRESETS = ("paper", "defaults", "experiment_a", "experiment_b", "experiment_c")
ALL_WORLDS = (*WORLDS, "acnmp4")
OBSERVATION_PHASES = np.array([0, 29, 59, 127]) / 127.0  # the paper's 4 observations of a 128-step sample
QUICK_SCALE = 0.025  # --quick: each preset at 2.5% of its own steps (50-150): a smoke run, not a result
QUICK_BUDGET = 20.0  # --quick: seconds of settings search per world


@dataclass
class Row:
    predictor: str
    cells: dict[str, tuple[float, float]] = field(default_factory=dict)  # pair -> (mse, end cm; nan for acnmp4)
    path_cm: float = float("nan")  # mean over pairs and tasks of World.task_error's path_cm
    worst_end_cm: float = float("nan")
    seconds: float = float("nan")
    note: str = ""
    chosen: str = ""  # auto: the settings it trained with


@dataclass
class Bench:
    """One data set's robots, demonstrations and how a predictor is scored on its test tasks."""

    name: str
    robots: RobotSet
    train: list[Demonstration]
    score: Callable[[object], Row]
    about: str


def _observe(demo: Demonstration, source: str, phases: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    traj = demo.trajectories[source]
    idx = nearest_indices(traj.phases, phases)
    return traj.phases[idx], traj.states[idx]


def world_bench(w: World) -> Bench:
    """Every robot as the source in turn, every other as the target, on every test task."""

    def score(predictor) -> Row:
        row, path, ends = Row(""), [], []
        per_pair: dict[str, list[tuple[float, float]]] = {}
        for demo in w.test:
            for source in w.robots.names:
                for target, traj in predictor.transfer(source, *_observe(demo, source, OBSERVATION_PHASES)).items():
                    truth = demo.trajectories[target].at_phases(traj.phases)
                    err = w.task_error(demo.task, target, traj.phases, traj.mean)
                    per_pair.setdefault(f"{source}->{target}", []).append(
                        (float(((traj.mean - truth) ** 2).mean()), err.end_cm)
                    )
                    path.append(err.path_cm)
                    ends.append(err.end_cm)
        row.cells = {pair: tuple(np.mean(v, axis=0)) for pair, v in per_pair.items()}
        row.path_cm, row.worst_end_cm = float(np.mean(path)), float(np.max(ends))
        return row

    about = (
        f"{len(w.train)} training and {len(w.test)} test tasks drawn from seed {w.seed}; cells: target MSE "
        f"in its units / task-space error where it ends, cm"
    )
    return Bench(w.name, w.robots, w.train, score, about)


def acnmp4_bench() -> Bench:
    data = external.load()
    obs = external.TEST_OBSERVATION_STEPS

    def score(predictor) -> Row:
        src, truth = data.test.trajectories["arm3"], data.test.trajectories["arm4"]
        mean, _ = predictor.predict({"arm3": (src.phases[obs], src.states[obs])}, truth.phases, robots=["arm4"])["arm4"]
        return Row("", {"arm3->arm4": (float(((mean - truth.states) ** 2).mean()), float("nan"))})

    about = (
        f"{len(data.train)} training demonstrations, its 1 test task; arm3 -> arm4 on the 11 original "
        f"observation steps, MSE rad^2"
    )
    return Bench("acnmp4", data.robots, data.train, score, about)


def preset_config(name: str, seed: int, steps: int | None, scale: float | None) -> TrainConfig:
    """A preset as TrainConfig, at a common step count (`steps`) or a share of its own (`scale`)."""
    values = load_preset(name)
    overrides: dict = {"seed": seed}
    if steps is not None or scale is not None:
        own = int(values.get("steps", TrainConfig().steps))
        run = steps if steps is not None else max(1, round(own * scale))
        values = scaled_to(values, run)
        overrides["eval_every"] = max(10, run // 30)  # about 30 evaluations, as the demo's short runs
    return settings.build(TrainConfig, values, overrides)


def search_function() -> tuple[Callable | None, str]:
    """search_and_train if corr_transfer.model.search provides it, else None and why not."""
    try:
        from corr_transfer.model import search
    except ModuleNotFoundError as exc:
        if exc.name == "corr_transfer.model.search":
            return None, "n/a (no search module)"
        return None, f"n/a (search module failed to import: {exc})"
    except Exception as exc:  # a module half written by someone else: say so, run the rest
        return None, f"n/a (search module failed to import: {type(exc).__name__}: {exc})"
    found = getattr(search, "search_and_train", None)
    return (found, "") if callable(found) else (None, "n/a (no search_and_train in the search module)")


def run_auto(bench: Bench, budget: float, seed: int, steps: int | None, method: str = "blend") -> Row:
    """search_and_train within `budget` seconds of search (plus the refit) for `method`; `steps`, when given,
    is fixed (not searched), as a user's --steps would be, so that a short run's trials are short too."""
    label = "auto" if method == "blend" else f"auto, {method}"
    found, why = search_function()
    if found is None:
        return Row(label, note=why)
    values = {"search_budget": budget}
    if "seed" in SearchConfig.model_fields:
        values["seed"] = seed
    search = settings.build(SearchConfig, values)
    fixed = {"seed": seed, "method": method}
    if steps is not None:
        fixed.update(steps=steps, eval_every=max(10, steps // 30))
    kwargs = {"fixed": fixed, "progress": False, "data_digest": ""}
    accepted = inspect.signature(found).parameters
    kwargs = {k: v for k, v in kwargs.items() if k in accepted}
    t0 = time.perf_counter()
    try:
        result = found(bench.train, bench.robots, search, **kwargs)
    except Exception as exc:
        traceback.print_exc()
        return Row(label, note=f"failed: {type(exc).__name__}: {exc}")
    row = bench.score(result.model)
    row.predictor, row.seconds = label, time.perf_counter() - t0
    record = result.summary.get("search", {}) if isinstance(result.summary, dict) else {}
    record = record if isinstance(record, dict) else {}
    trials, winner = record.get("trials"), record.get("winner")
    preset = winner.get("preset") if isinstance(winner, dict) else None
    row.note = ", ".join(
        part
        for part in (
            f"{len(trials)} trials" if isinstance(trials, list) else "",
            f"won by the preset {preset}" if preset else "won by a sampled trial" if winner else "",
            f"steps fixed at {steps}" if steps is not None else "",
            f"kept step {result.summary.get('kept_step')}",
        )
        if part
    )
    if isinstance(trials, list) and trials:  # every trial's cross-validated score: where each preset ranked
        print(f"[bench] {label}'s search:\n" + search_summary(record, every_trial=True), flush=True)
    # What it chose, as the settings that differ from TrainConfig's defaults (whatever the record's layout).
    defaults = settings.record(TrainConfig())
    chosen = {
        k: v
        for k, v in dict(result.model.hyperparameters).items()
        if k in defaults
        and defaults[k] != v
        and k not in ("seed", "method", "eval_every", "refit", "validation_fraction", *(("steps",) if steps else ()))
    }
    row.chosen = ", ".join(f"{k}={v}" for k, v in chosen.items()) if chosen else "TrainConfig's defaults"
    return row


def timed(name: str, bench: Bench, fit: Callable[[list[Demonstration], RobotSet], object], note: str = "") -> Row:
    """`fit(train demos, robots)` -> a predictor, scored on the bench's test tasks, fit and transfers timed."""
    t0 = time.perf_counter()
    predictor = fit(bench.train, bench.robots)
    row = bench.score(predictor)
    row.predictor, row.seconds, row.note = name, time.perf_counter() - t0, note
    return row


def table(bench: Bench, rows: list[Row]) -> str:
    pairs = list(next((r.cells for r in rows if r.cells), {}))
    generated = bench.name != "acnmp4"
    head = ["predictor", *pairs] + (["mean end cm", "mean path cm", "worst end cm"] if generated else []) + ["s", ""]
    lines = [f"## {bench.name}: {bench.about}", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in rows:
        if not row.cells:
            lines.append(f"| {row.predictor} | " + " | ".join("-" for _ in head[1:-1]) + f" | {row.note} |")
            continue
        cells = [f"{mse:.5f} / {cm:.2f}" if generated else f"{mse:.5f}" for mse, cm in row.cells.values()]
        if generated:
            cells += [
                f"{np.mean([cm for _, cm in row.cells.values()]):.2f}",
                f"{row.path_cm:.2f}",
                f"{row.worst_end_cm:.1f}",
            ]
        lines.append(f"| {row.predictor} | " + " | ".join(cells) + f" | {row.seconds:.1f} | {row.note} |")
    lines += [""] + [f"{row.predictor} trained with: {row.chosen}" for row in rows if row.chosen]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--worlds", default=",".join(ALL_WORLDS), help=f"comma-separated: {', '.join(ALL_WORLDS)}")
    parser.add_argument("--seed", type=int, default=BENCH_SEED, help="the worlds' seed, also the trainings' seed")
    parser.add_argument("--presets", default=",".join(PRESETS), help="comma-separated preset names or files")
    parser.add_argument("--steps", type=int, default=None, help="train every preset for this many steps")
    parser.add_argument(
        "--steps-scale", type=float, default=None, help="train every preset for this share of its own steps"
    )
    parser.add_argument(
        "--quick",
        action="store_true",
        help=f"a short run: --steps-scale {QUICK_SCALE} and --search-budget {QUICK_BUDGET:.0f} unless given",
    )
    parser.add_argument(
        "--search-budget",
        type=float,
        default=None,
        help="seconds of settings search for auto per data set (default: SearchConfig's)",
    )
    parser.add_argument(
        "--methods",
        default="blend,binary,acnmp",
        help="methods that each get the same settings search and budget (default: %(default)s)",
    )
    parser.add_argument("--train", type=int, default=10, help="training demonstrations per generated world")
    parser.add_argument("--test", type=int, default=10, help="test tasks per generated world")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    args = parser.parse_args()
    if args.steps is not None and args.steps_scale is not None:
        parser.error("give --steps or --steps-scale, not both")
    scale = (
        args.steps_scale
        if args.steps_scale is not None
        else (QUICK_SCALE if args.quick and args.steps is None else None)
    )
    budget = (
        args.search_budget
        if args.search_budget is not None
        else (QUICK_BUDGET if args.quick else SearchConfig().search_budget)
    )
    torch.set_num_threads(args.threads)
    names = [n.strip() for n in args.worlds.split(",") if n.strip()]
    unknown = sorted(set(names) - set(ALL_WORLDS))
    if unknown:
        parser.error(f"unknown world(s) {', '.join(unknown)} (worlds: {', '.join(ALL_WORLDS)})")
    presets = [p.strip() for p in args.presets.split(",") if p.strip()]
    configs = {p: preset_config(p, args.seed, args.steps, scale) for p in presets}  # bad presets fail before work
    auto_steps = (
        args.steps
        if args.steps is not None
        else (None if scale is None else max(1, round(TrainConfig().steps * scale)))
    )
    start = time.perf_counter()
    for name in names:
        bench = acnmp4_bench() if name == "acnmp4" else world_bench(world(name, args.seed, args.train, args.test))
        rows = []
        for method in [m.strip() for m in args.methods.split(",") if m.strip()]:
            rows.append(run_auto(bench, budget, args.seed, auto_steps, method))
            print(f"[bench] {name} {rows[-1].predictor}: {rows[-1].seconds:.0f} s {rows[-1].note}", flush=True)
        for preset, config in configs.items():
            rows.append(
                timed(
                    preset,
                    bench,
                    lambda demos, robots, c=config: train(demos, robots, c, progress=False).model,
                    f"{config.steps} steps",
                )
            )
            print(f"[bench] {name} {preset}: {rows[-1].seconds:.0f} s", flush=True)
        rows.append(timed("mean demonstration", bench, MeanDemonstration))
        rows.append(timed("nearest demonstration", bench, NearestDemonstration))
        rows.append(timed("ridge (LOO lambda)", bench, RidgeRegression))
        print("\n" + table(bench, rows) + "\n", flush=True)
    steps = (
        f"every preset at {args.steps} steps"
        if args.steps is not None
        else f"every preset at {scale:g} of its own steps"
        if scale is not None
        else "every preset at its own steps"
    )
    print(
        f"[bench] {', '.join(names)}: {steps}, auto's budget {budget:.0f} s; "
        f"{time.perf_counter() - start:.0f} s in all on {args.threads} torch thread(s)"
    )


if __name__ == "__main__":
    main()
