"""Experiment C, different complexity: a cup pushed (the base) or pulled (the arm) in different directions.

blend is trained (`--recipe auto`) and the ProMP fitted; the paper's Table I is quoted beside this run's, and each
target executing its own demonstration (demo/ceiling.py) shows what the simulator leaves to miss.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from corr_transfer.demo.ceiling import demonstrated_runs
from corr_transfer.demo.goals import Goal, c_goals, cm
from corr_transfer.demo.runner import (
    DemoSettings,
    auto_text,
    choice_row,
    experiment_data,
    fitting_or_generalising,
    train_auto,
    trajectory_plots,
    transfer_all,
)
from corr_transfer.demo.transfers import TransferRun, cup_missed, transfer_and_execute
from corr_transfer.model.checkpoint import save_model
from corr_transfer.model.promp_baseline import JointProMP
from corr_transfer.plots import plot_training
from corr_transfer.sim.core import wrap_angle
from corr_transfer.sim.demonstrators import BASE_APPROACH_S, BASE_PUSH_S

if TYPE_CHECKING:
    from corr_transfer.data.demonstration import Demonstration
    from corr_transfer.model.correspondence import CorrespondenceModel
    from corr_transfer.robots import RobotSet
    from corr_transfer.sim.experiments import CupTask, Experiment

# Where the base's scripted push starts: after its approach (sim/demonstrators.push_poses).
PUSH_START_PHASE = BASE_APPROACH_S / (BASE_APPROACH_S + BASE_PUSH_S)
# The paper's Table I, in its order: (desired deg, outcome deg, dir. error deg, pos. error m).
PAPER_TABLE_I = (
    (30, 26.739, 3.261, 0.0226),
    (-60, -62.082, 2.082, 0.0587),
    (-30, -29.646, 0.354, 0.0514),
    (60, 63.176, 3.176, 0.0514),
)


def experiment_c(settings: DemoSettings) -> tuple[list[str], list[Goal], list[str]]:
    data = experiment_data("C", settings)
    exp, robots, train_demos, test_demos, tasks, folder = data
    model, info = train_auto("C", train_demos, robots, folder / "train", settings)
    save_model(model, settings.out / "C_blend.safetensors")
    plot_training(info["history"], settings.out / "C_blend.loss.png", title="experiment C, blend")
    predictors = {"blend": model, "promp": JointProMP(robots).fit(train_demos)}
    runs = transfer_all(exp, predictors, test_demos, tasks, settings) + demonstrated_runs(
        exp, folder, test_demos, robots, settings.progress
    )
    directions = ", ".join(f"{tasks[d.task].desired_angle_deg:.1f}" for d in test_demos)
    lines = [
        "## C: different complexity (cup pushed or pulled in different directions)",
        "",
        f"{len(train_demos)} training directions; tests at {directions} degrees.",
        "",
        *auto_text("C", info),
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
            f"{cm(o.goal_error_m)} | {own.direction_error_deg:.2f} | {cm(own.goal_error_m)} |"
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
        f"| {i} | {desired:.0f} | {outcome} | {error} | {cm(position)} |"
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
                covers = f"{len(test_demos)} test directions, {count} transfers"
                goals += c_goals(target, d, e, own_d, own_e, why, covers)
            lines.append(f"| {method} | {target} | {d:.2f} | {cm(e)} | {'met' if d < 2 and e < 0.04 else 'not met'} |")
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
        f"{cm(np.mean(offsets))} cm (mean; max {cm(np.max(offsets))}) from the demonstrated one and heads "
        f"{np.mean(headings):.1f} deg (mean; max {np.max(headings):.1f}) off its heading: the push direction "
        f"follows from that pose. At the end it stands {cm(np.mean(further))} cm (mean) further along the "
        f"push than the demonstrated final pose (positive: the cup is pushed past the goal). Executing its own "
        f"demonstration the base pushes {own_d:.2f} deg off on average: the simulator and controller are not "
        "what limits it.",
        "",
    ]
    trajectory_plots(settings.out, "C", model, test_demos[0], robots, lines)
    return lines, goals, [choice_row("C", info)]


def _c_training_fit(
    exp: Experiment[CupTask],
    model: CorrespondenceModel,
    runs: list[TransferRun],
    train_demos: list[Demonstration],
    robots: RobotSet,
) -> str:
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
            f"Target {target}: {train_d:.2f} deg / {cm(train_e)} cm (test: {test_d:.2f} deg / "
            f"{cm(test_e)} cm; worst training direction {worst.outcome.desired_angle_deg:.0f} deg, "
            f"{worst.outcome.direction_error_deg:.1f} deg off), "
            + fitting_or_generalising(train_d, test_d, "directions")
        )
    return (
        f"Why: blend's transfers re-executed on its own {len(train_demos)} training direction(s), from either "
        "robot as source, against the test directions. " + " ".join(parts)
    )
