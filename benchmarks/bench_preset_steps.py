"""What a shorter training costs each experiment's preset, by cross-validation on its training tasks.

The demo's default run has a run-time goal (10 minutes on a 2-core machine) and most of its time is
training. Whether its presets can train for fewer steps is a question for the training data, not the
demo's test tasks: this scores each preset at its own step count and at shorter ones (the squared-error
warm-up and the learning-rate decay keep their shares, model/presets.py scaled_to) by K-fold
cross-validation over the experiment's training demonstrations only, with the search's own score (the
held-out transfer error, model/evaluation.py) at the last step, which is the model the demo keeps.
Side by side in one run, with each fold's training time:

    python benchmarks/bench_preset_steps.py --experiments A,B,C --fractions 1.0,0.8   # about 50 min
"""

from __future__ import annotations

import machine_load  # noqa: F401  (prints the load average at start and end)
import pinned  # noqa: F401  (first: the CPU kernels are pinned before numpy and torch load)

# isort: split
import argparse
import multiprocessing
import os
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from corr_transfer.data.dataset import dataset_digest
from corr_transfer.demo import eval_every
from corr_transfer.demo.runner import PRESETS, DemoSettings, experiment_data, preset_training
from corr_transfer.model.config import TrainConfig
from corr_transfer.model.presets import scaled_to
from corr_transfer.model.search import fold_curve, folds, held_out_parts
from corr_transfer.settings import build


def _fold(experiment: str, steps: int, held: list[int], cache: str, seed: int) -> tuple[float, float]:
    """(held-out transfer error at the last step, seconds) of one fold of `experiment`'s preset at `steps`."""
    import torch

    torch.set_num_threads(1)  # as the demo's sections train
    data = experiment_data(experiment, DemoSettings(steps=0, cache=Path(cache), progress=False))
    demos, robots = data.train_demos, data.robots
    values = scaled_to(preset_training(experiment), steps)
    config = build(
        TrainConfig,
        values,
        {"method": "blend", "seed": seed, "eval_every": eval_every(steps), "validation_fraction": 0.0},
    )
    grid = np.linspace(0.0, 1.0, config.grid_size)
    (_, held_demos, scales) = held_out_parts(demos, [held], robots.names, grid)[0]  # as the search scores a fold
    start = time.perf_counter()
    curve = fold_curve(demos, robots, config, held, held_demos, scales, grid, dataset_digest(demos, robots))
    return curve.error[max(curve.error)], time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--experiments", default="A,B,C")
    parser.add_argument("--fractions", default="1.0,0.8", help="step counts as shares of each preset's own")
    parser.add_argument("--folds", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0, help="the folds' and the trainings' seed")
    parser.add_argument("--cache", default=str(Path.home() / ".cache" / "corr_transfer"), help="dataset cache")
    parser.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    args = parser.parse_args()
    experiments = [e.strip() for e in args.experiments.split(",") if e.strip()]
    fractions = [float(f) for f in args.fractions.split(",")]
    unknown = [e for e in experiments if e not in PRESETS]
    if unknown:
        parser.error(f"--experiments: unknown {unknown} (choose from {', '.join(PRESETS)})")

    jobs = []
    for experiment in experiments:
        count = len(experiment_data(experiment, DemoSettings(steps=0, cache=Path(args.cache))).train_demos)
        own = int(preset_training(experiment)["steps"])
        for fraction in fractions:
            steps = max(1, round(own * fraction))
            jobs += [(experiment, steps, held) for held in folds(count, args.folds, args.seed)]
    context = multiprocessing.get_context("spawn")  # PyBullet and torch: not forked half-made
    with ProcessPoolExecutor(args.jobs, mp_context=context) as pool:
        futures = [pool.submit(_fold, e, s, h, args.cache, args.seed) for e, s, h in jobs]
        results = [f.result() for f in futures]

    print(
        f"{args.folds}-fold cross-validation on each experiment's training demonstrations (seed {args.seed}); "
        "error: the search's held-out transfer error at the last step"
    )
    print()
    print("| experiment | preset | steps | fold errors | mean error | vs own steps | s per fold |")
    print("|---|---|---|---|---|---|---|")
    for experiment in experiments:
        own = int(preset_training(experiment)["steps"])
        rows = {}
        for (e, steps, _), (error, seconds) in zip(jobs, results):
            if e == experiment:
                rows.setdefault(steps, []).append((error, seconds))
        full = float(np.mean([err for err, _ in rows[own]])) if own in rows else None
        for steps, scored in rows.items():
            errors = [err for err, _ in scored]
            mean = float(np.mean(errors))
            ratio = f"{mean / full:.3f}" if full else "-"
            print(
                f"| {experiment} | {PRESETS[experiment]} | {steps} | {' / '.join(f'{x:.4g}' for x in errors)} | "
                f"{mean:.4g} | {ratio} | {np.mean([s for _, s in scored]):.0f} |"
            )


if __name__ == "__main__":
    main()
