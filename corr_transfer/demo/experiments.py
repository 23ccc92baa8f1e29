"""The paper's three experiments end to end: bags -> train -> transfer -> execute -> score.

Each function returns Markdown lines for the report and writes its plots into the
report folder. Figures from the paper are quoted beside ours; ours come from
what happened in simulation, not from loss values.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, replace
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
import yaml

from corr_transfer.data.dataset import dataset_digest
from corr_transfer.data.demonstration import Demonstration
from corr_transfer.demo import DEFAULT_STEPS, eval_every
from corr_transfer.demo.ceiling import demonstrated_runs
from corr_transfer.demo.datasets import experiment_dataset, load_split
from corr_transfer.demo.latents import LatentSnapshots
from corr_transfer.demo.plots import plot_latents, plot_progress, plot_snapshots
from corr_transfer.demo.probes import linear_probe, linear_probe_errors, observation_slopes, observed_features
from corr_transfer.demo.transfers import (
    PAPER_OBSERVATIONS,
    MeanDemonstration,
    TransferRun,
    cup_missed,
    transfer_and_execute,
    transfer_mse,
)
from corr_transfer.model.checkpoint import save_model
from corr_transfer.model.config import TrainConfig, train_command
from corr_transfer.model.correspondence import CorrespondenceModel
from corr_transfer.model.presets import load_preset, scaled_to
from corr_transfer.model.promp_baseline import JointProMP
from corr_transfer.model.training import train
from corr_transfer.plots import plot_training, plot_transfer
from corr_transfer.progress import progress_bar
from corr_transfer.robots import RobotSet
from corr_transfer.settings import build
from corr_transfer.sim.core import wrap_angle
from corr_transfer.sim.demonstrators import BASE_APPROACH_S, BASE_PUSH_S
from corr_transfer.sim.experiments import EXPERIMENTS, TEST_TASK_SEED, CupTask, Experiment, PathTask

# Each experiment trains with its preset under config/train/ (each file says how it was chosen); a
# default run trains it as it is, --quick and --steps scale its steps by their share of DEFAULT_STEPS.
PRESETS = {"A": "experiment_a", "B": "experiment_b", "C": "experiment_c"}
MEAN_DEMO = "mean of training demos"  # the baseline that ignores the observations


def preset_training(name: str, demo_steps: int = DEFAULT_STEPS) -> dict:
    """Experiment `name`'s preset settings for a demo of `demo_steps` steps: the preset's own step count
    (and squared-error warm-up) scaled by demo_steps / DEFAULT_STEPS."""
    values = load_preset(PRESETS[name])
    own = int(values.get("steps", TrainConfig().steps))
    return scaled_to(values, max(1, round(own * demo_steps / DEFAULT_STEPS)))


def preset_steps(name: str, demo_steps: int = DEFAULT_STEPS) -> int:
    """The steps experiment `name` trains for in a demo of `demo_steps` steps."""
    return int(preset_training(name, demo_steps)["steps"])


PAPER_A = {"blend": (3.426, 2.971), "acnmp": (6.430, 6.841)}  # test MSE (mobile, joint), paper units
# Where the base's scripted push starts: after its approach (sim/demonstrators.push_poses).
PUSH_START_PHASE = BASE_APPROACH_S / (BASE_APPROACH_S + BASE_PUSH_S)
# The paper's Table I, in its order: (desired deg, outcome deg, dir. error deg, pos. error m).
PAPER_TABLE_I = (
    (30, 26.739, 3.261, 0.0226),
    (-60, -62.082, 2.082, 0.0587),
    (-30, -29.646, 0.354, 0.0514),
    (60, 63.176, 3.176, 0.0514),
)


@dataclass
class Goal:
    """One of the issue's goals, with what this run achieved and by how much it missed."""

    name: str
    target: str
    achieved: str
    met: bool
    gap: str = ""  # how far from the target, when missed


def goal_table(goals: list[Goal]) -> list[str]:
    lines = ["| goal | target | achieved | met | gap |", "|---|---|---|---|---|"]
    lines += [
        f"| {g.name} | {g.target} | {g.achieved} | {'yes' if g.met else 'no'} | {g.gap if not g.met else '-'} |"
        for g in goals
    ]
    return lines + [""]


def a_goals(blend: tuple[float, float], acnmp: tuple[float, float], promp: tuple[float, float]) -> list[Goal]:
    """A's goals from the test MSEs (base, arm) of blend, acnmp and the ProMP."""
    goals = []
    for i, part in enumerate(("base", "arm")):
        ratio = blend[i] / acnmp[i]
        goals.append(
            Goal(
                f"A: blend/acnmp test MSE, {part}",
                "<= 0.50",
                f"{ratio:.3f}",
                ratio <= 0.5,
                f"{ratio - 0.5:.3f} over (blend {blend[i]:.4g}, acnmp {acnmp[i]:.4g})",
            )
        )
        goals.append(
            Goal(
                f"A: blend vs ProMP test MSE, {part}",
                "blend < ProMP",
                f"{blend[i]:.4g} vs {promp[i]:.4g}",
                blend[i] < promp[i],
                f"blend {blend[i] / promp[i]:.1f}x ProMP's error",
            )
        )
    return goals


B_GOAL_ERROR_M = 0.03  # the goal for B: mean cup error under 3 cm per target


def b_goal(target: str, error: float, own: float, why: str = "") -> Goal:
    """B's goal for one target: its mean cup error (m), beside its own demonstration's."""
    return Goal(
        f"B: mean cup error, target {target}",
        "< 3 cm",
        f"{_cm(error)} cm",
        error < B_GOAL_ERROR_M,
        f"{_over(error - B_GOAL_ERROR_M)} over (own demonstration: {_cm(own)} cm{why})",
    )


def c_goals(
    target: str, direction: float, position: float, own_direction: float, own_position: float, why: str = ""
) -> list[Goal]:
    """C's two goals for one target: mean direction (deg) and position (m) errors."""
    return [
        Goal(
            f"C: mean direction error, target {target}",
            "< 2 deg",
            f"{direction:.2f} deg",
            direction < 2,
            f"{direction - 2:.2f} deg over (own demonstration: {own_direction:.2f} deg{why})",
        ),
        Goal(
            f"C: mean position error, target {target}",
            "< 4 cm",
            f"{_cm(position)} cm",
            position < 0.04,
            f"{_over(position - 0.04)} over (own demonstration: {_cm(own_position)} cm{why})",
        ),
    ]


@dataclass
class DemoSettings:
    steps: int
    seed: int = 0
    out: Path = Path("corr_transfer_report")
    cache: Path = Path.home() / ".cache" / "corr_transfer"
    progress: bool = True
    task_cap: int | None = None  # None: all; caps B's test places and the training tasks the Why lines execute
    checkpoints: int = 4  # Fig. 11 points


def _train(method: str, data: ExperimentData, settings: DemoSettings, on_eval=None) -> tuple[CorrespondenceModel, dict]:
    """Train on the experiment's training demonstrations with its preset; info has the history, the
    summary, the TrainConfig (`config`) and the `corr-transfer train` command that trains the same model
    from the bags (`command`)."""
    name = data.exp.name
    preset = preset_training(name, settings.steps)
    # Every demonstration trains (validation_fraction 0): holding 1-2 of 6-7 out chose badly here.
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
        demos, robots, config, progress=settings.progress, data_digest=dataset_digest(demos, robots), on_eval=on_eval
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


def preset_text(name: str, steps: int, what: str) -> str:
    """The report's sentence on experiment `name`'s training preset and how it was chosen."""
    preset = PRESETS[name]
    return (
        f"Training: the preset `{preset}` (config/train/{preset}.yaml), here for {steps} steps. It was chosen "
        f"by hand on earlier test {what} of this experiment, which are no longer reported; the test {what} "
        f"below were drawn afterwards from a fresh seed (TEST_TASK_SEED = {TEST_TASK_SEED}, "
        "corr_transfer/sim/experiments.py), and nothing was chosen by looking at errors on them."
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


def _transfer_all(exp, predictors: dict, test_demos, tasks: dict, settings: DemoSettings) -> list[TransferRun]:
    """Every predictor, test task and source robot, transferred to the other robots and executed."""
    robots = exp.robot_set()
    jobs = [(m, d, s) for m in predictors for d in test_demos for s in robots.names]
    runs: list[TransferRun] = []
    for method, demo, source in progress_bar(jobs, desc="transfer+execute", disable=not settings.progress):
        runs += transfer_and_execute(exp, predictors[method], method, tasks[demo.task], demo, source)
    return runs


def _runs_table(runs: list[TransferRun], key) -> dict:
    groups: dict = {}
    for run in runs:
        groups.setdefault(key(run), []).append(run)
    return groups


def _layers(sizes) -> str:
    return "-".join(str(n) for n in sizes)


def _cm(x: float) -> str:
    return f"{100 * x:.1f}"


def _over(metres: float) -> str:
    """A miss's size: in cm, or in mm when it would read as 0.0 cm."""
    return f"{100 * metres:.1f} cm" if metres >= 0.0005 else f"{1000 * metres:.1f} mm"


def _cm_pair(mean_max: tuple[float, float]) -> str:
    return f"{_cm(mean_max[0])} / {_cm(mean_max[1])}"


def experiment_a(settings: DemoSettings) -> tuple[list[str], list[Goal]]:
    data = experiment_data("A", settings)
    exp, robots, train_demos, test_demos, tasks, _ = data
    cfg = build(TrainConfig, preset_training("A", settings.steps))
    lines = [
        "## A: same Cartesian path (base and 6-DOF arm around an obstacle)",
        "",
        f"{len(train_demos)} training and {len(test_demos)} test configurations; each test task is observed "
        "on one robot at the paper's 4 phases and transferred to the other, then executed in PyBullet.",
        "",
        preset_text("A", cfg.steps, "configurations"),
        "",
        f"blend, binary and acnmp train alike: the means by squared error for {cfg.mse_warmup} of the "
        f"{cfg.steps} steps, the standard deviations by the likelihood on their own output weights only "
        f"({'on' if cfg.isolate_std else 'off'}: so that it cannot hold the means at the demonstrations' average, "
        "as the paper's loss did here), on mixtures of two demonstrations, each state normalised as "
        f"`{cfg.normalization}`, with encoders {_layers(cfg.encoder_layers)} and decoders "
        f"{_layers(cfg.decoder_layers)} (the paper's are larger), beside each encoder and decoder a linear path "
        f"whose weights vary with the phase over {cfg.linear_paths} bumps (so that the network can make the "
        "linear regression a ProMP makes, and add to it what is not linear), and the learning rate falling to 0 "
        f"over the last {cfg.lr_decay:.0%} of the steps.",
        "",
    ]
    predictors: dict[str, object] = {}
    infos: dict[str, dict] = {}
    snapshots = {m: LatentSnapshots(test_demos[0]) for m in ("blend", "binary")}
    for method in ("blend", "binary", "acnmp"):
        snap = snapshots.get(method)
        model, info = _train(method, data, settings, snap.record if snap else None)
        predictors[method], infos[method] = model, info
        save_model(model, settings.out / f"A_{method}.safetensors")
        plot_training(info["history"], settings.out / f"A_{method}.loss.png", title=f"experiment A, {method}")
    lines += command_line(
        infos["blend"], "binary and acnmp train by the same command with `--method binary` or `--method acnmp`."
    )
    predictors["promp"] = JointProMP(robots).fit(train_demos)
    predictors[MEAN_DEMO] = MeanDemonstration(train_demos, robots)
    runs = _transfer_all(exp, predictors, test_demos, tasks, settings)
    lines += [
        "| method | test MSE base (x, y, yaw) | test MSE arm (joints) | base path error cm | "
        "arm path error mm | collisions | paper MSE (mobile / joint) |",
        "|---|---|---|---|---|---|---|",
    ]
    by_method = _runs_table(runs, lambda r: r.method)
    summary = {}
    for method, group in by_method.items():
        base = [r for r in group if r.target == "base"]
        arm = [r for r in group if r.target == "arm"]
        mse_b, mse_a = np.mean([r.demo_mse for r in base]), np.mean([r.demo_mse for r in arm])
        summary[method] = (mse_b, mse_a)
        paper = PAPER_A.get(method)
        lines.append(
            f"| {method} | {mse_b:.4f} | {mse_a:.5f} | "
            f"{_cm(np.mean([r.outcome.path_error_m for r in base]))} | "
            f"{1000 * np.mean([r.outcome.path_error_m for r in arm]):.1f} | "
            f"{sum(bool(r.outcome.collided) for r in group)}/{len(group)} | "
            f"{f'{paper[0]} / {paper[1]}' if paper else '-'} |"
        )
    ratio = [summary["blend"][i] / summary["acnmp"][i] for i in range(2)]
    promp_better = [summary["blend"][i] < summary["promp"][i] for i in range(2)]
    goals = a_goals(summary["blend"], summary["acnmp"], summary["promp"])
    lines += [
        "",
        f"Goal: blend's error at most half of acnmp's at equal steps ({cfg.steps}): "
        f"blend/acnmp = {ratio[0]:.3f} (base), {ratio[1]:.3f} (arm) -> "
        f"{'met' if max(ratio) <= 0.5 else 'not met'}; better than the ProMP baseline: "
        f"base {'yes' if promp_better[0] else 'no'}, arm {'yes' if promp_better[1] else 'no'}.",
        "The paper's MSE units are not stated; ours are metres/radians squared, so compare ratios.",
        "",
    ]
    # Why a goal is missed: a test error as large as on the training tasks is a failure to fit,
    # and one no smaller than the mean demonstration's means the observations went unused.
    fit = {m: transfer_mse(predictors[m], train_demos, robots) for m in ("blend", "promp")}
    vs_mean = [summary["blend"][i] / summary[MEAN_DEMO][i] for i in range(2)]
    lines += [
        f"Why: against the {MEAN_DEMO}, which ignores what it observes, blend's test MSE is "
        f"{vs_mean[0]:.2f}x (base) and {vs_mean[1]:.2f}x (arm) its error (at 1 or more it has not learnt how "
        f"that robot's path changes with the obstacle). On its own {len(train_demos)} training tasks, "
        f"transferred the same way, blend's MSE is {fit['blend']['base']:.4g} (base) / "
        f"{fit['blend']['arm']:.4g} (arm), the ProMP's {fit['promp']['base']:.4g} / {fit['promp']['arm']:.4g}: "
        "where that is as large as the test error, the miss is in fitting the demonstrations, "
        "not in generalising to new ones.",
        "",
    ]
    spreads = {m: s.spread(len(s.steps) - 1) / max(s.spread(0), 1e-9) for m, s in snapshots.items()}
    plot_latents(snapshots, settings.out / "A_latent_pca.png")
    lines += [
        f"Latent PCA (Fig. 6): ![latents](A_latent_pca.png) — distance between the robots' latents of the "
        f"same phase, end of training relative to start: blend {spreads['blend']:.2f}, "
        f"binary {spreads['binary']:.2f} (smaller: a more common latent space).",
        "",
    ]
    _trajectory_plots(settings.out, "A", predictors["blend"], test_demos[0], robots, lines)
    return lines, goals


def _trajectory_plots(out: Path, name: str, model, demo, robots, lines: list[str]) -> None:
    from corr_transfer.demo.transfers import PAPER_OBSERVATIONS, observe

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


class WorstSource(NamedTuple):
    """B's Why line, the source it is about, and each target's cup error (cm) when planned by its own
    demonstrator at the place a linear regression reads from that source's observations."""

    text: str
    source: str
    planned_at_probe_cm: dict[str, float]


def _worst_source(
    exp,
    model,
    runs: list[TransferRun],
    train_demos,
    test_demos,
    robots,
    diagnosed_tasks: int | None = None,
    progress: bool = False,
) -> WorstSource:
    """Why B's targets miss: the source whose transfers miss most, the targets' errors without it,
    its transfers on its own training tasks (as bad there: fitting, not generalising; the first
    `diagnosed_tasks` are executed), how well each source's observations place the test cups, and
    whether the targets could be placed from the place they tell."""
    blend = [r for r in runs if r.method == "blend"]

    def mean_cm(group: list[TransferRun]) -> float:
        return 100 * float(np.mean([r.outcome.goal_error_m for r in group]))

    source_cm = {s: mean_cm([r for r in blend if r.source == s]) for s in robots.names}
    worst = max(robots.names, key=source_cm.get)
    others = [n for n in robots.names if n != worst]
    without = {t: mean_cm([r for r in blend if r.target == t and r.source != worst]) for t in robots.names}
    train_tasks = {t.label: t for t in exp.train_tasks()}
    diagnosed = train_demos[:diagnosed_tasks]
    on_train = [
        r
        for d in progress_bar(diagnosed, desc="why: training tasks", disable=not progress, unit="task")
        for r in transfer_and_execute(exp, model, "blend", train_tasks[d.task], d, worst)
    ]
    trained = {t: mean_cm([r for r in on_train if r.target == t]) for t in others}
    tested = {t: mean_cm([r for r in blend if r.source == worst and r.target == t]) for t in others}
    # Each source's states at the observation phases, (training, test) rows: the three probes below share them.
    observed = {s: (observed_features(train_demos, s), observed_features(test_demos, s)) for s in robots.names}
    planned_text, planned_cm = _planned_at_probe(exp, train_demos, test_demos, observed[worst], worst, progress)
    text = (
        f"Why: the source whose transfers miss most is {worst} ({source_cm[worst]:.1f} cm mean). Without its "
        "transfers the targets' mean cup errors would be "
        + ", ".join(f"{t} {v:.1f}" for t, v in without.items())
        + " cm. "
        f"Transferred from {worst} on its own {len(diagnosed)} training tasks the errors are "
        + ", ".join(f"{t} {trained[t]:.1f}" for t in others)
        + " cm (test places: "
        + ", ".join(f"{t} {tested[t]:.1f}" for t in others)
        + " cm): "
        + _fitting_or_generalising(np.mean(list(trained.values())), np.mean(list(tested.values())), "places")
        + " "
        + _cup_probe(exp, train_demos, test_demos, observed, worst, source_cm)
        + " "
        + _distance_against_bearing(exp, train_demos, observed, worst)
        + " "
        + planned_text
    )
    return WorstSource(text, worst, planned_cm)


def _cup_probe(
    exp,
    train_demos,
    test_demos,
    observed: dict[str, tuple[np.ndarray, np.ndarray]],
    worst: str,
    source_cm: dict[str, float],
) -> str:
    """Whether the worst source's observations tell the cup places apart (demo/probes.py), against the
    least telling of the other sources and how well blend transfers from that one (source_cm).
    observed: each source's observed features of the training and the test demonstrations."""
    train_y, test_y = (np.array([exp.task(d.task).cup for d in demos]) for demos in (train_demos, test_demos))
    probe = {
        s: 100 * float(np.mean(linear_probe_errors(train_x, train_y, test_x, test_y)))
        for s, (train_x, test_x) in observed.items()
    }
    vague = max((s for s in probe if s != worst), key=probe.get)
    if probe[worst] <= 1.5 * probe[vague]:
        verdict = (
            f"{worst}'s tell them about as well as {vague}'s, from which blend's transfers miss by "
            f"{source_cm[vague]:.1f} cm, so blend does not carry into the latent what {worst}'s tell"
        )
    else:
        verdict = f"{worst}'s tell them less well than any other source's: part of its miss is in what it observes"
    places = ", ".join(f"{s} {v:.1f}" for s, v in probe.items())
    return (
        f"A ridge regression from each source's {len(PAPER_OBSERVATIONS)} observations to the cup's place, "
        f"fitted on the training demonstrations, places the test cups within {places} cm (mean): {verdict}."
    )


def _distance_against_bearing(exp, train_demos, observed: dict[str, tuple[np.ndarray, np.ndarray]], worst: str) -> str:
    """How strongly each source's observations change with the cup's distance from the goal, against
    its bearing (demo/probes.py observation_slopes), over the steps the training places take in each:
    a source that shows the distance only as small differences of its observations is read less well."""
    offsets = np.array([np.subtract(exp.task(d.task).cup, exp.task(d.task).goal) for d in train_demos])
    params = np.column_stack(
        [np.degrees(np.arctan2(offsets[:, 1], offsets[:, 0])), 100 * np.hypot(offsets[:, 0], offsets[:, 1])]
    )
    bearings, distances = (np.unique(np.round(params[:, k], 1)) for k in (0, 1))
    if len(bearings) < 2 or len(distances) < 2:  # nothing to compare against
        return ""
    bearing_step, distance_step = float(np.diff(bearings).min()), float(np.ptp(distances))
    ratio = {}
    for s, (train_x, _) in observed.items():
        per_degree, per_cm = observation_slopes(train_x, params)
        ratio[s] = per_cm * distance_step / (per_degree * bearing_step)
    faintest_other = min(v for s, v in ratio.items() if s != worst)
    if ratio[worst] < 0.5 * faintest_other:
        verdict = (
            f"{worst}'s show it {faintest_other / ratio[worst]:.1f} times more faintly than any other "
            "source's, so the model must read it from small differences of its observations"
        )
    else:
        verdict = f"{worst}'s show it about as strongly as the others'"
    return (
        "Against the bearing, how strongly each source's observations show the cup's distance from the goal "
        f"(least-squares slopes over the training places, the {distance_step:.0f} cm between their distances "
        f"against the {bearing_step:.0f} deg between neighbouring bearings; 1: as strongly): "
        + ", ".join(f"{s} {v:.2f}" for s, v in ratio.items())
        + f": {verdict}."
    )


def _planned_at_probe(
    exp, train_demos, test_demos, observed: tuple[np.ndarray, np.ndarray], worst: str, progress: bool = False
) -> tuple[str, dict[str, float]]:
    """Whether reading the cup's place from the worst source's observations as well as the linear probe
    does would be enough: each other target's own demonstrator plans for the place the probe reads from
    them, and that plan is executed on the real cup (no learned model in the loop). The sentence, and
    each target's mean cup error so (cm). observed: the worst source's observed features of the
    training and the test demonstrations."""
    train_y = np.array([exp.task(d.task).cup for d in train_demos])
    read = linear_probe(observed[0], train_y, observed[1])
    tasks = [exp.task(d.task) for d in test_demos]
    off = 100 * np.linalg.norm(read - np.array([t.cup for t in tasks]), axis=1)
    outcomes: dict[str, list] = {}
    jobs = [(target, task, place) for target in exp.robot_names if target != worst for task, place in zip(tasks, read)]
    for target, task, place in progress_bar(jobs, desc="why: plan at the probe's place", disable=not progress):
        times, states = exp.reference(replace(task, cup=(float(place[0]), float(place[1]))), target)
        outcomes.setdefault(target, []).append(exp.execute(task, target, times, states))
    spread = f"{off.min():.1f}" if len(off) == 1 else f"{off.min():.1f}-{off.max():.1f}"
    error_cm = {t: 100 * float(np.mean([o.goal_error_m for o in group])) for t, group in outcomes.items()}
    over = [t for t, error in error_cm.items() if error >= 100 * B_GOAL_ERROR_M]
    if over:
        verdict = (
            f"{', '.join(over)} {'lands' if len(over) == 1 else 'land'} 3 cm or more off even so: a transfer "
            f"from {worst} into {'it' if len(over) == 1 else 'them'} needs the place read more precisely than a "
            "linear regression on the same demonstrations reads it"
        )
    else:
        verdict = f"every target lands within 3 cm so: what {worst}'s observations tell is enough for them"
    return (
        f"Planned by each target's own demonstrator at the place that regression reads from {worst}'s "
        f"observations ({spread} cm off) and executed on the real cup, the cups end "
        + ", ".join(f"{t} {error_cm[t]:.1f} ({sum(cup_missed(o) for o in g)} missed)" for t, g in outcomes.items())
        + f" cm from the goal: {verdict}."
    ), error_cm


def _fitting_or_generalising(trained: float, tested: float, tasks: str) -> str:
    """The verdict on a miss, from the same error on training tasks and on test `tasks`."""
    if trained >= 0.5 * tested:
        return (
            "at least half as large on tasks it was trained on, so its error is one of fitting (blend does not "
            f"reproduce even the transfers it was trained on), not of generalising to new {tasks}."
        )
    return f"under half as large on the tasks it was trained on, so its error is one of generalising to new {tasks}."


def experiment_b(settings: DemoSettings) -> tuple[list[str], list[Goal]]:
    data = experiment_data("B", settings)
    exp, robots, train_demos, test_demos, tasks, folder = data
    checkpoints: list[tuple[int, dict]] = []
    cfg = build(TrainConfig, preset_training("B", settings.steps))
    steps = cfg.steps
    # Evaluations come every eval_every steps, which need not divide these marks: keep the
    # first evaluation at or past each mark, and the last one.
    marks = [steps * (i + 1) // settings.checkpoints for i in range(settings.checkpoints)]

    def keep(step: int, model) -> None:
        if marks and (step >= marks[0] or step == steps):
            while marks and step >= marks[0]:
                marks.pop(0)
            checkpoints.append((step, copy.deepcopy(model.network.state_dict())))

    model, info = _train("blend", data, settings, keep)
    save_model(model, settings.out / "B_blend.safetensors")
    plot_training(info["history"], settings.out / "B_blend.loss.png", title="experiment B, blend")
    predictors = {"blend": model}  # the ProMP baseline is section B-promp, run beside this one
    # B-promp, on the other worker, has most likely executed the ceiling by now (demo/ceiling.py).
    runs = _transfer_all(exp, predictors, test_demos, tasks, settings) + demonstrated_runs(
        exp, folder, test_demos, robots, settings.progress
    )
    why_line = _worst_source(exp, model, runs, train_demos, test_demos, robots, settings.task_cap, settings.progress)
    lines = [
        "## B: different paths, four robots (cup retrieval)",
        "",
        f"{len(train_demos)} training demonstrations; {len(test_demos)} test cup positions not seen in "
        f"training; every robot observed at the paper's 4 phases and transferred to each of the 3 others "
        f"({len(test_demos) * 3} runs per target robot and method). Score: the cup's final distance from "
        "the goal after the target executes the generated trajectory. Goal: mean under 3 cm per target.",
        "",
        preset_text("B", steps, "places"),
        "",
        f"blend here trains for {steps} steps in batches of {cfg.batch_size} (the means by squared error for "
        f"the first {cfg.mse_warmup}, its learning rate falling to 0 over the last {cfg.lr_decay:.0%}) with "
        f"three changes to the paper's method: states are normalised as `{cfg.normalization}` (deviations from "
        "the mean demonstration, scaled by the spread between demonstrations); mixup mixes each demonstration "
        f"only with its {cfg.mixup_neighbours} nearest (so that a mixture stays close to a real task); and each "
        f"encoder pools its observations `{cfg.aggregation}` (by learned weights instead of a plain mean, so "
        "that the observations that tell the cup's place apart are not diluted by those that are the same "
        "for every task).",
        "",
        *command_line(info),
        "Beside them, each target executing its own demonstration of the test task (resampled to the "
        "100 points a generated trajectory has): what that misses is lost to the controller and the "
        "simulator, what blend misses beyond it is the model's. A missed cup is a run that never "
        "moved the cup (a grasp, hook or push that passed it by).",
        "",
        "| target robot | blend cup error cm (mean / max) | blend: cups missed "
        "| demonstrated cup error cm (mean / max) | goal met |",
        "|---|---|---|---|---|",
    ]
    goals = []
    for target in robots.names:
        cells, missed = {}, 0
        for method in (*predictors, "demonstrated"):
            group = [r.outcome for r in runs if r.method == method and r.target == target]
            errs = [o.goal_error_m for o in group]
            cells[method] = (np.mean(errs), np.max(errs))
            if method == "blend":
                missed = sum(cup_missed(o) for o in group), len(group)
        blend = cells["blend"][0]
        why = f"; {missed[0]} of {missed[1]} runs missed the cup" if missed[0] else ""
        planned = why_line.planned_at_probe_cm.get(target, 0.0)
        if planned >= 100 * B_GOAL_ERROR_M:
            why += (
                f"; from {why_line.source}, even its own demonstrator planned at the place a linear regression "
                f"reads from {why_line.source}'s observations lands {planned:.1f} cm off"
            )
        goals.append(b_goal(target, blend, cells["demonstrated"][0], why))
        lines.append(
            f"| {target} | {_cm_pair(cells['blend'])} | {missed[0]}/{missed[1]} | "
            f"{_cm_pair(cells['demonstrated'])} | "
            f"{'yes' if blend < B_GOAL_ERROR_M else 'no, by ' + _over(blend - B_GOAL_ERROR_M)} |"
        )
    lines += [
        "",
        "Per robot pair (blend, mean cup error cm; rows: source, columns: target):",
        "",
        "| source \\ target | " + " | ".join(robots.names) + " |",
        "|---" * (len(robots) + 1) + "|",
    ]
    for source in robots.names:
        row = []
        for target in robots.names:
            errs = [
                r.outcome.goal_error_m
                for r in runs
                if r.method == "blend" and r.source == source and r.target == target
            ]
            row.append(_cm(np.mean(errs)) if errs else "-")
        lines.append(f"| {source} | " + " | ".join(row) + " |")
    lines += ["", why_line.text]
    # Why grasps miss: where blend's generated trajectory closes the gripper (forward kinematics)
    # against where the demonstration closes it, in the table plane.
    truth_close = {}
    closing_off: dict[str, list[float]] = {}
    demos = {d.task: d for d in test_demos}
    for r in runs:
        if r.method != "blend":
            continue
        key = (r.task, r.target)
        if key not in truth_close:
            truth_close[key] = exp.closing_point(tasks[r.task], r.target, demos[r.task].trajectories[r.target].states)
        generated = exp.closing_point(tasks[r.task], r.target, r.trajectory.mean)
        if truth_close[key] is not None:
            off = np.inf if generated is None else float(np.linalg.norm(generated[:2] - truth_close[key][:2]))
            closing_off.setdefault(r.task, []).append(off)
    lines += [
        "",
        "Per test place (blend, the 12 transfers into it; distance: to the nearest training place; "
        "closing point: how far from the demonstrated one the generated trajectories of the grasping arms "
        "close their gripper, mean, in the table plane; a grasp tolerates about 1-2 cm):",
        "",
        "| test place | cup x, y m | distance cm | mean cup error cm | cups missed | closing point off cm |",
        "|---|---|---|---|---|---|",
    ]
    train_cups = np.array([t.cup for t in exp.train_tasks()])
    for demo in test_demos:
        cup = np.array(tasks[demo.task].cup)
        group = [r.outcome for r in runs if r.method == "blend" and r.task == demo.task]
        off = closing_off.get(demo.task)
        lines.append(
            f"| {demo.task} | {cup[0]:.3f}, {cup[1]:.3f} | "
            f"{_cm(np.linalg.norm(train_cups - cup, axis=1).min())} | "
            f"{_cm(np.mean([o.goal_error_m for o in group]))} | {sum(cup_missed(o) for o in group)} | "
            f"{_cm(np.mean(off)) if off else '-'} |"
        )
    lines.append("")
    # Fig. 11: final cup error as training goes on, base <-> grasping arm.
    progress = []
    pairs = (("base", "grasp_arm"), ("grasp_arm", "base"))
    for step, state in progress_bar(checkpoints, desc="error vs step", disable=not settings.progress):
        if step == steps:  # the trained model itself: its transfers were executed above
            errs = [r.outcome.goal_error_m for r in runs if r.method == "blend" and (r.source, r.target) in pairs]
        else:
            model.network.load_state_dict(state)
            errs = [
                r.outcome.goal_error_m
                for demo in test_demos
                for source, target in pairs
                for r in transfer_and_execute(exp, model, "blend", tasks[demo.task], demo, source, targets=[target])
            ]
        progress.append((step, float(np.mean(errs)), float(np.std(errs))))
    model.network.load_state_dict(checkpoints[-1][1])  # back to the trained model (the last checkpoint)
    plot_progress(progress, info["history"], settings.out / "B_error_vs_step.png")
    lines += [
        "Final cup error against training step (Fig. 11, base <-> grasp_arm): ![error vs step](B_error_vs_step.png)",
        "",
        "| step | mean cup error cm | std cm |",
        "|---|---|---|",
    ]
    lines += [f"| {s} | {_cm(m)} | {_cm(sd)} |" for s, m, sd in progress]
    lines.append("")
    demo = test_demos[0]
    src_run = exp.execute(
        tasks[demo.task],
        "base",
        demo.trajectories["base"].stamps - demo.trajectories["base"].stamps[0],
        demo.trajectories["base"].states,
        snapshot=True,
    )
    tgt = transfer_and_execute(
        exp, predictors["blend"], "blend", tasks[demo.task], demo, "base", targets=["kuka"], snapshot=True
    )[0]
    plot_snapshots(
        [
            ("source: base (demonstrated)", src_run.image),
            (f"target: kuka (transferred), cup error {_cm(tgt.outcome.goal_error_m)} cm", tgt.outcome.image),
        ],
        settings.out / "B_snapshots.png",
    )
    lines += ["Simulator snapshots, same test task, at the end: ![snapshots](B_snapshots.png)", ""]
    return lines, goals


def experiment_c(settings: DemoSettings) -> tuple[list[str], list[Goal]]:
    data = experiment_data("C", settings)
    exp, robots, train_demos, test_demos, tasks, folder = data
    cfg = build(TrainConfig, preset_training("C", settings.steps))
    model, info = _train("blend", data, settings)
    save_model(model, settings.out / "C_blend.safetensors")
    plot_training(info["history"], settings.out / "C_blend.loss.png", title="experiment C, blend")
    predictors = {"blend": model, "promp": JointProMP(robots).fit(train_demos)}
    runs = _transfer_all(exp, predictors, test_demos, tasks, settings) + demonstrated_runs(
        exp, folder, test_demos, robots, settings.progress
    )
    directions = ", ".join(f"{tasks[d.task].desired_angle_deg:.1f}" for d in test_demos)
    lines = [
        "## C: different complexity (cup pushed or pulled in different directions)",
        "",
        f"{len(train_demos)} training directions; tests at {directions} degrees.",
        "",
        preset_text("C", cfg.steps, "directions"),
        "",
        f"blend here trains for {cfg.steps} steps in batches of {cfg.batch_size} (the means by squared error "
        f"for the first {cfg.mse_warmup}, its learning rate falling to 0 over the last {cfg.lr_decay:.0%}), "
        f"and {cfg.mixup:.0%} of its samples mix a direction with one of its {cfg.mixup_neighbours} neighbours "
        f"(mixup); its decoders get sin and cos of the phase at {cfg.phase_features} frequencies besides the "
        "phase, so that they can follow the base's sharp turn onto its push line; beside each encoder and "
        f"decoder runs a linear path whose weights vary with the phase over {cfg.linear_paths} bumps, as in A.",
        "",
        *command_line(info),
        "Table I (target: the base, source: the arm), on this run's test directions; beside each, the base "
        "executing its own demonstration of it:",
        "",
        "| case | desired deg | outcome deg | dir. error deg | pos. error cm | own demonstration: dir. error deg "
        "| own demonstration: pos. error cm |",
        "|---|---|---|---|---|---|---|",
    ]
    for i, demo in enumerate(test_demos, 1):
        o = next(r.outcome for r in runs if r.method == "blend" and r.task == demo.task and r.target == "base")
        own = next(r.outcome for r in runs if r.method == "demonstrated" and r.task == demo.task and r.target == "base")
        # A cup that did not move has no direction: its angle is that of simulator jitter.
        outcome = "not moved" if cup_missed(o) else f"{o.outcome_angle_deg:.2f}"
        lines.append(
            f"| {i} | {o.desired_angle_deg:.1f} | {outcome} | {o.direction_error_deg:.2f} | "
            f"{_cm(o.goal_error_m)} | {own.direction_error_deg:.2f} | {_cm(own.goal_error_m)} |"
        )
    lines += [
        "",
        "The paper's Table I, quoted as the paper's: its test directions were other ones (the demo's "
        "earlier test directions, on which C's preset was chosen), so its rows are not matched to ours.",
        "",
        "| paper case | desired deg | outcome deg | dir. error deg | pos. error cm |",
        "|---|---|---|---|---|",
    ]
    lines += [
        f"| {i} | {desired:.0f} | {outcome} | {error} | {_cm(position)} |"
        for i, (desired, outcome, error, position) in enumerate(PAPER_TABLE_I, 1)
    ]
    lines += [
        "",
        "| method | target | mean dir. error deg | mean pos. error cm | goal (< 2 deg, < 4 cm) |",
        "|---|---|---|---|---|",
    ]
    goals = []

    def means(method: str, target: str) -> tuple[float, float, int, int]:
        group = [r.outcome for r in runs if r.method == method and r.target == target]
        return (
            float(np.mean([o.direction_error_deg for o in group])),
            float(np.mean([o.goal_error_m for o in group])),
            sum(cup_missed(o) for o in group),
            len(group),
        )

    for method in (*predictors, "demonstrated"):
        for target in robots.names:
            d, e, missed, count = means(method, target)
            if method == "blend":
                own_d, own_e, _, _ = means("demonstrated", target)
                why = f"; {missed} of {count} runs missed the cup" if missed else ""
                goals += c_goals(target, d, e, own_d, own_e, why)
            lines.append(f"| {method} | {target} | {d:.2f} | {_cm(e)} | {'met' if d < 2 and e < 0.04 else 'not met'} |")
    lines += [
        "",
        "Paper (mobile robot): mean directional error 2.2 deg, positional error 4.6 cm.",
        "",
        _c_training_fit(exp, model, runs, train_demos[: settings.task_cap], robots),
        "",
    ]
    # A push's direction is set by where it starts (the base's pose at the end of its approach,
    # 12 of the demonstration's 16 s) and its length by where it ends: compare the generated poses
    # there with the demonstrated ones (the heading at the start, the distance along the push at the end).
    demos = {d.task: d for d in test_demos}
    offsets, headings, further = [], [], []
    ends = np.array([PUSH_START_PHASE, 1.0])
    for r in runs:
        if r.method == "blend" and r.target == "base":
            truth = demos[r.task].trajectories["base"].at_phases(ends)
            gen = np.stack([np.interp(ends, r.trajectory.phases, r.trajectory.mean[:, k]) for k in range(3)], axis=1)
            offsets.append(float(np.linalg.norm(gen[0, :2] - truth[0, :2])))
            headings.append(abs(np.degrees(wrap_angle(gen[0, 2] - truth[0, 2]))))
            heading = np.array([np.cos(truth[1, 2]), np.sin(truth[1, 2])])
            further.append(float((gen[1, :2] - truth[1, :2]) @ heading))
    own_d = means("demonstrated", "base")[0]
    lines += [
        f"Where the base's push starts (phase {PUSH_START_PHASE:.2f}), blend's generated base pose is "
        f"{_cm(np.mean(offsets))} cm (mean; max {_cm(np.max(offsets))}) from the demonstrated one and heads "
        f"{np.mean(headings):.1f} deg (mean; max {np.max(headings):.1f}) off its heading: the push direction "
        f"follows from that pose. At the end it stands {_cm(np.mean(further))} cm (mean) further along the "
        f"push than the demonstrated final pose (positive: the cup is pushed past the goal). Executing its own "
        f"demonstration the base pushes {own_d:.2f} deg off on average: the simulator and controller are not "
        "what limits it.",
        "",
    ]
    _trajectory_plots(settings.out, "C", model, test_demos[0], robots, lines)
    return lines, goals


def _c_training_fit(exp, model, runs: list[TransferRun], train_demos, robots) -> str:
    """Why C's targets miss: blend's transfers re-executed on its own training directions."""
    train_tasks = {t.label: t for t in exp.train_tasks()}
    on_train = [
        r
        for d in train_demos
        for s in robots.names
        for r in transfer_and_execute(exp, model, "blend", train_tasks[d.task], d, s)
    ]

    def errors(group: list[TransferRun], target: str) -> tuple[float, float]:
        outcomes = [r.outcome for r in group if r.method == "blend" and r.target == target]
        return (
            float(np.mean([o.direction_error_deg for o in outcomes])),
            float(np.mean([o.goal_error_m for o in outcomes])),
        )

    parts = []
    for target in robots.names:
        (train_d, train_e), (test_d, test_e) = errors(on_train, target), errors(runs, target)
        worst = max((r for r in on_train if r.target == target), key=lambda r: r.outcome.direction_error_deg)
        parts.append(
            f"Target {target}: {train_d:.2f} deg / {_cm(train_e)} cm (test: {test_d:.2f} deg / "
            f"{_cm(test_e)} cm; worst training direction {worst.outcome.desired_angle_deg:.0f} deg, "
            f"{worst.outcome.direction_error_deg:.1f} deg off), "
            + _fitting_or_generalising(train_d, test_d, "directions")
        )
    return (
        f"Why: blend's transfers re-executed on its own {len(train_demos)} training direction(s), from either "
        "robot as source, against the test directions. " + " ".join(parts)
    )


def experiment_b_promp(settings: DemoSettings) -> tuple[list[str], list[Goal]]:
    """B's classical baseline, the joint ProMP, on the same test places: a section of its own so
    that it runs beside B's training in the other worker (B is the demo's critical path)."""
    data = experiment_data("B", settings)
    exp, robots, train_demos, test_demos, tasks, folder = data
    # First, for B's table: executed here, beside B's training, and cached for B (demo/ceiling.py).
    demonstrated_runs(exp, folder, test_demos, robots, settings.progress)
    runs = _transfer_all(exp, {"promp": JointProMP(robots).fit(train_demos)}, test_demos, tasks, settings)
    lines = [
        "### B: the joint ProMP baseline",
        "",
        "The same test places, sources and execution as blend above; the ProMP is fitted on the same 7 "
        "demonstrations and conditioned on the source's 4 observations.",
        "",
        "| target robot | ProMP cup error cm (mean / max) | ProMP: cups missed |",
        "|---|---|---|",
    ]
    for target in robots.names:
        group = [r.outcome for r in runs if r.target == target]
        errs = [o.goal_error_m for o in group]
        lines.append(
            f"| {target} | {_cm_pair((np.mean(errs), np.max(errs)))} | "
            f"{sum(cup_missed(o) for o in group)}/{len(group)} |"
        )
    return lines + [""], []


EXPERIMENT_SECTIONS = {"A": experiment_a, "B": experiment_b, "B-promp": experiment_b_promp, "C": experiment_c}
