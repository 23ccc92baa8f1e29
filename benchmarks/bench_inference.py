"""Inference time of one conditioning: condition on a source robot, decode 200 phases of all 3 robots.

    python benchmarks/bench_inference.py [--calls N] [--threads 1,2]

The paper-size network (encoders 32-64-64-128-256-128, decoders 512-216-128-32) on the synthetic
robot set, trained for a few steps (timing does not depend on how well). Two paths, measured in
the same loop, call by call alternating, so both see the same load on a shared machine:

    old      latents with every robot's observation tensors built, then each robot decoded on its
             own through the network's training path (CorrespondenceModel.decode_reference): what
             predict() did before the batched pass
    batched  CorrespondenceModel.predict: the observed robots' encoders only, then every robot in
             one pass (network.DecoderStack), weights stacked once, grid encoding kept

Goal: median under 1 ms on this 2-core machine. Prints wall-clock median and p99 per path and
thread count, the process CPU time per call beside them (what a loaded machine inflates least),
and one JSON line.
"""

from __future__ import annotations

import pinned  # noqa: F401  (first: the CPU kernels are pinned before numpy and torch load)

# isort: split
import argparse
import json
import os
import time

import numpy as np
import torch

from corr_transfer.data import synthetic
from corr_transfer.model.training import TrainConfig, train

from bench_common import percentile_ms

GOAL_MS = 1.0


def old_predict(model, observations, phases):
    """predict() as it was before the batched pass (the code it ran, kept here to time it)."""
    with torch.inference_mode():
        names = model.robots.names
        for cond in [observations]:
            model.validate_observations(cond)
        obs, masks = zip(*(model._observation_tensors(r, [observations.get(n)]) for r, n in enumerate(names)))
        p = np.zeros((1, len(names)), dtype=np.float32)
        for n in observations:
            p[0, names.index(n)] = 1.0
        p /= p.sum()
        latent = model.network.blend_observed(list(obs), list(masks), torch.from_numpy(p))
    return {n: (m[0], s[0]) for n, (m, s) in model.decode_reference(latent, phases).items()}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--calls", type=int, default=1000, help="calls per path and thread count")
    parser.add_argument("--threads", default="1,2", help="torch thread counts to measure (transfer_node uses 1)")
    args = parser.parse_args()
    torch.manual_seed(0)
    robots = synthetic.robot_set()
    demos = [synthetic.demonstrate(t) for t in synthetic.tasks(6, seed=0)]
    model = train(demos, robots, TrainConfig(steps=20, eval_every=10), progress=False).model
    src = demos[0].trajectories["arm2"]
    idx = np.linspace(0, len(src.phases) - 1, 5).astype(int)
    obs = {"arm2": (src.phases[idx], src.states[idx])}
    phases = np.linspace(0, 1, 200)
    new = model.predict(obs, phases)
    old = old_predict(model, obs, phases)
    worst = max(float(np.max(np.abs(new[n][k] - old[n][k]))) for n in new for k in (0, 1))
    print(
        f"torch {torch.__version__}; {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}; "
        f"largest difference between the paths {worst:.2e} (robots' units)"
    )
    print("condition + decode 3 robots x 200 phases, paper-size network (goal: median < 1 ms)")
    print(f"{'threads':>7}  {'path':8} {'median':>9} {'p99':>9} {'CPU/call':>9}  goal")
    paths = {"old": lambda: old_predict(model, obs, phases), "batched": lambda: model.predict(obs, phases)}
    result = {"goal_median_ms": GOAL_MS, "load_average": round(os.getloadavg()[0], 2), "max_abs_difference": worst}
    for threads in [int(t) for t in args.threads.split(",")]:
        torch.set_num_threads(threads)
        for fn in paths.values():  # warm up (first calls build the stack, grids, caches)
            for _ in range(30):
                fn()
        wall = {name: [] for name in paths}
        cpu = {name: [] for name in paths}
        for _ in range(args.calls):
            for name, fn in paths.items():
                c0, t0 = time.process_time(), time.perf_counter()
                fn()
                wall[name].append(time.perf_counter() - t0)
                cpu[name].append(time.process_time() - c0)
        for name in paths:
            median, p99 = percentile_ms(wall[name], 50), percentile_ms(wall[name], 99)
            cpu_ms = percentile_ms(cpu[name], 50)
            verdict = "met" if median < GOAL_MS else "missed"
            print(
                f"{threads:>7}  {name:8} {median:7.3f} ms {p99:7.3f} ms {cpu_ms:7.3f} ms  "
                f"{verdict if name == 'batched' else ''}"
            )
            result[f"{name}_threads{threads}"] = {
                "median_ms": round(median, 3),
                "p99_ms": round(p99, 3),
                "cpu_median_ms": round(cpu_ms, 3),
            }
        speedup = percentile_ms(wall["old"], 50) / percentile_ms(wall["batched"], 50)
        print(f"{'':>7}  batched is {speedup:.1f}x faster (median)")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
