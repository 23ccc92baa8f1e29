"""How fast this machine runs the demo's main work right now: a reference training step.

The same code's run time varies here by itself (a B training step took 58 ms at one moment and
80 ms 50 minutes later, the machine otherwise idle), so a run time alone cannot tell slower code
from a slower machine. The demo times this fixed step before and after its sections and reports it
beside its run time.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from corr_transfer.model.batches import Batch
from corr_transfer.model.methods import training_loss
from corr_transfer.model.network import CorrespondenceNetwork

# B's network: four robots of 3, 6, 7 and 8 state dimensions, observations pooled by learned weights.
REFERENCE_STATE_SIZES = (3, 6, 7, 8)
REFERENCE_BATCH, REFERENCE_OBSERVATIONS, REFERENCE_TARGETS = 32, 10, 10


def reference_step_ms(steps: int = 30, warmup: int = 5) -> float:
    """Median milliseconds of one blend training step (forward, backward, Adam) of B's network on
    fixed random data, with one torch thread as the demo's sections use."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        generator = torch.Generator().manual_seed(0)
        network = CorrespondenceNetwork(REFERENCE_STATE_SIZES, aggregation="weighted")
        optimizer = torch.optim.Adam(network.parameters(), lr=1e-3, fused=True)
        batch = _random_batch(generator)
        times = []
        for i in range(warmup + steps):
            start = time.perf_counter()
            loss, _ = training_loss(network, batch, "blend", generator)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            if i >= warmup:
                times.append(time.perf_counter() - start)
        return 1000.0 * float(np.median(times))
    finally:
        torch.set_num_threads(threads)


def _random_batch(generator: torch.Generator) -> Batch:
    b, o, k = REFERENCE_BATCH, REFERENCE_OBSERVATIONS, REFERENCE_TARGETS
    obs = [torch.rand(b, o, 1 + d, generator=generator) for d in REFERENCE_STATE_SIZES]
    # Every row real: the encoders then run on all b * o rows, as every version of the code did, so the
    # step stays the same work after encoders learned to skip padding (CHANGELOG.md, 2026-12-21).
    masks = [torch.ones(b, o) for _ in REFERENCE_STATE_SIZES]
    targets = [torch.randn(b, k, d, generator=generator) for d in REFERENCE_STATE_SIZES]
    return Batch(obs=obs, masks=masks, target_phases=torch.rand(b, k, generator=generator), targets=targets)
