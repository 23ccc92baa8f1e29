"""Execution speed: one scripted trajectory per robot of experiment B (or C) run in PyBullet,
with the reference interpolated for all dimensions at once (sim/core.py TimedReference.at)
against the per-dimension np.interp it replaced, interleaved in one run.

    python benchmarks/bench_execution.py [--experiment B] [--repeats 3]

Each execution is one of the demo's transfer runs (the demo executes ~400 of them); the two
ways must give the same outcome to the bit, which this checks too.
"""

from __future__ import annotations

import machine_load  # noqa: F401  (prints the load average at start and end)
import pinned  # noqa: F401  (first: the CPU kernels are pinned before numpy and torch load)

# isort: split
import argparse
import time

import numpy as np

from corr_transfer.sim import core
from corr_transfer.sim.experiments import EXPERIMENTS


def per_dimension_at(self: core.TimedReference, t: float) -> np.ndarray:
    """The interpolation TimedReference.at used before: np.interp once per state dimension."""
    if len(self.times) == 1:
        return self.states[0].copy()
    return np.array([np.interp(t, self.times, self.states[:, d]) for d in range(self.states.shape[1])])


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--experiment", default="B", choices=("B", "C"))
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    exp = EXPERIMENTS[args.experiment]
    task = exp.test_tasks()[0]
    vectorised = core.TimedReference.at
    ways = {"per-dimension np.interp": per_dimension_at, "all dimensions at once": vectorised}
    print(f"experiment {args.experiment}, task {task.label}, best of {args.repeats} executions (CPU seconds)")
    print(f"{'robot':<10} " + " ".join(f"{w:>24}" for w in ways) + f" {'ratio':>7}  same outcome")
    totals = dict.fromkeys(ways, 0.0)
    for robot in exp.robot_names:
        times, states = exp.reference(task, robot)
        best, finals = {}, {}
        for _ in range(args.repeats):
            for way, at in ways.items():  # interleaved, so that machine load hits both alike
                core.TimedReference.at = at
                start = time.process_time()
                outcome = exp.execute(task, robot, times - times[0], states)
                spent = time.process_time() - start
                best[way] = min(best.get(way, np.inf), spent)
                finals[way] = outcome.cup_final_xy
        core.TimedReference.at = vectorised
        old, new = best.values()
        for way in ways:
            totals[way] += best[way]
        same = len({tuple(np.asarray(f, dtype=float)) for f in finals.values()}) == 1
        print(f"{robot:<10} " + " ".join(f"{best[w]:>24.3f}" for w in ways) + f" {old / new:>7.2f}  {same}")
    old, new = totals.values()
    print(f"{'all':<10} " + " ".join(f"{totals[w]:>24.3f}" for w in ways) + f" {old / new:>7.2f}")


if __name__ == "__main__":
    main()
