"""bridge_node's simulation rate against real time with three robots moving.

The bridge steps a corr_transfer.sim SimWorld (one PyBullet cell per robot) and
publishes states; this measures that stepping with every robot executing its
scripted demonstration, and prints simulated seconds per wall second.

    python benchmarks/bench_bridge_rate.py [--seconds S]
"""

from __future__ import annotations

import machine_load  # noqa: F401  (prints the load average at start and end)
import pinned  # noqa: F401  (first: the CPU kernels are pinned before numpy and torch load)

# isort: split
import argparse
import time

from corr_transfer.sim.core import TIMESTEP
from corr_transfer.sim.experiments import EXPERIMENTS, SimWorld

ROBOTS = ["base", "hook_arm", "kuka"]


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seconds", type=float, default=10.0, help="simulated seconds to run")
    args = parser.parse_args()
    exp = EXPERIMENTS["B"]
    task = exp.test_tasks()[0]
    world = SimWorld(exp, task, ROBOTS)
    for name in ROBOTS:
        times, states = exp.reference(task, name)
        world.set_command(name, times, states)
    steps = int(args.seconds / TIMESTEP)
    start = time.perf_counter()
    for _ in range(steps):
        world.step()
        for name in ROBOTS:  # what the bridge reads to publish, every step at most
            if name == "base":
                world.odometry(name)
            else:
                world.joint_state(name)
    wall = time.perf_counter() - start
    sim = steps * TIMESTEP
    print(
        f"experiment B, robots {', '.join(ROBOTS)} moving: {sim:.1f} s simulated in {wall:.1f} s wall "
        f"-> {sim / wall:.2f}x real time ({steps / wall:.0f} physics steps/s per robot)"
    )
    world.close()


if __name__ == "__main__":
    main()
