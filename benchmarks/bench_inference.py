"""Inference latency: condition on a source robot and decode 200 phases of all 3 robots.

    python benchmarks/bench_inference.py [--calls N]

Goal: median under 1 ms on a 2-core machine.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from corr_transfer.data import synthetic
from corr_transfer.model.training import TrainConfig, train

from bench_common import percentile_ms


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--calls", type=int, default=2000)
    args = parser.parse_args()
    robots = synthetic.robot_set()
    demos = [synthetic.demonstrate(t) for t in synthetic.tasks(6, seed=0)]
    model = train(demos, robots, TrainConfig(steps=20, eval_every=10), progress=False).model
    src = demos[0].trajectories["arm2"]
    idx = np.linspace(0, len(src.phases) - 1, 5).astype(int)
    obs = {"arm2": (src.phases[idx], src.states[idx])}
    phases = np.linspace(0, 1, 200)
    for _ in range(50):
        model.predict(obs, phases)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    latent = model.latents([obs])
    cases = [("condition + decode 3 robots x 200 phases", lambda: model.predict(obs, phases)),
             ("decode only (latent cached)", lambda: model.decode(latent, phases))]
    for label, fn in cases:
        samples = []
        for _ in range(args.calls):
            t0 = time.perf_counter()
            fn()
            samples.append(time.perf_counter() - t0)
        print(f"{label:45s} median {percentile_ms(samples, 50):.3f} ms, p99 {percentile_ms(samples, 99):.3f} ms")


if __name__ == "__main__":
    main()
