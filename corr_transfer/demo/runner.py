"""What the experiments share: their settings and presets, their datasets read back, training (the main
model with `--recipe auto`, the baselines with the preset), transferring every test task and executing it
in simulation, and the report's lines on that.

Each experiment (demo/experiment_a.py, _b, _c) returns Markdown lines for the report and writes its
plots into the report folder; the numbers come from what happened in simulation, not from loss values.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, NamedTuple

import torch
import yaml

from corr_transfer.data.dataset import dataset_digest
from corr_transfer.data.demonstration import Demonstration
from corr_transfer.demo import DEFAULT_STEPS, eval_every
from corr_transfer.demo.datasets import experiment_dataset, load_split
from corr_transfer.demo.transfers import PAPER_OBSERVATIONS, TransferRun, observe, transfer_and_execute
from corr_transfer.model.callbacks import WatchModels
from corr_transfer.model.config import SearchConfig, TrainConfig, train_command
from corr_transfer.model.correspondence import CorrespondenceModel
from corr_transfer.model.presets import load_preset, scaled_to
from corr_transfer.model.search import search_and_train
from corr_transfer.model.training import train
from corr_transfer.plots import plot_transfer
from corr_transfer.progress import progress_bar
from corr_transfer.robots import RobotSet
from corr_transfer.settings import build, flags_for
from corr_transfer.sim.experiments import EXPERIMENTS, TEST_TASK_SEED, CupTask, Experiment, PathTask

if TYPE_CHECKING:
    from collections.abc import Callable

    from corr_transfer.demo.transfers import TransferPredictor

# Each experiment trains with its preset under config/train/ (each file says how it was chosen); a
# default run trains it as it is, --quick and --steps scale its steps by their share of DEFAULT_STEPS.
PRESETS = {"A": "experiment_a", "B": "experiment_b", "C": "experiment_c"}


# Each section's main model (the blend model whose errors fill the goal table) trains as a user's
# `corr-transfer train --recipe auto` does, with this many seconds of settings search in a default run;
# --quick and --steps scale them as they scale the presets' steps. Chosen from the run-time goal alone
# (TIME_GOAL_S, two workers; CHANGELOG.md has the arithmetic), never from an error on any task: a search
# ends within its budget, and a network that won refits in about a third of the time its trial took.
SEARCH_BUDGETS_S = {"A": 60.0, "B": 240.0, "C": 60.0, "external": 45.0}


def search_budget(section: str, demo_steps: int = DEFAULT_STEPS) -> float:
    """Seconds of `--recipe auto` search for `section`'s main model in a demo of `demo_steps` steps."""
    return round(SEARCH_BUDGETS_S[section] * demo_steps / DEFAULT_STEPS, 1)


def preset_training(name: str, demo_steps: int = DEFAULT_STEPS) -> dict:
    """Experiment `name`'s preset settings for a demo of `demo_steps` steps: the preset's own step count
    (and squared-error warm-up) scaled by demo_steps / DEFAULT_STEPS."""
    values = load_preset(PRESETS[name])
    own = int(values.get("steps", TrainConfig().steps))
    return scaled_to(values, max(1, round(own * demo_steps / DEFAULT_STEPS)))


def preset_steps(name: str, demo_steps: int = DEFAULT_STEPS) -> int:
    """The steps experiment `name` trains for in a demo of `demo_steps` steps."""
    return int(preset_training(name, demo_steps)["steps"])


@dataclass
class DemoSettings:
    steps: int
    seed: int = 0
    out: Path = Path("corr_transfer_report")
    cache: Path = Path.home() / ".cache" / "corr_transfer"
    progress: bool = True
    task_cap: int | None = None  # None: all; caps B's test places and the training tasks the Why lines execute
    checkpoints: int = 4  # Fig. 11 points


def train_with_preset(
    method: str,
    data: ExperimentData,
    settings: DemoSettings,
    on_eval: Callable[[int, CorrespondenceModel], None] | None = None,
) -> tuple[CorrespondenceModel, dict]:
    """Train on the experiment's training demonstrations with its preset; info has the history, the
    summary, the TrainConfig (`config`) and the `corr-transfer train` command that trains the same model
    from the bags (`command`)."""
    name = data.exp.name
    preset = preset_training(name, settings.steps)
    # Every demonstration trains (validation_fraction 0): 1-2 held out of 6-7 are too few to choose the step on.
    config = build(
        TrainConfig,
        preset,
        {
            "method": method,
            "seed": settings.seed,
            "eval_every": eval_every(preset["steps"]),
            "validation_fraction": 0.0,
        },
    )
    demos, robots = data.train_demos, data.robots
    result = train(
        demos,
        robots,
        config,
        progress=settings.progress,
        data_digest=dataset_digest(demos, robots),
        callbacks=WatchModels(on_eval) if on_eval else None,
    )
    robots_file = settings.out / f"robots_{name}.yaml"
    robots_file.write_text(yaml.safe_dump(robots.to_dict(), sort_keys=False))
    # Every setting as a flag over the defaults: the command stays this training if the preset file changes.
    command = train_command(
        config,
        data.folder / "train",
        robots_file,
        settings.out / f"{name}_{method}.safetensors",
        threads=torch.get_num_threads(),
        recipe="defaults",
    )
    return result.model, {"history": result.history, "summary": result.summary, "command": command, "config": config}


def train_auto(
    section: str,
    demos: list[Demonstration],
    robots: RobotSet,
    bags: Path,
    settings: DemoSettings,
    on_eval: Callable[[int, CorrespondenceModel], None] | None = None,
    model_file: str = "",
) -> tuple[CorrespondenceModel, dict]:
    """`section`'s main model as `corr-transfer train --recipe auto` trains it (model/search.py), within the
    section's search budget, on one process (the demo's other worker runs another section). info as
    train_with_preset's, with the search's `choice` and `budget`; `on_eval` hears the refit's evaluations.
    `model_file`: the name the caller saves it as, for the command (default <section>_blend.safetensors)."""
    budget = search_budget(section, settings.steps)
    # search_jobs 1: the demo already gives each core a section (the search's scores do not depend on it).
    search = SearchConfig(search_budget=budget, search_jobs=1)
    result = search_and_train(
        demos,
        robots,
        search,
        {"seed": settings.seed},
        progress=settings.progress,
        data_digest=dataset_digest(demos, robots),
        callbacks=WatchModels(on_eval) if on_eval else None,
    )
    robots_file = settings.out / f"robots_{section}.yaml"
    robots_file.write_text(yaml.safe_dump(robots.to_dict(), sort_keys=False))
    command = train_command(
        TrainConfig(seed=settings.seed),
        bags,
        robots_file,
        settings.out / (model_file or f"{section}_blend.safetensors"),
        threads=torch.get_num_threads(),
        recipe="auto",
    )
    command += " " + " ".join(flags_for({"search_budget": budget, "search_jobs": 1}, SearchConfig))
    record = result.summary["search"]
    return result.model, {
        "history": result.history,
        "summary": result.summary,
        "command": command,
        "choice": record["choice"],
        "budget": budget,
        "record": record,
    }


def auto_text(section: str, info: dict) -> list[str]:
    """The report's lines on what `--recipe auto` chose for `section`'s main model, and the command that
    trains it from the bags."""
    record, choice = info["record"], info["choice"]
    networks = [t for t in record["trials"] if t["number"] >= 0]
    complete = [t for t in networks if t["state"] == "COMPLETE"]
    scores = ", ".join(f"{k} {v:.4g}" for k, v in sorted(choice["scores"].items(), key=lambda kv: kv[1]))
    return [
        f"Training of the main model (blend): `--recipe auto`, as `corr-transfer train` trains by default: "
        f"{record['folds']}-fold cross-validation over the {len(info['summary']['train_demos'])} training "
        f"demonstrations, within a search budget of {info['budget']:g} s chosen from the demo's run-time goal "
        f"alone (corr_transfer/demo/runner.py, SEARCH_BUDGETS_S), never from a test error. It chose "
        f"**{choice['chosen']}** ({choice['rule']}); cross-validated scores: {scores} "
        f"(the search's transfer MSE in units of each dimension's spread; {len(networks)} network trial(s) "
        f"started, {len(complete)} completed within the budget). {info['summary']['selection']}. The test "
        f"tasks below were drawn from a seed of their own (TEST_TASK_SEED = {TEST_TASK_SEED}, "
        "corr_transfer/sim/tasks.py), and nothing was chosen by looking at errors on them.",
        "",
        "The same training from the bags, as a user runs it on their own data (the budget is in seconds, so "
        "on a slower or busier machine the search may complete fewer network trials; the model file's search "
        "record, `corr-transfer inspect`, lists every trial):",
        "",
        f"    {info['command']}",
        "",
    ]


def choice_row(section: str, info: dict) -> str:
    """`section`'s row of the report's table of what `--recipe auto` chose (report.CHOICE_HEADER)."""
    choice, record = info["choice"], info["record"]
    networks = [t for t in record["trials"] if t["number"] >= 0]
    complete = sum(t["state"] == "COMPLETE" for t in networks)
    scores = ", ".join(f"{k} {v:.4g}" for k, v in sorted(choice["scores"].items(), key=lambda kv: kv[1]))
    return (
        f"| {section} | {choice['chosen']} | {scores} | {info['budget']:g} s, {record['seconds']:.0f} s used | "
        f"{complete} of {len(networks)} |"
    )


def preset_text(name: str, steps: int, what: str, who: str = "") -> str:
    """The report's sentence on experiment `name`'s training preset and how it was chosen (`who`: which
    models train with it, e.g. " of the baselines")."""
    preset = PRESETS[name]
    return (
        f"Training{who}: the preset `{preset}` (config/train/{preset}.yaml), here for {steps} steps. It was chosen "
        f"by hand on earlier test {what} of this experiment, which are no longer reported; the test {what} "
        f"below were drawn afterwards from a fresh seed (TEST_TASK_SEED = {TEST_TASK_SEED}, "
        "corr_transfer/sim/tasks.py), and nothing was chosen by looking at errors on them."
    )


def command_line(info: dict, more: str = "") -> list[str]:
    """The report's lines giving the command that trains a section's model from its bags."""
    return [
        "The same training from the bags, as a user runs it on their own data (on this machine it writes "
        "the same weights; every setting of the preset is given as a flag):",
        "",
        f"    {info['command']}",
        "",
        *([more, ""] if more else []),
    ]


def transfer_all(
    exp: Experiment, predictors: dict, test_demos: list[Demonstration], tasks: dict, settings: DemoSettings
) -> list[TransferRun]:
    """Every predictor, test task and source robot, transferred to the other robots and executed."""
    robots = exp.robot_set()
    jobs = [(m, d, s) for m in predictors for d in test_demos for s in robots.names]
    runs: list[TransferRun] = []
    for method, demo, source in progress_bar(jobs, desc="transfer+execute", disable=not settings.progress):
        runs += transfer_and_execute(exp, predictors[method], method, tasks[demo.task], demo, source)
    return runs


class ExperimentData(NamedTuple):
    """One experiment's demonstrations as the sections and the average of the models read them."""

    exp: Experiment
    robots: RobotSet
    train_demos: list[Demonstration]
    test_demos: list[Demonstration]
    tasks: dict[str, CupTask | PathTask]  # test task label -> task
    folder: Path  # the dataset's folder (its ceiling file is kept there)


def experiment_data(name: str, settings: DemoSettings) -> ExperimentData:
    """Experiment `name`'s cached dataset read back; B's test demonstrations capped at settings.task_cap."""
    exp = EXPERIMENTS[name]
    folder = experiment_dataset(exp, settings.cache, settings.progress)
    train_demos, test_demos = load_split(exp, folder)
    if name == "B" and settings.task_cap:
        test_demos = test_demos[: settings.task_cap]
    return ExperimentData(exp, exp.robot_set(), train_demos, test_demos, {t.label: t for t in exp.test_tasks()}, folder)


def trajectory_plots(
    out: Path, name: str, model: TransferPredictor, demo: Demonstration, robots: RobotSet, lines: list[str]
) -> None:
    """Plot `model`'s transfer of `demo` from each source to one target; append the plots to `lines`."""
    for source in robots.names:
        phases, states = observe(demo, source, PAPER_OBSERVATIONS)
        for target, traj in model.transfer(source, phases, states).items():
            truth = demo.trajectories[target].at_phases(traj.phases)
            path = out / f"{name}_{source}_to_{target}.png"
            plot_transfer(
                traj.phases,
                truth,
                traj.mean,
                traj.std,
                list(robots[target].dimensions),
                path,
                f"{name} {demo.task}: {source} -> {target}",
                observed=(phases, states, list(robots[source].dimensions)),
                source_label=source,
            )
            lines.append(f"![{source} to {target}]({path.name})")
            break  # one target per source keeps the report short
    lines.append("")


def fitting_or_generalising(trained: float, tested: float, tasks: str) -> str:
    """The verdict on a miss, from the same error on training tasks and on test `tasks`."""
    if trained >= 0.5 * tested:
        return (
            "at least half as large on tasks it was trained on, so its error is one of fitting (blend does not "
            f"reproduce even the transfers it was trained on), not of generalising to new {tasks}."
        )
    return f"under half as large on the tasks it was trained on, so its error is one of generalising to new {tasks}."
