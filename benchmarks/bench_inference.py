"""Inference time of one conditioning: condition on a source robot, decode all 3 robots at 100 and 200 phases.

    python benchmarks/bench_inference.py [--calls N] [--threads 1,2] [--points 100,200] [--steps 1000]
        [--before REV] [--block 20]

The paper-size network (encoders 32-64-64-128-256-128, decoders 512-216-128-32) on the synthetic
robot set, trained for `--steps` (the time does not depend on how well; the knots' error does).
The paths are measured in the same loop, in blocks of `--block` calls of one path in a row (a node calls one
path again and again), the blocks' order rotating so that each follows each other path as often, so all
see the same load on a shared machine:

    old      latents with every robot's observation tensors built, then each robot decoded on its
             own through the network's training path (CorrespondenceModel.decode_reference): what
             predict() did before the batched pass
    batched  CorrespondenceModel.predict through torch (numpy_inference=False, what a model on
             another device runs): the observed robots' encoders only, then every robot in one pass
             (network.DecoderStack), weights stacked once, grid encoding kept
    numpy    CorrespondenceModel.predict as it runs on the CPU: the same sums in numpy
             (model/numpy_inference.py), the encoders' last layer once on the pooled inputs, the
             decoders' second layer over switching units from numpy_inference.SWITCHING_FROM phases
    knots    predict(knots=RECOMMENDED_KNOTS), transfer_node with decode_knots:=32: the numpy path at
             32 phases, a cubic spline to the rest (model/knots.py)
    before, knots_before
             numpy and knots with model/numpy_inference.py as of the git revision `--before` (default
             BEFORE, the numpy path of benchmarks.md's last figures): the same model, weights and calls,
             the numpy inference before and after a change side by side

`--threads` sets torch's thread count, which the numpy path's matrix products follow.

Goal: median under 1 ms on this 2-core machine. Prints wall-clock median and p99 per path, point
count and thread count, the process CPU time per call beside them (what a loaded machine inflates
least), the 1-min load average before and after each point and thread count's figures ("loaded"
when above machine_load.QUIET_LOAD at either end: other work ran, and the figures measure it too), the
largest differences between the paths, what the knots cost in accuracy (the largest difference from
the exact decode, in units of the predicted std, over held-out tasks), and one JSON line.
"""

from __future__ import annotations

import machine_load  # noqa: F401  (prints the load average at start and end)
import pinned  # noqa: F401  (first: the CPU kernels are pinned before numpy and torch load)

# isort: split
import argparse
import dataclasses
import importlib.util
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from corr_transfer.data import synthetic
from corr_transfer.model.knots import RECOMMENDED_KNOTS
from corr_transfer.model.training import TrainConfig, train

from bench_common import percentile_ms

GOAL_MS = 1.0
# The numpy inference of benchmarks.md's last figures (numpy 1.25 ms at 100 phases, knots 0.92 ms at 200).
BEFORE = "5c38ea1"
REPO = Path(__file__).resolve().parent.parent


def numpy_inference_at(revision: str, folder: Path):
    """model/numpy_inference.py as of `revision`, imported as a module of its own (it imports the rest of
    corr_transfer from this tree)."""
    source = subprocess.run(
        ["git", "-C", str(REPO), "show", f"{revision}:corr_transfer/model/numpy_inference.py"],
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    path = folder / "numpy_inference_before.py"
    path.write_text(source)
    spec = importlib.util.spec_from_file_location("numpy_inference_before", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def as_before(model, module):
    """The model (its network shared) predicting through `module`'s NumpyNetwork."""
    before = dataclasses.replace(model)
    network = module.NumpyNetwork(model.network)
    before._numpy = lambda: network  # type: ignore[method-assign]
    return before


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


def largest_difference(a: dict, b: dict) -> float:
    return max(float(np.max(np.abs(a[n][k] - b[n][k]))) for n in a for k in (0, 1))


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
    parser.add_argument(
        "--block", type=int, default=20, help="calls of one path in a row, before the next path's (1: call by call)"
    )
    parser.add_argument(
        "--before", default=BEFORE, help="git revision of the before paths' numpy inference (%(default)s)"
    )
    args = parser.parse_args()
    torch.manual_seed(0)
    robots = synthetic.robot_set()
    demos = [synthetic.demonstrate(t) for t in synthetic.tasks(8, seed=0)]
    held_out = [synthetic.demonstrate(t) for t in synthetic.tasks(4, seed=1)]
    config = TrainConfig(steps=args.steps, eval_every=max(10, args.steps // 10))
    model = train(demos, robots, config, progress=False).model
    through_torch = dataclasses.replace(model, numpy_inference=False)  # the same network, decoded by torch
    before_module = numpy_inference_at(args.before, Path(tempfile.mkdtemp(prefix="bench_inference_")))
    previous = as_before(model, before_module)
    # The exact and knots paths each on a model object of their own (the network shared), as a node holds one
    # and decodes one way: sharing one object, the paths' caches of grids and weights evicted each other's.
    exact, with_knots = dataclasses.replace(model), dataclasses.replace(model)
    previous_knots = as_before(model, before_module)
    src = held_out[0].trajectories["arm2"]
    idx = np.linspace(0, len(src.phases) - 1, 5).astype(int)
    obs = {"arm2": (src.phases[idx], src.states[idx])}
    point_counts = [int(p) for p in args.points.split(",")]
    grids = {n: np.linspace(0, 1, n) for n in point_counts}
    worst = {"batched": 0.0, "numpy": 0.0, "before": 0.0}
    for phases in grids.values():
        old = old_predict(model, obs, phases)
        worst["batched"] = max(worst["batched"], largest_difference(through_torch.predict(obs, phases), old))
        worst["numpy"] = max(worst["numpy"], largest_difference(model.predict(obs, phases), old))
        worst["before"] = max(worst["before"], largest_difference(previous.predict(obs, phases), old))
    errors = {n: knots_error(model, held_out, phases) for n, phases in grids.items()}
    print(
        f"torch {torch.__version__}, numpy {np.__version__}; {os.cpu_count()} CPUs; largest difference from old: "
        f"batched {worst['batched']:.2e}, numpy {worst['numpy']:.2e}, before ({args.before}) {worst['before']:.2e} "
        "(robots' units)"
    )
    for n, error in errors.items():
        print(
            f"knots ({RECOMMENDED_KNOTS}) against the exact decode at {n} phases, {len(held_out)} held-out tasks, "
            f"model trained {args.steps} steps: mean within {error['mean_in_stds']:.3f} predicted std, "
            f"std within {100 * error['std_relative']:.1f} %"
        )
    print("condition + decode 3 robots, paper-size network (goal: median < 1 ms)")
    print(f"{'threads':>7} {'phases':>6}  {'path':12} {'median':>9} {'p99':>9} {'CPU/call':>9}  {'load':>11}  goal")
    result = {
        "goal_median_ms": GOAL_MS,
        "max_abs_difference": worst,
        "knots": RECOMMENDED_KNOTS,
        "knots_error": errors,
    }
    for threads in [int(t) for t in args.threads.split(",")]:
        torch.set_num_threads(threads)
        for n, phases in grids.items():
            paths = {
                "old": lambda phases=phases: old_predict(model, obs, phases),
                "batched": lambda phases=phases: through_torch.predict(obs, phases),
                "numpy": lambda phases=phases: exact.predict(obs, phases),
                "knots": lambda phases=phases: with_knots.predict(obs, phases, knots=RECOMMENDED_KNOTS),
                "before": lambda phases=phases: previous.predict(obs, phases),
                "knots_before": lambda phases=phases: previous_knots.predict(obs, phases, knots=RECOMMENDED_KNOTS),
            }
            for fn in paths.values():  # warm up (first calls build the stack, grids, caches)
                for _ in range(30):
                    fn()
            wall: dict[str, list[float]] = {name: [] for name in paths}
            cpu: dict[str, list[float]] = {name: [] for name in paths}
            before = os.getloadavg()[0]
            names = list(paths)
            block = max(1, args.block)
            for round_ in range(-(-args.calls // block)):
                # Each path runs `block` calls in a row, as a node calls one path again and again; the
                # blocks' order rotates, so each follows each other path as often. Call by call (--block 1)
                # a path right after a torch path finds the caches holding torch's data.
                for name in names[round_ % len(names) :] + names[: round_ % len(names)]:
                    fn = paths[name]
                    for _ in range(min(block, args.calls - round_ * block)):
                        c0, t0 = time.process_time(), time.perf_counter()
                        fn()
                        wall[name].append(time.perf_counter() - t0)
                        cpu[name].append(time.process_time() - c0)
            after = os.getloadavg()[0]
            # The 1-min load average before and after these figures: above QUIET_LOAD, other work ran beside them.
            loaded = max(before, after) > machine_load.QUIET_LOAD
            load = f"{before:.2f}-{after:.2f}"
            for name in paths:
                median, p99 = percentile_ms(wall[name], 50), percentile_ms(wall[name], 99)
                cpu_ms = percentile_ms(cpu[name], 50)
                verdict = ("met" if median < GOAL_MS else "missed") if name != "old" else ""
                verdict += " (loaded)" if loaded else ""
                figures = f"{median:7.3f} ms {p99:7.3f} ms {cpu_ms:7.3f} ms"
                print(f"{threads:>7} {n:>6}  {name:12} {figures}  {load:>11}  {verdict}")
                result[f"{name}_points{n}_threads{threads}"] = {
                    "median_ms": round(median, 3),
                    "p99_ms": round(p99, 3),
                    "cpu_median_ms": round(cpu_ms, 3),
                    "load_average": [round(before, 2), round(after, 2)],
                    "loaded": loaded,
                }
            base = percentile_ms(wall["old"], 50)
            faster = ", ".join(f"{name} {base / percentile_ms(wall[name], 50):.1f}x" for name in paths if name != "old")
            print(f"{'':>7} {'':>6}  {faster} faster than old (median)")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
