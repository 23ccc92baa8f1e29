"""The demo's section on real data from another group: ACNMP experiment 4.

Bags are written from the embedded copy, read back, trained on (blend with `--recipe auto`, and the
baselines), and the 3-DOF -> 4-DOF test transfer scored against simple predictors.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

import numpy as np

from corr_transfer.data import external
from corr_transfer.data.dataset import read_dataset
from corr_transfer.demo.runner import auto_text, choice_row, train_auto
from corr_transfer.model.checkpoint import save_model
from corr_transfer.model.promp_baseline import JointProMP
from corr_transfer.plots import plot_training, plot_transfer

if TYPE_CHECKING:
    from corr_transfer.demo.runner import DemoSettings
    from corr_transfer.model.correspondence import CorrespondenceModel


def simple_predictors(data: external.AcnmpExperiment4) -> dict[str, float]:
    """The README's simple predictors on the test transfer, recomputed here."""
    truth = data.test.trajectories["arm4"].states
    train4 = np.stack([d.trajectories["arm4"].states for d in data.train])
    train3 = np.stack([d.trajectories["arm3"].states for d in data.train])
    obs = external.TEST_OBSERVATION_STEPS
    src = data.test.trajectories["arm3"].states[obs]
    nearest = int(np.argmin(((train3[:, obs] - src) ** 2).sum(axis=(1, 2))))
    # Ridge regression from the 11 observations to the whole 4-DOF trajectory.
    x = train3[:, obs].reshape(len(train3), -1)
    y = train4.reshape(len(train4), -1)
    xm, ym = x.mean(0), y.mean(0)
    xc = x - xm
    w = np.linalg.solve(xc.T @ xc + 0.01 * np.eye(xc.shape[1]), xc.T @ (y - ym))
    ridge = ((src.reshape(-1) - xm) @ w + ym).reshape(truth.shape)
    return {
        "mean of training demos": float(((train4.mean(0) - truth) ** 2).mean()),
        "ridge regression (lambda=0.01)": float(((ridge - truth) ** 2).mean()),
        "nearest training demo": float(((train4[nearest] - truth) ** 2).mean()),
    }


def external_transfer(
    model: CorrespondenceModel | JointProMP, data: external.AcnmpExperiment4
) -> tuple[np.ndarray, np.ndarray]:
    """3-DOF -> 4-DOF test transfer on the original 11 observation points: (mean, std) on the test phases."""
    src = data.test.trajectories["arm3"]
    obs = external.TEST_OBSERVATION_STEPS
    phases = data.test.trajectories["arm4"].phases
    return model.predict({"arm3": (src.phases[obs], src.states[obs])}, phases, robots=["arm4"])["arm4"]


def external_transfer_mse(model: CorrespondenceModel | JointProMP, data: external.AcnmpExperiment4) -> float:
    mean, _ = external_transfer(model, data)
    return float(((mean - data.test.trajectories["arm4"].states) ** 2).mean())


def run_external(settings: DemoSettings) -> tuple[list[str], list, list[str]]:
    """Train on the ACNMP experiment-4 bags and report the 3 -> 4 DOF transfer error: (report lines,
    no goals, the row of what `--recipe auto` chose)."""
    out = settings.out
    data = external.load()
    bags = settings.cache / "acnmp_experiment4"
    if not bags.is_dir():
        external.write_bags(data, bags)
    demos = read_dataset(bags, data.robots)
    lines = [
        "## ACNMP experiment 4 (real data from another group)",
        "",
        f"{len(demos)} paired demonstrations read from {bags}; transfer 3-DOF -> 4-DOF on the test task,",
        "conditioned on its 11 original observation points; mean squared joint error (rad^2).",
        "",
        "| predictor | test MSE | train s | model kept |",
        "|---|---|---|---|",
    ]
    # blend only: the method comparison is experiment A's; three trainings here took half the demo's time.
    for method in ("blend",):
        t0 = time.perf_counter()
        model, info = train_auto(
            "external", demos, data.robots, bags, settings, model_file=f"acnmp4_{method}.safetensors"
        )
        seconds = time.perf_counter() - t0
        save_model(model, out / f"acnmp4_{method}.safetensors")
        plot_training(info["history"], out / f"acnmp4_{method}.loss.png", title=f"ACNMP exp. 4, {method}")
        mse = external_transfer_mse(model, data)
        if method == "blend":
            mean, std = external_transfer(model, data)
            src, truth = data.test.trajectories["arm3"], data.test.trajectories["arm4"]
            obs = external.TEST_OBSERVATION_STEPS
            plot_transfer(
                truth.phases,
                truth.states,
                mean,
                std,
                list(data.robots["arm4"].joints),
                out / "acnmp4_transfer.png",
                f"3-DOF -> 4-DOF transfer (blend), test MSE {mse:.4f} rad^2",
                observed=(src.phases[obs], src.states[obs], list(data.robots["arm3"].joints)),
                source_label="3-DOF",
            )
        chosen = info["choice"]["chosen"]
        kept = f"{chosen} (auto)" + (f", step {info['summary']['kept_step']}" if info["summary"]["kept_step"] else "")
        lines.append(f"| {method} | {mse:.4f} | {seconds:.0f} | {kept} |")
        print(f"[demo] acnmp4 {method}: test MSE {mse:.4f} ({seconds:.0f} s)")
    promp = JointProMP(data.robots).fit(demos)
    lines.append(f"| joint ProMP (movement_primitives) | {external_transfer_mse(promp, data):.4f} | - | - |")
    for name, mse in simple_predictors(data).items():
        lines.append(f"| {name} | {mse:.4f} | - | - |")
    lines += [
        "",
        "One test task is few, and this one lies close to the mean of the others. "
        "`benchmarks/bench_leave_one_out.py` leaves each of the 13 tasks out in turn and trains on "
        "the other 12 (the project README's benchmarks table has its figures).",
        "",
        *auto_text("external", info),
    ]
    return lines, [], [choice_row("external", info)]
