"""Experiment A, same Cartesian path: a base and a 6-DOF arm around an obstacle.

blend (the main model, `--recipe auto`), binary and acnmp (the preset) are trained, the ProMP and the
mean demonstration fitted, every test task transferred both ways and executed; the paper's test MSEs
are quoted beside ours.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from corr_transfer.demo.goals import Goal, a_goals, cm
from corr_transfer.demo.latents import LatentSnapshots
from corr_transfer.demo.plots import plot_latents
from corr_transfer.demo.runner import (
    DemoSettings,
    auto_text,
    choice_row,
    command_line,
    experiment_data,
    preset_text,
    preset_training,
    train_auto,
    train_with_preset,
    trajectory_plots,
    transfer_all,
)
from corr_transfer.demo.transfers import MeanDemonstration, TransferRun, transfer_mse
from corr_transfer.model.checkpoint import save_model
from corr_transfer.model.config import TrainConfig
from corr_transfer.model.promp_baseline import JointProMP
from corr_transfer.plots import plot_training
from corr_transfer.settings import build

if TYPE_CHECKING:
    from collections.abc import Callable, Hashable, Sequence

    from corr_transfer.demo.transfers import TransferPredictor

MEAN_DEMO = "mean of training demos"  # the baseline that ignores the observations
PAPER_A = {"blend": (3.426, 2.971), "acnmp": (6.430, 6.841)}  # test MSE (mobile, joint), paper units


def _runs_table(runs: list[TransferRun], key: Callable[[TransferRun], Hashable]) -> dict:
    groups: dict = {}
    for run in runs:
        groups.setdefault(key(run), []).append(run)
    return groups


def _layers(sizes: Sequence[int]) -> str:
    return "-".join(str(n) for n in sizes)


def experiment_a(settings: DemoSettings) -> tuple[list[str], list[Goal], list[str]]:
    data = experiment_data("A", settings)
    exp, robots, train_demos, test_demos, tasks, _ = data
    cfg = build(TrainConfig, preset_training("A", settings.steps))
    lines = [
        "## A: same Cartesian path (base and 6-DOF arm around an obstacle)",
        "",
        f"{len(train_demos)} training and {len(test_demos)} test configurations; each test task is observed "
        "on one robot at the paper's 4 phases and transferred to the other, then executed in PyBullet.",
        "",
        preset_text("A", cfg.steps, "configurations", " of the baselines binary and acnmp"),
        "",
        f"binary and acnmp train alike: the means by squared error for {cfg.mse_warmup} of the "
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
    predictors: dict[str, TransferPredictor] = {}
    infos: dict[str, dict] = {}
    snapshots = {m: LatentSnapshots(test_demos[0]) for m in ("blend", "binary")}
    for method in ("blend", "binary", "acnmp"):
        snap = snapshots.get(method)
        if method == "blend":
            model, info = train_auto(
                "A", train_demos, robots, data.folder / "train", settings, snapshots["blend"].record
            )
        else:
            model, info = train_with_preset(method, data, settings, snap.record if snap else None)
        predictors[method], infos[method] = model, info
        save_model(model, settings.out / f"A_{method}.safetensors")
        plot_training(info["history"], settings.out / f"A_{method}.loss.png", title=f"experiment A, {method}")
    lines += command_line(infos["binary"], "acnmp trains by the same command with `--method acnmp`.")
    lines += auto_text("A", infos["blend"])
    if snapshots["blend"].steps[-1:] == [0]:  # a closed-form head: its network is never trained or used
        del snapshots["blend"]
    predictors["promp"] = JointProMP(robots).fit(train_demos)
    predictors[MEAN_DEMO] = MeanDemonstration(train_demos, robots)
    runs = transfer_all(exp, predictors, test_demos, tasks, settings)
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
            f"{cm(np.mean([r.outcome.path_error_m for r in base]))} | "
            f"{1000 * np.mean([r.outcome.path_error_m for r in arm]):.1f} | "
            f"{sum(bool(r.outcome.collided) for r in group)}/{len(group)} | "
            f"{f'{paper[0]} / {paper[1]}' if paper else '-'} |"
        )
    ratio = [summary["blend"][i] / summary["acnmp"][i] for i in range(2)]
    promp_better = [summary["blend"][i] < summary["promp"][i] for i in range(2)]
    covers = f"{len(test_demos)} test tasks, {len(test_demos)} transfers per robot"
    goals = a_goals(summary["blend"], summary["acnmp"], summary["promp"], covers)
    lines += [
        "",
        f"Goal: blend's error (`--recipe auto`) at most half of acnmp's (its preset, {cfg.steps} steps): "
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
        "Latent PCA (Fig. 6): ![latents](A_latent_pca.png) — distance between the robots' latents of the "
        "same phase, end of training relative to start: "
        + ", ".join(f"{m} {v:.2f}" for m, v in spreads.items())
        + " (smaller: a more common latent space)"
        + (
            "; blend's model is a closed-form head, whose common latent is its posterior weights "
            "(docs/method.md), not an encoder's, so only binary's are shown."
            if "blend" not in spreads
            else "."
        ),
        "",
    ]
    trajectory_plots(settings.out, "A", predictors["blend"], test_demos[0], robots, lines)
    return lines, goals, [choice_row("A", infos["blend"])]
