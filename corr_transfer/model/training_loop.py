"""The training loop: `steps` optimiser steps on batches of demonstrations, evaluated every `eval_every`,
its whole state handed to a checkpoint writer there (train() in training.py runs its stages)."""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import torch

from corr_transfer.model.batches import DemonstrationTensors
from corr_transfer.model.callbacks import TrainingCallbacks
from corr_transfer.model.config import TrainConfig
from corr_transfer.model.device import device_of
from corr_transfer.model.evaluation import mean_transfer_error, transfer_error_matrix
from corr_transfer.model.methods import blend_weights, training_loss
from corr_transfer.model.network import CorrespondenceNetwork
from corr_transfer.model.residual import ResidualTargets
from corr_transfer.progress import progress_bar

# A checkpoint writer: (tensors, stage record) -> None; train() adds what is common to both stages.
Checkpointer = Callable[[dict[str, torch.Tensor], dict], None]


@contextmanager
def denormals_flushed() -> Iterator[None]:
    """Inside: denormal floats (below 1.2e-38) are read and written as zero on this thread.

    A weight whose gradient stops (a ReLU that no longer fires) leaves Adam's first moment decaying
    by 0.9 a step into the denormal range, which the CPU computes several times slower: measured on
    experiment B's network, Adam's step went from 2.2 to 10-11 ms after 900-2400 steps, and was 2.9 ms
    flushed (benchmarks/bench_training.py measures it side by side). Values that small change no
    weight: B's trained model is the same to the bit. torch cannot tell the mode it was in, so it is
    left off afterwards, its default. Used as a decorator on the training loop.
    """
    torch.set_flush_denormal(True)
    try:
        yield
    finally:
        torch.set_flush_denormal(False)


@denormals_flushed()
def fit_steps(
    network: CorrespondenceNetwork,
    data: DemonstrationTensors,
    config: TrainConfig,
    steps: int,
    validation: DemonstrationTensors | None,
    progress: bool,
    label: str,
    callbacks: TrainingCallbacks | None,
    on_network: Callable[[int, CorrespondenceNetwork], None] | None = None,
    stage: str = "select",
    stop_at: int | None = None,
    resume: tuple[dict[str, torch.Tensor], dict] | None = None,
    on_checkpoint: Checkpointer | None = None,
    residual: ResidualTargets | None = None,
    validation_error: Callable[[CorrespondenceNetwork], float] | None = None,
) -> tuple[dict, int, float, dict[str, list[float]]]:
    """Train `steps` steps; return (best state, best step, best val error, history).

    `stage` ("select" while choosing the step on held-out data, "refit" after) goes into
    every status passed to callbacks.on_evaluation, so a progress display can tell the two apart.
    `on_checkpoint` gets the full state at every evaluation, before `on_network(step, network)` and the
    callbacks (so a progress message for step N means the checkpoint of step N is on disk); `resume`
    is such a state to continue from. `stop_at`: the evaluation step to end at, before the callbacks hear
    of it, keeping the learning-rate schedule of `steps`. `residual`: the network learns the head's
    cross-fitted residual (model/residual.py); `validation_error(network)` then measures the held-out error
    of head and network.
    """
    device = device_of(network)
    generator = torch.Generator().manual_seed(config.seed)  # on the CPU: the same draws on every device
    # fused: one kernel over all parameters instead of a Python loop over every tensor (bench_training.py).
    optimizer = torch.optim.Adam(network.parameters(), lr=config.learning_rate, fused=True)
    history: dict[str, list[float]] = {"step": [], "loss": [], "val_step": [], "val_error": []}
    best_state, best_step, best_err = copy.deepcopy(network.state_dict()), 0, float("inf")
    running, first = 0.0, 1
    if resume is not None:
        tensors, record = resume
        network.load_state_dict(_prefixed(tensors, "net."))
        _load_adam(optimizer, tensors)
        generator.set_state(tensors["rng.generator"])
        torch.set_rng_state(tensors["rng.torch"])
        history, running, first = record["history"], float(record["running"]), int(record["step"]) + 1
        best_step, best_err = int(record["best_step"]), float(record["best_err"])
        best_state = _prefixed(tensors, "best.") or best_state
    bar = progress_bar(
        range(first, steps + 1),
        desc=label,
        disable=not progress,
        unit="step",
        dynamic_ncols=True,
        initial=first - 1,
        total=steps,
    )
    for step in bar:
        network.train()
        for group in optimizer.param_groups:  # a function of the step alone: a resumed run sets the same
            group["lr"] = learning_rate_at(step, steps, config.learning_rate, config.lr_decay)
        batch = data.sample(
            config.batch_size,
            config.max_observations,
            config.targets_per_sample,
            generator,
            config.mixup,
            config.mixup_parts,
        )
        weights = None
        if residual is not None:  # p drawn where training_loss would draw it: the same stream of draws
            weights = blend_weights(config.method, batch.size, network.robot_count, generator)
            batch = residual.apply(batch, weights)
        batch = batch.to(device)
        loss, parts = training_loss(
            network,
            batch,
            config.method,
            generator,
            config.acnmp_lambda,
            step <= config.mse_warmup,
            config.isolate_std,
            weights,
        )
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        running += float(loss.detach())
        if step % config.eval_every == 0 or step == steps:
            count = step - (history["step"][-1] if history["step"] else 0)
            history["step"].append(step)
            history["loss"].append(running / count)
            running = 0.0
            status = {"step": step, "loss": history["loss"][-1], "stage": stage}
            if validation is not None:
                err = (
                    validation_error(network)
                    if validation_error is not None
                    else mean_transfer_error(transfer_error_matrix(network, validation, config.eval_observations))
                )
                history["val_step"].append(step)
                history["val_error"].append(err)
                status["val_error"] = err
                if err < best_err:
                    best_state, best_step, best_err = copy.deepcopy(network.state_dict()), step, err
            if on_checkpoint is not None:
                tensors = {f"net.{k}": v.cpu() for k, v in network.state_dict().items()}
                tensors.update(_adam_tensors(optimizer))
                tensors["rng.generator"], tensors["rng.torch"] = generator.get_state(), torch.get_rng_state()
                if validation is not None:  # without validation the best is the last: no need to store it
                    tensors.update({f"best.{k}": v.cpu() for k, v in best_state.items()})
                on_checkpoint(
                    tensors,
                    {
                        "stage": stage,
                        "step": step,
                        "steps": steps,
                        "running": running,
                        "history": history,
                        "best_step": best_step,
                        "best_err": best_err,
                    },
                )
            bar.set_postfix({k: f"{v:.3g}" for k, v in status.items() if k not in ("step", "stage")})
            if on_network is not None:
                on_network(step, network)
            if stop_at is not None and step >= stop_at:
                break
            if callbacks is not None:
                callbacks.on_evaluation(steps, status)
                if callbacks.should_stop():
                    break
    if validation is None:
        best_state, best_step = copy.deepcopy(network.state_dict()), int(history["step"][-1])
    return best_state, best_step, best_err, history


def learning_rate_at(step: int, steps: int, rate: float, decay: float) -> float:
    """The learning rate of `step` (1..steps): `rate`, falling to 0 by a half cosine over the last
    `decay` share of the steps."""
    start = steps * (1.0 - decay)
    if decay <= 0 or step <= start:
        return rate
    return rate * 0.5 * (1.0 + math.cos(math.pi * (step - start) / (steps - start)))


def _prefixed(tensors: dict[str, torch.Tensor], prefix: str) -> dict[str, torch.Tensor]:
    return {k[len(prefix) :]: v for k, v in tensors.items() if k.startswith(prefix)}


def _adam_tensors(optimizer: torch.optim.Adam) -> dict[str, torch.Tensor]:
    """Adam's per-parameter state (step, exp_avg, exp_avg_sq) as flat named tensors."""
    out = {}
    for index, state in optimizer.state_dict()["state"].items():
        for key, value in state.items():
            out[f"adam.{index}.{key}"] = value.cpu() if torch.is_tensor(value) else torch.tensor(value)
    return out


def _load_adam(optimizer: torch.optim.Adam, tensors: dict[str, torch.Tensor]) -> None:
    state: dict[int, dict[str, torch.Tensor]] = {}
    for name, value in _prefixed(tensors, "adam.").items():
        index, key = name.split(".", 1)
        state.setdefault(int(index), {})[key] = value
    # Hyper-parameters (lr, betas) come from the freshly built optimiser: the config is checked equal.
    packed = optimizer.state_dict()
    packed["state"] = state
    optimizer.load_state_dict(packed)
