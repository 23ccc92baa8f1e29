"""Training and inference on each device torch can use here, side by side (`--device`, issue 30).

The same training (same data, settings and seed) runs on the CPU and, where torch sees a GPU, on
CUDA; the benchmark prints each one's seconds per step and inference milliseconds, their ratio, and
how far the CUDA model's weights and predictions are from the CPU's (the batches are the same on
every device, so the difference is float rounding). On a machine without a GPU it prints the CPU
figures and says that CUDA is not available.

    python benchmarks/bench_device.py                 # 4 robots, 300 steps
    python benchmarks/bench_device.py --steps 2000 --robots 6
"""

from __future__ import annotations

import machine_load  # noqa: F401  (prints the load average at start and end)
import pinned  # noqa: F401  (first: the CPU kernels are pinned before numpy and torch load)

# isort: split
import argparse
import time

import numpy as np
import torch

from corr_transfer.model.config import TrainConfig
from corr_transfer.model.training import train

from bench_common import random_robot_set, smooth_demos


def timed_training(demos, robots, config: TrainConfig):
    start = time.perf_counter()
    result = train(demos, robots, config, progress=False)
    return result.model, (time.perf_counter() - start) / config.steps


def inference_ms(model, condition: dict, phases: np.ndarray, repeats: int) -> float:
    model.predict(condition, phases)  # warm: the decoder stack and its work tensors are built once
    if model.device.type == "cuda":
        torch.cuda.synchronize()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        model.predict(condition, phases)
        times.append(time.perf_counter() - start)
    return 1e3 * float(np.median(times))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--robots", type=int, default=4, help="robots in the synthetic set")
    parser.add_argument("--steps", type=int, default=300, help="training steps on each device")
    parser.add_argument("--repeats", type=int, default=200, help="inference calls timed on each device")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    robots = random_robot_set(args.robots)
    demos = smooth_demos(robots, 10, seed=0)
    base = TrainConfig(steps=args.steps, eval_every=max(10, args.steps // 10), seed=0, refit=False)
    phases = np.linspace(0.0, 1.0, 200)
    source = robots.names[1]
    condition = {source: (phases[::50], demos[0].trajectories[source].at_phases(phases[::50]))}
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    rows, models = [], {}
    for device in devices:
        model, per_step = timed_training(demos, robots, base.model_copy(update={"device": device}))
        models[device] = model
        rows.append((device, per_step, inference_ms(model.to(device), condition, phases, args.repeats)))
    print(f"{args.robots} robots, {args.steps} steps, batch {base.batch_size}, torch {torch.__version__}")
    print("| device | ms per training step | inference ms (median) |")
    print("|---|---|---|")
    for device, per_step, infer in rows:
        print(f"| {device} | {1e3 * per_step:.2f} | {infer:.3f} |")
    if "cuda" not in models:
        built = f"built with CUDA {torch.version.cuda}" if torch.version.cuda else "a CPU-only build"
        print(f"cuda: not available (torch {torch.__version__}, {built}): no CUDA figures on this machine")
        return
    cpu, cuda = rows[0], rows[1]
    print(f"cuda / cpu: training step {cuda[1] / cpu[1]:.2f}x the time, inference {cuda[2] / cpu[2]:.2f}x")
    weights = max(
        float((a - b).abs().max())
        for a, b in zip(models["cpu"].network.state_dict().values(), models["cuda"].network.state_dict().values())
    )
    models["cpu"].to("cpu")
    models["cuda"].to("cpu")
    cpu_out, cuda_out = (m.predict(condition, phases) for m in (models["cpu"], models["cuda"]))
    prediction = max(float(np.abs(cpu_out[n][0] - cuda_out[n][0]).max()) for n in cpu_out)
    print(f"largest difference, cuda vs cpu model: weights {weights:.2e}, predicted means {prediction:.2e}")


if __name__ == "__main__":
    main()
