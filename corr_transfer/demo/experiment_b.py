"""Experiment B, different paths: four robots retrieve a cup, each transferred to the three others.

Section B trains blend (`--recipe auto`) and scores it against each target executing its own demonstration (the
ceiling, demo/ceiling.py); section B-promp, its ProMP baseline, runs beside it in another worker.
"""

from __future__ import annotations

import copy
from typing import TYPE_CHECKING

import numpy as np

from corr_transfer.demo.ceiling import demonstrated_runs
from corr_transfer.demo.experiment_b_why import worst_source
from corr_transfer.demo.goals import B_GOAL_ERROR_M, Goal, b_goal, cm, miss_size
from corr_transfer.demo.plots import plot_progress, plot_snapshots
from corr_transfer.demo.runner import (
    DemoSettings,
    auto_text,
    choice_row,
    experiment_data,
    train_auto,
    transfer_all,
)
from corr_transfer.demo.transfers import cup_missed, transfer_and_execute
from corr_transfer.model.checkpoint import save_model
from corr_transfer.model.promp_baseline import JointProMP
from corr_transfer.plots import plot_training
from corr_transfer.progress import progress_bar

if TYPE_CHECKING:
    from corr_transfer.model.correspondence import CorrespondenceModel


def _cm_pair(mean_max: tuple[float, float]) -> str:
    return f"{cm(mean_max[0])} / {cm(mean_max[1])}"


def experiment_b(settings: DemoSettings) -> tuple[list[str], list[Goal], list[str]]:
    data = experiment_data("B", settings)
    exp, robots, train_demos, test_demos, tasks, folder = data
    # The refit's network at its evaluations (the search decides how many steps it runs), thinned to a few.
    kept: dict[int, dict] = {}

    def keep(step: int, model: CorrespondenceModel) -> None:
        kept[step] = copy.deepcopy(model.network.state_dict())
        if len(kept) > 4 * settings.checkpoints:  # every other one dropped, the newest kept: memory stays small
            for old in sorted(kept)[:-1][::2]:
                del kept[old]

    model, info = train_auto("B", train_demos, robots, folder / "train", settings, keep)
    steps = max(kept, default=0)  # 0: a closed-form head, which trains no network
    # Evaluations need not fall on these marks: the first kept one at or past each mark, and the last.
    marks = [steps * (i + 1) // settings.checkpoints for i in range(settings.checkpoints)] if steps else []
    checkpoints = (
        [(s, kept[s]) for s in sorted({min(k for k in kept if k >= m) for m in marks} | {steps})] if marks else []
    )
    save_model(model, settings.out / "B_blend.safetensors")
    plot_training(info["history"], settings.out / "B_blend.loss.png", title="experiment B, blend")
    predictors = {"blend": model}  # the ProMP baseline is section B-promp, run beside this one
    # B-promp, on the other worker, has most likely executed the ceiling by now (demo/ceiling.py).
    runs = transfer_all(exp, predictors, test_demos, tasks, settings) + demonstrated_runs(
        exp, folder, test_demos, robots, settings.progress
    )
    why_line = worst_source(exp, model, runs, train_demos, test_demos, robots, settings.task_cap, settings.progress)
    lines = [
        "## B: different paths, four robots (cup retrieval)",
        "",
        f"{len(train_demos)} training demonstrations; {len(test_demos)} test cup positions not seen in "
        f"training; every robot observed at the paper's 4 phases and transferred to each of the 3 others "
        f"({len(test_demos) * 3} runs per target robot and method). Score: the cup's final distance from "
        "the goal after the target executes the generated trajectory. Goal: mean under 3 cm per target.",
        "",
        *auto_text("B", info),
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
        covers = f"{len(test_demos)} test places, {missed[1]} transfers"
        goals.append(b_goal(target, blend, cells["demonstrated"][0], why, covers))
        lines.append(
            f"| {target} | {_cm_pair(cells['blend'])} | {missed[0]}/{missed[1]} | "
            f"{_cm_pair(cells['demonstrated'])} | "
            f"{'yes' if blend < B_GOAL_ERROR_M else 'no, by ' + miss_size(blend - B_GOAL_ERROR_M)} |"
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
            row.append(cm(np.mean(errs)) if errs else "-")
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
            f"{cm(np.linalg.norm(train_cups - cup, axis=1).min())} | "
            f"{cm(np.mean([o.goal_error_m for o in group]))} | {sum(cup_missed(o) for o in group)} | "
            f"{cm(np.mean(off)) if off else '-'} |"
        )
    lines.append("")
    # Fig. 11: final cup error as training goes on, base <-> grasping arm (a closed-form head has no steps).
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
    if progress:
        model.network.load_state_dict(checkpoints[-1][1])  # back to the trained model (the last checkpoint)
        plot_progress(progress, info["history"], settings.out / "B_error_vs_step.png")
        lines += [
            "Final cup error against training step (Fig. 11, base <-> grasp_arm): "
            "![error vs step](B_error_vs_step.png)",
            "",
            "| step | mean cup error cm | std cm |",
            "|---|---|---|",
        ]
        lines += [f"| {s} | {cm(m)} | {cm(sd)} |" for s, m, sd in progress]
    else:
        lines.append(
            f"Final cup error against training step (Fig. 11): none, the chosen model ({info['choice']['chosen']}) "
            "is fitted in closed form, without training steps."
        )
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
            (f"target: kuka (transferred), cup error {cm(tgt.outcome.goal_error_m)} cm", tgt.outcome.image),
        ],
        settings.out / "B_snapshots.png",
    )
    lines += ["Simulator snapshots, same test task, at the end: ![snapshots](B_snapshots.png)", ""]
    return lines, goals, [choice_row("B", info)]


def experiment_b_promp(settings: DemoSettings) -> tuple[list[str], list[Goal], list[str]]:
    """B's classical baseline, the joint ProMP, on the same test places: a section of its own so
    that it runs beside B's training in the other worker (B is the demo's critical path)."""
    data = experiment_data("B", settings)
    exp, robots, train_demos, test_demos, tasks, folder = data
    # First, for B's table: executed here, beside B's training, and cached for B (demo/ceiling.py).
    demonstrated_runs(exp, folder, test_demos, robots, settings.progress)
    runs = transfer_all(exp, {"promp": JointProMP(robots).fit(train_demos)}, test_demos, tasks, settings)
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
    return lines + [""], [], []
