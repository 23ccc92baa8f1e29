"""Training speed: batched trainer against the published one-sample-per-step loop, how a
step's cost grows with the number of robots for blend against acnmp, the fused Adam,
denormal floats flushed to zero (what train() does) against computed, and encoders run on the
real observation rows only (what they do) against every padded row (what they did).

    python benchmarks/bench_training.py [--seconds S] [--padding-only]

Prints figures and ratios measured side by side in this one run.
"""

from __future__ import annotations

import machine_load  # noqa: F401  (prints the load average at start and end)
import pinned  # noqa: F401  (first: the CPU kernels are pinned before numpy and torch load)

# isort: split
import argparse
import contextlib
import copy
import dataclasses
import time

import numpy as np
import torch

from corr_transfer.data import synthetic
from corr_transfer.model.batches import DemonstrationTensors
from corr_transfer.model.evaluation import mean_transfer_error, transfer_error_matrix
from corr_transfer.model.methods import training_loss
from corr_transfer.model.network import CorrespondenceNetwork
from corr_transfer.model.normalization import Normalizer
from corr_transfer.model.training import TrainConfig, denormals_flushed

from bench_common import random_robot_set, smooth_demos


def tensors(robots, demos, grid=128):
    g = np.linspace(0, 1, grid)
    norms = [Normalizer.fit(np.stack([d.trajectories[n].at_phases(g) for d in demos])) for n in robots.names]
    return DemonstrationTensors(demos, robots.names, norms, grid), norms


def run_steps(network, data, method, batch, targets, steps, generator, optimizer=None):
    optimizer = optimizer or torch.optim.Adam(network.parameters(), lr=3e-4)
    for _ in range(steps):
        b = data.sample(batch, 10, targets, generator)
        loss, _ = training_loss(network, b, method, generator)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
    return optimizer


def throughput(robots, demos, batch, targets, seconds) -> tuple[float, float]:
    """(target samples per second, steps per second)."""
    data, _ = tensors(robots, demos)
    net = CorrespondenceNetwork([r.state_size for r in robots])
    g = torch.Generator().manual_seed(0)
    opt = run_steps(net, data, "blend", batch, targets, 5, g)  # warm-up
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        run_steps(net, data, "blend", batch, targets, 10, g, opt)
        steps += 10
    elapsed = time.perf_counter() - start
    return steps * batch * targets / elapsed, steps / elapsed


def time_to_error(robots, train, val, batch, targets, threshold, cap) -> tuple[float, float]:
    """(seconds until held-out transfer error < threshold or cap, best error)."""
    data, norms = tensors(robots, train)
    val_data = DemonstrationTensors(val, robots.names, norms, data.grid_size)
    torch.manual_seed(0)
    net = CorrespondenceNetwork([r.state_size for r in robots])
    g = torch.Generator().manual_seed(0)
    opt = None
    best, start = float("inf"), time.perf_counter()
    while time.perf_counter() - start < cap:
        opt = run_steps(net, data, "blend", batch, targets, 20, g, opt)
        err = mean_transfer_error(transfer_error_matrix(net, val_data, 5))
        best = min(best, err)
        if err < threshold:
            return time.perf_counter() - start, best
    return float("inf"), best


def step_cost(robot_count: int, method: str, steps: int) -> float:
    robots = random_robot_set(robot_count)
    data, _ = tensors(robots, smooth_demos(robots, 8))
    net = CorrespondenceNetwork([r.state_size for r in robots])
    g = torch.Generator().manual_seed(0)
    opt = run_steps(net, data, method, 32, 10, 3, g)
    start = time.perf_counter()
    run_steps(net, data, method, 32, 10, steps, g, opt)
    return (time.perf_counter() - start) / steps * 1e3


def optimizer_cost(robot_count: int, fused: bool, steps: int = 200) -> tuple[float, float]:
    """(ms per Adam step, ms per whole training step) with the per-tensor loop or the fused kernel."""
    robots = random_robot_set(robot_count)
    data, _ = tensors(robots, smooth_demos(robots, 8))
    net = CorrespondenceNetwork([r.state_size for r in robots])
    opt = torch.optim.Adam(net.parameters(), lr=1e-3, fused=fused)
    g = torch.Generator().manual_seed(0)
    run_steps(net, data, "blend", 32, 10, 3, g, opt)
    start = time.perf_counter()
    for _ in range(steps):
        opt.step()
    adam = (time.perf_counter() - start) / steps * 1e3
    start = time.perf_counter()
    run_steps(net, data, "blend", 32, 10, 30, g, opt)
    return adam, (time.perf_counter() - start) / 30 * 1e3


def denormal_moments(optimizer: torch.optim.Adam) -> tuple[int, int]:
    """(Adam first moments in the denormal range, all of them)."""
    moments = torch.cat([s["exp_avg"].flatten() for s in optimizer.state.values()])
    tiny = (moments != 0) & (moments.abs() < torch.finfo(torch.float32).tiny)
    return int(tiny.sum()), moments.numel()


def denormal_cost(robots, demos, steps: int, chunk: int = 100) -> dict[str, tuple[float, float, int, int]]:
    """{"computed" / "flushed": (ms per Adam step, ms per backward + Adam, most denormal moments seen,
    all moments)}; the flushed one through train()'s own denormals_flushed.

    Two identical trainings from one initialisation, one with denormals computed and one with them
    flushed, in alternating chunks of steps so that a change in the machine's speed hits both alike.
    Denormals come in a wave: a ReLU that stops firing leaves its weights' moments decaying by 0.9 a
    step, through the denormal range some 800 steps later and to zero some 150 after that.
    On one torch thread, as the demo trains: the flush reaches only the thread that sets it, so
    with more threads the others still compute their share of the denormals."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    data, _ = tensors(robots, demos)
    torch.manual_seed(0)
    net = CorrespondenceNetwork([r.state_size for r in robots])
    runs = {}
    for mode in ("computed", "flushed"):
        copy_net = copy.deepcopy(net)
        copy_opt = torch.optim.Adam(copy_net.parameters(), lr=TrainConfig().learning_rate, fused=True)
        runs[mode] = (copy_net, copy_opt, torch.Generator().manual_seed(0), [0.0, 0.0, 0])
    for _ in range(steps // chunk):
        for mode, (copy_net, copy_opt, g, tally) in runs.items():
            with denormals_flushed() if mode == "flushed" else contextlib.nullcontext():
                for _ in range(chunk):
                    loss, _ = training_loss(copy_net, data.sample(32, 10, 10, g), "blend", g)
                    copy_opt.zero_grad(set_to_none=True)
                    start = time.perf_counter()
                    loss.backward()
                    middle = time.perf_counter()
                    copy_opt.step()
                    tally[0] += time.perf_counter() - middle
                    tally[1] += time.perf_counter() - start
            tally[2] = max(tally[2], denormal_moments(copy_opt)[0])
    torch.set_num_threads(threads)
    weights = denormal_moments(runs["computed"][1])[1]
    return {mode: (a / steps * 1e3, w / steps * 1e3, most, weights) for mode, (_, _, _, (a, w, most)) in runs.items()}


def padding_cost(steps: int, chunk: int = 20) -> tuple[float, float, float]:
    """(ms per training step with the encoders on the real rows, ms with every row real, share of rows
    real) for a network of B's sizes (four robots, weighted pooling) at B's batch of 48, one torch
    thread. Every row real is the work the encoders did before they skipped padding: the same
    batches with all masks set to one, in alternating chunks of steps."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    robots = random_robot_set(4)
    data, _ = tensors(robots, smooth_demos(robots, 8))
    net = CorrespondenceNetwork([r.state_size for r in robots], aggregation="weighted")
    optimizer = torch.optim.Adam(net.parameters(), lr=1e-4, fused=True)
    g = torch.Generator().manual_seed(0)
    batches = [data.sample(48, 10, 10, g) for _ in range(chunk)]
    full = [dataclasses.replace(b, masks=[torch.ones_like(m) for m in b.masks]) for b in batches]
    share = float(torch.stack([b.masks[0].mean() for b in batches]).mean())
    totals = {"real": 0.0, "every": 0.0}
    for _ in range(max(1, steps // chunk)):
        for mode, chunk_batches in (("real", batches), ("every", full)):
            start = time.perf_counter()
            for b in chunk_batches:
                loss, _ = training_loss(net, b, "blend", g)
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                optimizer.step()
            totals[mode] += time.perf_counter() - start
    torch.set_num_threads(threads)
    runs = max(1, steps // chunk) * chunk
    return totals["real"] / runs * 1e3, totals["every"] / runs * 1e3, share


def tying_cost(robot_count: int, method: str, repeats: int = 200) -> float:
    """ms for the part that ties latents together, forward and backward: blend's convex
    combination (one pass over R latents) or acnmp's pairwise alignment (R(R-1)/2 terms)."""
    g = torch.Generator().manual_seed(0)
    latents = torch.randn(32, robot_count, 128, requires_grad=True)
    start = time.perf_counter()
    for _ in range(repeats):
        if method == "blend":
            from corr_transfer.model.methods import blend_weights

            out = CorrespondenceNetwork.blend(latents, blend_weights("blend", 32, robot_count, g)).square().mean()
        else:
            out = torch.zeros(())
            for a in range(robot_count):
                for b in range(a + 1, robot_count):
                    out = out + torch.nn.functional.mse_loss(latents[:, a], latents[:, b])
        out.backward()
    return (time.perf_counter() - start) / repeats * 1e3


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seconds", type=float, default=10.0, help="measuring time per throughput figure")
    parser.add_argument("--cap", type=float, default=120.0, help="time limit for the time-to-error race")
    parser.add_argument("--padding-only", action="store_true", help="only the encoders' padding section")
    args = parser.parse_args()
    real, every, share = padding_cost(400)
    print("## encoders on the real observation rows only (train()) against every padded row (before), ms/step")
    print(
        f"(B's network sizes, four robots, batch 48, 1 to 10 observations a sample: {share:.0%} of the rows "
        "real; one torch thread)"
    )
    print("real rows | every row | ratio")
    print(f"{real:9.1f} | {every:9.1f} | {every / real:5.2f}")
    if args.padding_only:
        return
    torch.set_num_threads(max(1, torch.get_num_threads()))
    robots = synthetic.robot_set()
    demos = [synthetic.demonstrate(t) for t in synthetic.tasks(10, seed=0)]
    cfg = TrainConfig()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; 3 robots, 10 demonstrations")

    batched, batched_steps = throughput(robots, demos, cfg.batch_size, cfg.targets_per_sample, args.seconds)
    single, single_steps = throughput(robots, demos, 1, 1, args.seconds)
    print("\n## training throughput (target samples per second)")
    print(
        f"batched ({cfg.batch_size} samples x {cfg.targets_per_sample} targets, all robots/step): "
        f"{batched:10.0f} samples/s ({batched_steps:.1f} steps/s)"
    )
    print(
        f"one sample, one target per step (published CNMP loop):     {single:10.0f} samples/s "
        f"({single_steps:.1f} steps/s)"
    )
    print(f"ratio batched / one-sample: {batched / single:.1f}x")

    test = [synthetic.demonstrate(t) for t in synthetic.tasks(5, seed=7)]
    threshold = 0.05
    t_b, e_b = time_to_error(robots, demos, test, cfg.batch_size, cfg.targets_per_sample, threshold, args.cap)
    t_s, e_s = time_to_error(robots, demos, test, 1, 1, threshold, args.cap)
    print(f"\n## wall time to held-out transfer error < {threshold} (normalised MSE; cap {args.cap:.0f} s)")
    print(f"batched:    {t_b:7.1f} s (best {e_b:.4f})")
    print(f"one-sample: {t_s:7.1f} s (best {e_s:.4f})")
    if np.isfinite(t_b) and np.isfinite(t_s):
        print(f"ratio one-sample / batched: {t_s / t_b:.1f}x")

    print("\n## training step cost against the number of robots (ms/step, batch 32 x 10 targets)")
    print("robots | pairs | blend ms | acnmp ms | acnmp/blend | tying: blend ms | tying: acnmp ms | ratio")
    for count in (2, 4, 8):
        b = step_cost(count, "blend", 20)
        a = step_cost(count, "acnmp", 20)
        tb, ta = tying_cost(count, "blend"), tying_cost(count, "acnmp")
        print(
            f"{count:6d} | {count * (count - 1) // 2:5d} | {b:8.1f} | {a:8.1f} | {a / b:11.2f} | "
            f"{tb:15.3f} | {ta:15.3f} | {ta / tb:5.1f}"
        )
    print(
        "(a whole step is dominated by the per-robot networks, which both methods share; the latent-tying part "
        "is where acnmp's pairwise terms grow with R(R-1)/2)"
    )
    print("\n## Adam: per-tensor loop (torch's CPU default) against fused (what train() uses), ms")
    print("robots | loop: Adam | fused: Adam | ratio | loop: step | fused: step | ratio")
    for count in (2, 4):
        la, ls = optimizer_cost(count, False)
        fa, fs = optimizer_cost(count, True)
        print(f"{count:6d} | {la:10.2f} | {fa:11.2f} | {la / fa:5.1f} | {ls:10.1f} | {fs:11.1f} | {ls / fs:5.2f}")

    print("\n## denormal floats: computed (the CPU's default) against flushed to zero (train()), ms")
    steps = 2000
    cost = denormal_cost(robots, demos, steps)
    (ca, cs, cn, weights), (fa, fs, fn, _) = cost["computed"], cost["flushed"]
    print(
        f"(one torch thread, two trainings of {steps} steps side by side; most denormal Adam first moments "
        f"at once: computed {cn}, flushed {fn}, of {weights})"
    )
    print("computed: Adam | flushed: Adam | ratio | computed: backward + Adam | flushed: backward + Adam | ratio")
    print(f"{ca:14.2f} | {fa:13.2f} | {ca / fa:5.1f} | {cs:25.1f} | {fs:24.1f} | {cs / fs:5.2f}")


if __name__ == "__main__":
    main()
