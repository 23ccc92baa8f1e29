"""Adding a robot with `extend` against retraining every robot from scratch: held-out error and time.

On a world generated fresh from this benchmark's own seed (corr_transfer/data/worlds.py, `reaching`:
a 2-link arm, a 3-link arm and a mobile base, a nonlinear correspondence), a model of the first two
robots is trained on the world's training tasks; then the third robot arrives:

- `extend`: its encoder and decoder trained against the frozen model (corr_transfer.model.extend),
  from demonstrations that pair it with the 3-link arm only (the same tasks, the others' recordings
  left out);
- `from scratch`: one model of all three robots trained on the same tasks with every robot recorded;
- `mean demonstration`: the new robot's mean training trajectory (what ignoring the observations gives).

Each cell is the mean squared error (the target's own units) on the test tasks, the source observed
at 5 evenly spaced phases; seconds are the training's alone.

    python benchmarks/bench_extend.py [--steps 1000] [--train 12] [--test 10]
"""

from __future__ import annotations

import machine_load  # noqa: F401  (prints the load average at start and end)
import pinned  # noqa: F401  (first: the CPU kernels are pinned before numpy and torch load)

# isort: split
import argparse
import dataclasses
import time

import numpy as np
import torch

from corr_transfer.data.worlds import world
from corr_transfer.model.config import TrainConfig
from corr_transfer.model.extend import extend_model
from corr_transfer.model.training import train
from corr_transfer.robots import robot_set_from_dict

BENCH_SEED = 314159  # this benchmark's own stream
GRID, OBSERVED = np.linspace(0.0, 1.0, 100), np.linspace(0.0, 1.0, 5)


def subset(robots, names):
    data = robots.to_dict()
    data["robots"] = [r for r in data["robots"] if r["name"] in names]
    return robot_set_from_dict(data, "bench_extend")


def without(demos, names):
    """Copies of `demos` holding only the robots in `names`."""
    return [dataclasses.replace(d, trajectories={k: v for k, v in d.trajectories.items() if k in names}) for d in demos]


def mse(model, demos, source, target) -> float:
    values = []
    for d in demos:
        condition = {source: (OBSERVED, d.trajectories[source].at_phases(OBSERVED))}
        mean = model.predict(condition, GRID, robots=[target])[target][0]
        values.append(float(((mean - d.trajectories[target].at_phases(GRID)) ** 2).mean()))
    return float(np.mean(values))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=1000, help="training steps of every model")
    parser.add_argument("--train", type=int, default=12, help="training tasks")
    parser.add_argument("--test", type=int, default=10, help="test tasks")
    parser.add_argument("--seed", type=int, default=BENCH_SEED, help="the world's seed")
    args = parser.parse_args()
    torch.set_num_threads(1)
    w = world("reaching", args.seed, args.train, args.test)
    first, second, new = w.robots.names[:3]
    config = TrainConfig(steps=args.steps, eval_every=max(10, args.steps // 20), seed=0)
    t0 = time.perf_counter()
    old = train(without(w.train, [first, second]), subset(w.robots, [first, second]), config, progress=False).model
    old_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    extended = extend_model(
        old, without(w.train, [second, new]), subset(w.robots, [second, new]), new, config, progress=False
    ).model
    extend_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    scratch = train(w.train, w.robots, config, progress=False).model
    scratch_s = time.perf_counter() - t0
    pairs = [(second, new), (new, second), (first, new), (new, first)]
    head = ["predictor", *(f"{s}->{t}" for s, t in pairs), "training s"]
    print(
        f"reaching world, seed {args.seed}: {args.train} training, {args.test} test tasks; {args.steps} steps; "
        f"the model of {first} and {second} took {old_s:.0f} s\n"
    )
    print("| " + " | ".join(head) + " |\n|" + "---|" * len(head))
    for name, model, seconds in (("extend", extended, extend_s), ("from scratch", scratch, scratch_s)):
        cells = [f"{mse(model, w.test, s, t):.5f}" for s, t in pairs]
        print(f"| {name} | " + " | ".join(cells) + f" | {seconds:.0f} |")
    cells = []
    for _, t in pairs:
        mean = np.mean([d.trajectories[t].at_phases(GRID) for d in w.train], axis=0)
        cells.append(f"{np.mean([((mean - d.trajectories[t].at_phases(GRID)) ** 2).mean() for d in w.test]):.5f}")
    print("| mean demonstration | " + " | ".join(cells) + " | - |")
    print(f"\nextend trains only {new}'s encoder and decoder: {extend_s / scratch_s:.2f}x the time of retraining all.")


if __name__ == "__main__":
    main()
