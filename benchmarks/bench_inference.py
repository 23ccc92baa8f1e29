"""Inference time of one conditioning: condition on a source robot, decode all 3 robots at 100 and 200 phases.

    python benchmarks/bench_inference.py [--calls N] [--threads 1,2] [--points 100,200] [--steps 1000]

The paper-size network (encoders 32-64-64-128-256-128, decoders 512-216-128-32) on the synthetic
robot set, trained for `--steps` (the time does not depend on how well; the knots' error does).
Three paths, measured in the same loop, call by call in turn, so all see the same load on a
shared machine:

    old      latents with every robot's observation tensors built, then each robot decoded on its
             own through the network's training path (CorrespondenceModel.decode_reference): what
             predict() did before the batched pass
    batched  CorrespondenceModel.predict: the observed robots' encoders only, then every robot in
             one pass (network.DecoderStack), weights stacked once, grid encoding kept
    knots    predict(knots=RECOMMENDED_KNOTS), transfer_node with decode_knots:=32: the batched pass at
             32 phases, a cubic spline to the rest (model/knots.py)

Goal: median under 1 ms on this 2-core machine. Prints wall-clock median and p99 per path, point
count and thread count, the process CPU time per call beside them (what a loaded machine inflates
least), what the knots cost in accuracy (the largest difference from the exact decode, in units of
the predicted std, over held-out tasks), and one JSON line.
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
from corr_transfer.model.knots import RECOMMENDED_KNOTS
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


def knots_error(model, tasks, phases: np.ndarray) -> dict:
    """Largest |knots - exact| over held-out conditions: of the mean in predicted stds, of the std relatively."""
    worst_mean = worst_std = 0.0
    for demo in tasks:
        source = demo.trajectories["arm2"]
        idx = np.linspace(0, len(source.phases) - 1, 5).astype(int)
        obs = {"arm2": (source.phases[idx], source.states[idx])}
        exact, fast = model.predict(obs, phases), model.predict(obs, phases, knots=RECOMMENDED_KNOTS)
        for name, (mean, std) in exact.items():
            worst_mean = max(worst_mean, float(np.max(np.abs(fast[name][0] - mean) / std)))
            worst_std = max(worst_std, float(np.max(np.abs(fast[name][1] / std - 1.0))))
    return {"mean_in_stds": round(worst_mean, 4), "std_relative": round(worst_std, 4)}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--calls", type=int, default=1000, help="calls per path, point count and thread count")
    parser.add_argument("--threads", default="1,2", help="torch thread counts to measure (transfer_node uses 1)")
    parser.add_argument("--points", default="100,200", help="phases decoded per robot (transfer_node: 100)")
    parser.add_argument("--steps", type=int, default=1000, help="training steps of the timed model")
    args = parser.parse_args()
    torch.manual_seed(0)
    robots = synthetic.robot_set()
    demos = [synthetic.demonstrate(t) for t in synthetic.tasks(8, seed=0)]
    held_out = [synthetic.demonstrate(t) for t in synthetic.tasks(4, seed=1)]
    config = TrainConfig(steps=args.steps, eval_every=max(10, args.steps // 10))
    model = train(demos, robots, config, progress=False).model
    src = held_out[0].trajectories["arm2"]
    idx = np.linspace(0, len(src.phases) - 1, 5).astype(int)
    obs = {"arm2": (src.phases[idx], src.states[idx])}
    point_counts = [int(p) for p in args.points.split(",")]
    grids = {n: np.linspace(0, 1, n) for n in point_counts}
    worst = 0.0
    for phases in grids.values():
        new, old = model.predict(obs, phases), old_predict(model, obs, phases)
        worst = max(worst, *(float(np.max(np.abs(new[n][k] - old[n][k]))) for n in new for k in (0, 1)))
    errors = {n: knots_error(model, held_out, phases) for n, phases in grids.items()}
    print(
        f"torch {torch.__version__}; {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}; "
        f"largest difference between old and batched {worst:.2e} (robots' units)"
    )
    for n, error in errors.items():
        print(
            f"knots ({RECOMMENDED_KNOTS}) against the exact decode at {n} phases, {len(held_out)} held-out tasks, "
            f"model trained {args.steps} steps: mean within {error['mean_in_stds']:.3f} predicted std, "
            f"std within {100 * error['std_relative']:.1f} %"
        )
    print("condition + decode 3 robots, paper-size network (goal: median < 1 ms)")
    print(f"{'threads':>7} {'phases':>6}  {'path':8} {'median':>9} {'p99':>9} {'CPU/call':>9}  goal")
    result = {
        "goal_median_ms": GOAL_MS,
        "load_average": round(os.getloadavg()[0], 2),
        "max_abs_difference": worst,
        "knots": RECOMMENDED_KNOTS,
        "knots_error": errors,
    }
    for threads in [int(t) for t in args.threads.split(",")]:
        torch.set_num_threads(threads)
        for n, phases in grids.items():
            paths = {
                "old": lambda phases=phases: old_predict(model, obs, phases),
                "batched": lambda phases=phases: model.predict(obs, phases),
                "knots": lambda phases=phases: model.predict(obs, phases, knots=RECOMMENDED_KNOTS),
            }
            for fn in paths.values():  # warm up (first calls build the stack, grids, caches)
                for _ in range(30):
                    fn()
            wall: dict[str, list[float]] = {name: [] for name in paths}
            cpu: dict[str, list[float]] = {name: [] for name in paths}
            for _ in range(args.calls):
                for name, fn in paths.items():
                    c0, t0 = time.process_time(), time.perf_counter()
                    fn()
                    wall[name].append(time.perf_counter() - t0)
                    cpu[name].append(time.process_time() - c0)
            for name in paths:
                median, p99 = percentile_ms(wall[name], 50), percentile_ms(wall[name], 99)
                cpu_ms = percentile_ms(cpu[name], 50)
                verdict = ("met" if median < GOAL_MS else "missed") if name != "old" else ""
                print(f"{threads:>7} {n:>6}  {name:8} {median:7.3f} ms {p99:7.3f} ms {cpu_ms:7.3f} ms  {verdict}")
                result[f"{name}_points{n}_threads{threads}"] = {
                    "median_ms": round(median, 3),
                    "p99_ms": round(p99, 3),
                    "cpu_median_ms": round(cpu_ms, 3),
                }
            base = percentile_ms(wall["old"], 50)
            print(
                f"{'':>7} {'':>6}  batched {base / percentile_ms(wall['batched'], 50):.1f}x, "
                f"knots {base / percentile_ms(wall['knots'], 50):.1f}x faster than old (median)"
            )
    print(json.dumps(result))


if __name__ == "__main__":
    main()
