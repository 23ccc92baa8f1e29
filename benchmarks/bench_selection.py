"""Held-out transfer error of automatic settings, the closed-form predictors, every preset and the simple baselines.

On worlds generated fresh from this benchmark's own seed stream (corr_transfer/data/worlds.py:
`planar`, a linear correspondence; `reaching`, a nonlinear one; three worlds of each by default, never
the demo's seeds) and on the external ACNMP experiment-4 data, each predictor is fitted on the
training demonstrations only and measured once on test tasks no setting was chosen on (issue 27).
One world's figures move by up to 3x with its draw, so the goals are read on every world:

- `auto`: corr_transfer.model.search.search_and_train (settings and predictor chosen by
  cross-validation on the training demonstrations);
- the linear-Gaussian head (corr_transfer/model/linear_gaussian.py) and the GP
  (corr_transfer/model/gp_regression.py), both with hyperparameters by leave-one-out;
- each preset under config/train/ (paper, defaults, experiment_a, _b, _c), at its own steps
  unless --steps / --steps-scale / --quick say otherwise (presets.scaled_to);
- the mean training demonstration, the nearest one, and a ridge regression from the source's
  observed states to each target's trajectory (corr_transfer/model/baselines.py).

    python benchmarks/bench_selection.py --quick                      # short trainings, auto (blend) only
    python benchmarks/bench_selection.py --worlds planar --steps 2000 # every preset at 2000 steps
    python benchmarks/bench_selection.py                              # every preset at its own steps (long)

Generated worlds: every robot is the source in turn, observed at the paper's 4 phases (its
recorded samples nearest 0, 29/127, 59/127, 1); each cell is the target's mean squared error in
its own units on 100 phases (rad^2 for arms; m^2 and rad^2 mixed for bases) / the task-space
error in cm where the trajectory ends (World.task_error: arm tips in the task plane, bases on the
floor); `MSE` is the mean of the cells. acnmp4: its protocol, arm3 -> arm4 on the 11 original
observation steps of its one test task, mean squared joint error in rad^2 (one task: a noisy
figure). `2 sd`: the share of held-out points (every phase and dimension of every target) within
two predicted standard deviations of the truth, for predictors that give one. Seconds: fitting
plus transferring every test task. The closing lines read the issue-39 goals off every world.
"""

from __future__ import annotations

import machine_load  # noqa: F401  (prints the load average at start and end)
import pinned  # noqa: F401  (first: the CPU kernels are pinned before numpy and torch load)

# isort: split
import argparse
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
from corr_transfer.model.gp_regression import GaussianProcessTransfer
from corr_transfer.model.linear_gaussian import LinearGaussianHead
from corr_transfer.model.presets import load_preset, scaled_to
from corr_transfer.model.search import search_and_train
from corr_transfer.model.training import train
from corr_transfer.robots import RobotSet

from bench_common import Transferring

BENCH_SEED = 271828  # this benchmark's own stream: not 0, not the demo's TEST_TASK_SEED
WORLDS_PER_FAMILY = 3  # fresh worlds of each generated family
PRESETS = ("paper", "defaults", "experiment_a", "experiment_b", "experiment_c")
ALL_WORLDS = (*WORLDS, "acnmp4")
OBSERVATION_PHASES = np.array([0, 29, 59, 127]) / 127.0  # the paper's 4 observations of a 128-step sample
QUICK_SCALE = 0.025  # --quick: each preset at 2.5% of its own steps (50-150): a smoke run, not a result
QUICK_BUDGET = 20.0  # --quick: seconds of settings search per world
GOAL_RATIO = 1.1  # issue 39: auto's MSE at most this times the best of ridge, head and GP on every world
GOAL_COVERAGE = (0.88, 0.99)  # issue 39: auto's 2-sigma coverage of held-out points on every world
CLOSED_FORM = ("ridge (LOO lambda)", "linear-Gaussian head", "GP (linear + RBF)")


@dataclass
class Row:
    predictor: str
    cells: dict[str, tuple[float, float]] = field(default_factory=dict)  # pair -> (mse, end cm; nan for acnmp4)
    path_cm: float = float("nan")  # mean over pairs and tasks of World.task_error's path_cm
    worst_end_cm: float = float("nan")
    seconds: float = float("nan")
    note: str = ""
    chosen: str = ""  # auto: the settings it trained with
    coverage: float = float("nan")  # share of held-out points within 2 predicted std (nan: no std given)

    @property
    def mse(self) -> float:
        """The mean of the cells' MSE (every source -> target pair alike)."""
        return float(np.mean([mse for mse, _ in self.cells.values()])) if self.cells else float("nan")


@dataclass
class Bench:
    """One data set's robots, demonstrations and how a predictor is scored on its test tasks."""

    name: str  # the data set's family (planar, reaching, acnmp4)
    seed: int | None  # a generated world's seed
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
        row, path, ends, coverage = Row(""), [], [], Coverage()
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
                    coverage.add(traj.mean, traj.std, truth)
        row.cells = {pair: tuple(np.mean(v, axis=0)) for pair, v in per_pair.items()}
        row.path_cm, row.worst_end_cm, row.coverage = float(np.mean(path)), float(np.max(ends)), coverage.share
        return row

    about = (
        f"{len(w.train)} training and {len(w.test)} test tasks drawn from seed {w.seed}; cells: target MSE "
        f"in its units / task-space error where it ends, cm"
    )
    return Bench(w.name, w.seed, w.robots, w.train, score, about)


def acnmp4_bench() -> Bench:
    data = external.load()
    obs = external.TEST_OBSERVATION_STEPS

    def score(predictor) -> Row:
        src, truth = data.test.trajectories["arm3"], data.test.trajectories["arm4"]
        observed = {"arm3": (src.phases[obs], src.states[obs])}
        mean, std = predictor.predict(observed, truth.phases, robots=["arm4"])["arm4"]
        coverage = Coverage()
        coverage.add(mean, std, truth.states)
        row = Row("", {"arm3->arm4": (float(((mean - truth.states) ** 2).mean()), float("nan"))})
        row.coverage = coverage.share
        return row

    about = (
        f"{len(data.train)} training demonstrations, its 1 test task; arm3 -> arm4 on the 11 original "
        f"observation steps, MSE rad^2"
    )
    return Bench("acnmp4", None, data.robots, data.train, score, about)


class Coverage:
    """Counts held-out points within two predicted standard deviations of the truth."""

    def __init__(self) -> None:
        self.inside, self.total, self.any_std = 0, 0, False

    def add(self, mean: np.ndarray, std: np.ndarray, truth: np.ndarray) -> None:
        std = np.asarray(std)
        self.any_std = self.any_std or bool(np.any(std > 0))
        self.inside += int((np.abs(np.asarray(mean) - truth) <= 2.0 * std).sum())
        self.total += int(std.size)

    @property
    def share(self) -> float:
        return self.inside / self.total if self.any_std and self.total else float("nan")


def run_head(bench: Bench) -> Row:
    fitted: list = []

    def fit(demos: list[Demonstration], robots: RobotSet) -> Transferring:
        fitted.append(LinearGaussianHead.fit(demos, robots))
        return Transferring(fitted[-1])

    row = timed(CLOSED_FORM[1], bench, fit)
    chosen = fitted[0].selection.get("chosen", {})
    row.note = ", ".join(f"{k} {v:.3g}" if isinstance(v, float) else f"{k} {v}" for k, v in chosen.items())
    return row


def run_gp(bench: Bench) -> Row:
    return timed(CLOSED_FORM[2], bench, GaussianProcessTransfer.from_demonstrations)


def world_seeds(base: int, count: int) -> list[int]:
    """`count` world seeds from this benchmark's own stream, drawn from `base` (the same every run)."""
    return [int(s) for s in np.random.SeedSequence(base).generate_state(count)]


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


def run_auto(bench: Bench, budget: float, seed: int, steps: int | None, method: str = "blend") -> Row:
    """search_and_train within `budget` seconds of search (plus the refit) for `method`; `steps`, when given,
    is fixed (not searched), as a user's --steps would be, so that a short run's trials are short too."""
    label = "auto" if method == "blend" else f"auto, {method}"
    search = settings.build(SearchConfig, {"search_budget": budget})
    fixed = {"seed": seed, "method": method}
    if steps is not None:
        fixed.update(steps=steps, eval_every=max(10, steps // 30))
    t0 = time.perf_counter()
    try:
        result = search_and_train(bench.train, bench.robots, search, fixed, progress=False)
    except Exception as exc:
        traceback.print_exc()
        return Row(label, note=f"failed: {type(exc).__name__}: {exc}")
    row = bench.score(result.model)
    row.predictor, row.seconds = label, time.perf_counter() - t0
    record = result.summary.get("search", {}) if isinstance(result.summary, dict) else {}
    record = record if isinstance(record, dict) else {}
    trials, winner = record.get("trials"), record.get("winner")
    preset = winner.get("preset") if isinstance(winner, dict) else None
    chosen = record.get("choice", {}).get("chosen", "")
    network = winner and chosen not in ("head", "gp", "mix")  # a closed-form choice is no trial's
    row.note = ", ".join(
        part
        for part in (
            f"{len(trials)} trials" if isinstance(trials, list) else "",
            f"chose {chosen}" if chosen else "",
            (f"won by the preset {preset}" if preset else "won by a sampled trial") if network else "",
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
    head = ["predictor", *pairs, "MSE", "2 sd"]
    head += (["mean end cm", "mean path cm", "worst end cm"] if generated else []) + ["s", ""]
    title = f"{bench.name}, seed {bench.seed}" if bench.seed is not None else bench.name
    lines = [f"## {title}: {bench.about}", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in rows:
        if not row.cells:
            lines.append(f"| {row.predictor} | " + " | ".join("-" for _ in head[1:-1]) + f" | {row.note} |")
            continue
        cells = [f"{mse:.5f} / {cm:.2f}" if generated else f"{mse:.5f}" for mse, cm in row.cells.values()]
        cells += [f"{row.mse:.3g}", "-" if np.isnan(row.coverage) else f"{100 * row.coverage:.1f} %"]
        if generated:
            cells += [
                f"{np.mean([cm for _, cm in row.cells.values()]):.2f}",
                f"{row.path_cm:.2f}",
                f"{row.worst_end_cm:.1f}",
            ]
        lines.append(f"| {row.predictor} | " + " | ".join(cells) + f" | {row.seconds:.1f} | {row.note} |")
    lines += [""] + [f"{row.predictor} trained with: {row.chosen}" for row in rows if row.chosen]
    return "\n".join(lines)


def goal_lines(results: list[tuple[Bench, list[Row]]]) -> list[str]:
    """The issue-39 goals read off every data set: auto against the best closed-form predictor, against
    ridge where the correspondence is nonlinear, and its coverage; each with its worst data set."""

    def row(rows: list[Row], name: str) -> Row | None:
        return next((r for r in rows if r.predictor == name and r.cells), None)

    ratios, below, covered = [], [], []
    for bench, rows in results:
        title = f"{bench.name} {bench.seed}" if bench.seed is not None else bench.name
        auto = row(rows, "auto")
        best = [r for r in (row(rows, n) for n in CLOSED_FORM) if r is not None]
        if auto is None or not best:
            continue
        winner = min(best, key=lambda r: r.mse)
        ratios.append((auto.mse / winner.mse, title, winner.predictor))
        ridge = row(rows, CLOSED_FORM[0])
        if bench.name == "reaching" and ridge is not None:
            below.append((auto.mse / ridge.mse, title))
        covered.append((auto.coverage, title))
    if not ratios:
        return ["goals: n/a (no auto row, or no closed-form row, was scored)"]

    def verdict(ok: bool) -> str:
        return "met" if ok else "NOT met"

    worst = max(ratios)
    lines = [
        f"goal: auto's MSE <= {GOAL_RATIO}x the best of ridge, head and GP on every data set: "
        + ", ".join(f"{t} {r:.2f}x ({w})" for r, t, w in ratios)
        + f"; worst {worst[1]} at {worst[0]:.2f}x: {verdict(worst[0] <= GOAL_RATIO)}"
    ]
    if below:
        worst_below = max(below)
        lines.append(
            "goal: auto below ridge on the nonlinear worlds: "
            + ", ".join(f"{t} {r:.2f}x ridge" for r, t in below)
            + f"; worst {worst_below[1]} at {worst_below[0]:.2f}x: {verdict(worst_below[0] < 1.0)}"
        )
    low, high = GOAL_COVERAGE
    known = [(c, t) for c, t in covered if not np.isnan(c)]
    if known:
        far = max(known, key=lambda ct: max(low - ct[0], ct[0] - high))
        lines.append(
            f"goal: auto's 2-sigma coverage within {100 * low:.0f}-{100 * high:.0f} % on every data set: "
            + ", ".join(f"{t} {100 * c:.1f} %" for c, t in known)
            + f"; furthest {far[1]} at {100 * far[0]:.1f} %: {verdict(all(low <= c <= high for c, _ in known))}"
        )
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--worlds", default=",".join(ALL_WORLDS), help=f"comma-separated: {', '.join(ALL_WORLDS)}")
    parser.add_argument(
        "--seed", type=int, default=BENCH_SEED, help="the seed the worlds' seeds are drawn from, also the trainings'"
    )
    parser.add_argument(
        "--worlds-per-family",
        type=int,
        default=WORLDS_PER_FAMILY,
        help="fresh worlds of each generated family (default: %(default)s)",
    )
    parser.add_argument("--presets", default=",".join(PRESETS), help="comma-separated preset names or files")
    parser.add_argument("--steps", type=int, default=None, help="train every preset for this many steps")
    parser.add_argument(
        "--steps-scale", type=float, default=None, help="train every preset for this share of its own steps"
    )
    parser.add_argument(
        "--quick",
        action="store_true",
        help=f"a short run: --steps-scale {QUICK_SCALE}, --search-budget {QUICK_BUDGET:.0f} and --methods blend "
        f"unless given",
    )
    parser.add_argument(
        "--search-budget",
        type=float,
        default=None,
        help="seconds of settings search for auto per data set (default: SearchConfig's)",
    )
    parser.add_argument(
        "--methods",
        default=None,
        help="methods that each get the same settings search and budget (default: blend,binary,acnmp)",
    )
    parser.add_argument("--train", type=int, default=10, help="training demonstrations per generated world")
    parser.add_argument("--test", type=int, default=10, help="test tasks per generated world")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    args = parser.parse_args()
    if args.steps is not None and args.steps_scale is not None:
        parser.error("give --steps or --steps-scale, not both")
    if args.worlds_per_family < 1:
        parser.error(f"--worlds-per-family must be at least 1, got {args.worlds_per_family}")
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
    methods_text = args.methods if args.methods is not None else ("blend" if args.quick else "blend,binary,acnmp")
    methods = [m.strip() for m in methods_text.split(",") if m.strip()]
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
    seeds = world_seeds(args.seed, args.worlds_per_family)
    start = time.perf_counter()
    results: list[tuple[Bench, list[Row]]] = []
    for name in names:
        for seed in [None] if name == "acnmp4" else seeds:
            bench = acnmp4_bench() if seed is None else world_bench(world(name, seed, args.train, args.test))
            label = name if seed is None else f"{name} {seed}"
            rows = []
            for method in methods:
                rows.append(run_auto(bench, budget, args.seed, auto_steps, method))
                print(f"[bench] {label} {rows[-1].predictor}: {rows[-1].seconds:.0f} s {rows[-1].note}", flush=True)
            rows += [run_head(bench), run_gp(bench), timed(CLOSED_FORM[0], bench, RidgeRegression)]
            for preset, config in configs.items():
                rows.append(
                    timed(
                        preset,
                        bench,
                        lambda demos, robots, c=config: train(demos, robots, c, progress=False).model,
                        f"{config.steps} steps",
                    )
                )
                print(f"[bench] {label} {preset}: {rows[-1].seconds:.0f} s", flush=True)
            rows.append(timed("mean demonstration", bench, MeanDemonstration))
            rows.append(timed("nearest demonstration", bench, NearestDemonstration))
            results.append((bench, rows))
            print("\n" + table(bench, rows) + "\n", flush=True)
    steps = (
        f"every preset at {args.steps} steps"
        if args.steps is not None
        else f"every preset at {scale:g} of its own steps"
        if scale is not None
        else "every preset at its own steps"
    )
    print("\n".join(goal_lines(results)))
    print(
        f"[bench] {', '.join(names)} (world seeds {', '.join(map(str, seeds))}): {steps}, "
        f"auto's budget {budget:.0f} s; {time.perf_counter() - start:.0f} s in all on {args.threads} torch thread(s)"
    )


if __name__ == "__main__":
    main()
