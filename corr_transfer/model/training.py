"""Batched training with model selection by held-out transfer error.

With about ten demonstrations the network overfits fast: its likelihood keeps
improving while its transfer to unseen tasks gets worse. So, like the published
CNMP code keeping its best-validation model, training holds out some
demonstrations, measures transfer error on them as it goes, and keeps the best
step; then (refit, the default) it trains again on every demonstration for that
many steps, so no demonstration is wasted on choosing.

Two regularisers around the paper's method, measured on the ACNMP experiment-4
data and a synthetic 3-robot set (test MSE 0.083 -> 0.055 rad^2 on the former):
mixup of whole paired demonstrations (same weights for every robot, so the latent
learns tasks between the demonstrated ones) and a warm-up that fits the means by
squared error before the Gaussian likelihood takes over.

Resumable: given a `checkpoint` path, train() writes the whole training state there
at every evaluation (atomically), and with `resume` continues a killed training from
it. Everything random comes from the saved generators and the optimiser's moments are
saved too, so a resumed training ends with exactly the weights of an uninterrupted
one (same config, data, torch version and thread count).

Over 400 lines because the staged training (selection, refit, checkpoints, resume) is one loop whose
stages share their state; the losses and batches are in methods.py and batches.py.
"""

from __future__ import annotations

import copy
import json
import math
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from corr_transfer import settings
from corr_transfer.data.demonstration import Demonstration
from corr_transfer.model.batches import DemonstrationTensors
from corr_transfer.model.checkpoint import (
    load_training_state,
    read_training_metadata,
    remove_training_state,
    save_training_state,
)
from corr_transfer.model.config import TrainConfig
from corr_transfer.model.correspondence import CorrespondenceModel
from corr_transfer.model.device import device_of, resolve_device
from corr_transfer.model.evaluation import (
    held_out_scores,
    mean_transfer_error,
    state_scales,
    transfer_error_matrix,
)
from corr_transfer.model.heads import HEAD_KINDS, describe_head, fit_head
from corr_transfer.model.linear_gaussian import LinearGaussianHead
from corr_transfer.model.methods import blend_weights, training_loss
from corr_transfer.model.network import CorrespondenceNetwork
from corr_transfer.model.normalization import CONSTANT_STD, Normalizer, constant_dimensions
from corr_transfer.model.residual import ResidualTargets, start_at_zero
from corr_transfer.progress import progress_bar
from corr_transfer.robots import RobotSet

# A calibration factor outside this range means the std is broken rather than mis-scaled: it is clipped.
STD_SCALE_RANGE = (0.1, 10.0)


def std_calibration(
    model: CorrespondenceModel,
    held_out: list[Demonstration],
    train_demos: list[Demonstration],
    observations: int,
    grid_size: int,
) -> dict[str, float]:
    """Per robot, the factor that puts 95 % of `held_out`'s transferred points within 2 predicted std
    (evaluation.held_out_scores), clipped into STD_SCALE_RANGE."""
    grid = np.linspace(0.0, 1.0, grid_size)
    scores = held_out_scores(model, held_out, state_scales(train_demos, model.robots.names, grid), observations, grid)
    return {name: float(np.clip(value, *STD_SCALE_RANGE)) for name, value in scores.std_scale.items()}


def calibrated(model: CorrespondenceModel, std_scale: dict[str, float]) -> CorrespondenceModel:
    """`model` with each named robot's std multiplied by its factor (others as they were), in place."""
    model.normalizers = [
        replace(norm, std_scale=float(std_scale.get(name, norm.std_scale)))
        for name, norm in zip(model.robots.names, model.normalizers)
    ]
    return model


@dataclass
class TrainResult:
    model: CorrespondenceModel
    history: dict[str, list[float]] = field(default_factory=dict)
    summary: dict = field(default_factory=dict)


def split_demonstrations(demos: list[Demonstration], config: TrainConfig) -> tuple[list[int], list[int]]:
    """Seeded (train, validation) indices; no validation for too few demonstrations."""
    n = len(demos)
    if n < config.min_demos_for_validation or config.validation_fraction == 0:
        return list(range(n)), []
    held = max(1, int(round(n * config.validation_fraction)))
    order = np.random.default_rng(config.seed).permutation(n)
    return sorted(order[held:].tolist()), sorted(order[:held].tolist())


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
def _fit(
    network: CorrespondenceNetwork,
    data: DemonstrationTensors,
    config: TrainConfig,
    steps: int,
    validation: DemonstrationTensors | None,
    progress: bool,
    label: str,
    on_step: Callable[[int, dict], bool] | None,
    on_eval: Callable[[int, CorrespondenceNetwork], None] | None = None,
    stage: str = "select",
    resume: tuple[dict[str, torch.Tensor], dict] | None = None,
    on_checkpoint: Checkpointer | None = None,
    residual: ResidualTargets | None = None,
    validation_error: Callable[[CorrespondenceNetwork], float] | None = None,
) -> tuple[dict, int, float, dict[str, list[float]]]:
    """Train `steps` steps; return (best state, best step, best val error, history).

    `stage` ("select" while choosing the step on held-out data, "refit" after) goes into
    every status passed to on_step, so a progress display can tell the two apart.
    `on_checkpoint` gets the full state at every evaluation, before on_step (so a
    progress message for step N means the checkpoint of step N is on disk); `resume`
    is such a state to continue from. `residual`: the network learns the head's cross-fitted residual
    (model/residual.py); `validation_error(network)` then measures the held-out error of head and network.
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
            if on_eval is not None:
                on_eval(step, network)
            if on_step is not None and not on_step(steps, status):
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


# Settings of where a training runs, not of what it computes: a checkpoint resumes under other values.
RUN_ONLY = ("device",)


class CheckpointMismatch(ValueError):
    """A training checkpoint was made with another config, dataset or robot set: resuming would mix."""


def _config_record(config: TrainConfig) -> dict:
    return settings.record(config)


def checkpoint_differences(
    meta: dict, config: TrainConfig, robots: RobotSet | None = None, data_digest: str | None = None
) -> list[str]:
    """Why a checkpoint's record does not fit this training ([] if it does); None skips a check."""

    def as_stored(record: dict) -> dict:  # as the checkpoint's JSON metadata holds it
        return json.loads(json.dumps(record))

    now = as_stored(_config_record(config))
    # An option the checkpoint does not record was added since it was made: it trained with the default.
    saved = {**as_stored(_config_record(TrainConfig())), **meta.get("config", {})}
    diffs = [
        f"{k} {saved.get(k)!r} in the checkpoint, now {now.get(k)!r}"
        for k in sorted(set(saved) | set(now))
        if saved.get(k) != now.get(k) and k not in RUN_ONLY
    ]
    if robots is not None and meta.get("robots") != as_stored(robots.to_dict()):
        diffs.append("another robot set")
    if data_digest is not None and meta.get("data_digest") != data_digest:
        diffs.append(f"another dataset (digest {str(meta.get('data_digest'))[:12]}, now {data_digest[:12]})")
    return diffs


def resume_point(
    checkpoint: str | Path, config: TrainConfig, robots: RobotSet | None = None, data_digest: str | None = None
) -> dict | None:
    """Where train(..., checkpoint, resume=True) would continue: {"stage", "step", "steps"}.

    None if there is no checkpoint. Raises CheckpointMismatch if it was made for another
    config, robot set or dataset (a None argument skips that check), and
    TrainingCheckpointError if the file is damaged.
    """
    path = Path(checkpoint)
    if not path.exists():
        return None
    meta = read_training_metadata(path)
    diffs = checkpoint_differences(meta, config, robots, data_digest)
    if diffs:
        raise CheckpointMismatch(
            f"{path} is a checkpoint of another training ({'; '.join(diffs)}): resuming would mix two trainings"
        )
    return {"stage": meta["stage"], "step": int(meta["step"]), "steps": int(meta["steps"])}


def fit_normalizers(
    demos: list[Demonstration], names: list[str], config: TrainConfig
) -> tuple[list[Normalizer], dict[str, np.ndarray]]:
    """One normaliser per robot, of the configured kind, fitted on `demos` on the training grid; and, per
    robot, which of its dimensions that fit takes as constant (normalization.CONSTANT_STD)."""
    grid = np.linspace(0.0, 1.0, config.grid_size)
    normalizers, constant = [], {}
    for name in names:
        states = np.stack([d.trajectories[name].at_phases(grid) for d in demos])
        normalizers.append(Normalizer.fit_kind(config.normalization, states))
        constant[name] = constant_dimensions(states)
    return normalizers, constant


def constant_dimensions_note(summary: dict) -> str:
    """'' or one line naming the dimensions a model took as constant (for the CLI and the node)."""
    held = summary.get("constant_dimensions") or {}
    if not held:
        return ""
    named = "; ".join(f"{robot}: {', '.join(dims)}" for robot, dims in held.items())
    return (
        f"taken as constant, not scaled up, and generated as the demonstrations' mean (std under "
        f"{CONSTANT_STD:g} over them): {named}"
    )


def _constant_names(robots: RobotSet, constant: dict[str, np.ndarray]) -> dict[str, list[str]]:
    """Per robot with any, the names of the dimensions taken as constant: worth telling the user, as
    the model will not follow them."""
    return {
        r.name: [dim for dim, flag in zip(r.dimensions, constant[r.name]) if flag]
        for r in robots
        if constant[r.name].any()
    }


def _network(robots: RobotSet, config: TrainConfig) -> CorrespondenceNetwork:
    """A freshly initialised network of the configured shape (draws from torch's global generator); a residual
    network's output layers start at zero (model/residual.py)."""
    network = CorrespondenceNetwork(
        [r.state_size for r in robots],
        config.encoder_layers,
        config.decoder_layers,
        config.aggregation,
        config.phase_features,
        config.linear_paths,
    )
    return start_at_zero(network) if config.predictor == "head+network" else network


def _residual_head(config: TrainConfig, demos: list[Demonstration], robots: RobotSet) -> LinearGaussianHead | None:
    """The head a "head+network" training learns the residual of, fitted on `demos` (None for other predictors)."""
    if config.predictor != "head+network":
        return None
    if config.method == "acnmp":
        raise ValueError(
            "predictor head+network trains with method blend or binary: acnmp decodes each robot's own latent, "
            "which has no head conditioning to be the residual of"
        )
    return LinearGaussianHead.fit(demos, robots, grid_size=config.grid_size)


def _train_head(
    demos: list[Demonstration],
    robots: RobotSet,
    config: TrainConfig,
    data_digest: str,
    on_eval: Callable[[int, CorrespondenceModel], None] | None,
    start: float,
    held_out: list[str],
) -> TrainResult:
    """A model that predicts with a closed-form head alone (config.predictor "head" or "gp"); its network
    is built but never trained or used, so that the model file keeps one layout."""
    head = fit_head(config.predictor, demos, robots, config.grid_size)
    normalizers, constant = fit_normalizers(demos, robots.names, config)
    durations = {n: float(np.mean([d.trajectories[n].duration for d in demos])) for n in robots.names}
    torch.manual_seed(config.seed)
    model = CorrespondenceModel(
        robots, _network(robots, config), normalizers, durations, config.method, _config_record(config), head=head
    )
    if on_eval is not None:
        on_eval(0, model)
    summary = {
        "method": config.method,
        "predictor": config.predictor,
        "head": describe_head(head),
        "steps_run": 0,
        "kept_step": 0,
        "selection": f"{describe_head(head)}; no network",
        "final_loss": float("nan"),
        "held_out_error": None,
        "train_demos": [d.task for d in demos],
        "validation_demos": held_out,
        "seconds": time.perf_counter() - start,
        "data_digest": data_digest,
        "resumed_from": None,
        "constant_dimensions": _constant_names(robots, constant),
        "std_scale": None,
        "device": "cpu",
    }
    model.info = summary
    return TrainResult(model, {"step": [], "loss": [], "val_step": [], "val_error": []}, summary)


def train(
    demos: list[Demonstration],
    robots: RobotSet,
    config: TrainConfig | None = None,
    progress: bool = True,
    on_step: Callable[[int, dict], bool] | None = None,
    data_digest: str = "",
    on_eval: Callable[[int, CorrespondenceModel], None] | None = None,
    checkpoint: str | Path | None = None,
    resume: bool = True,
    held_out: list[int] | None = None,
    stop_at: int | None = None,
) -> TrainResult:
    """Fit a correspondence model on paired demonstrations.

    `held_out`: indices of the demonstrations to choose the step on, instead of the seeded
    validation_fraction split (cross-validation folds, model/search.py). `stop_at`: end the
    first stage at this step (an evaluation step), keeping the learning-rate schedule of
    config.steps: a refit that repeats the step a search chose.

    `on_step(total_steps, status)` is called at every evaluation; returning False
    stops training early (the best model so far is kept).

    `checkpoint`: a file to keep the training state in, rewritten atomically at every
    evaluation (see corr_transfer.model.checkpoint.training_checkpoint_path). With
    `resume`, an existing checkpoint is continued from, after checking that it was made
    with this config, robot set and `data_digest` (CheckpointMismatch if not: nothing is
    mixed); without, it is deleted and training starts afresh. The checkpoint is left in
    place at the end: remove it (remove_training_state) once the model is saved, so a
    kill between the two still leaves something to resume from.
    """
    config = config or TrainConfig()
    device = resolve_device(config.device)
    if len(demos) < 2:
        raise ValueError(f"need at least 2 paired demonstrations, got {len(demos)}")
    start = time.perf_counter()
    ckpt = Path(checkpoint) if checkpoint is not None else None
    saved: tuple[dict[str, torch.Tensor], dict] | None = None
    if ckpt is not None and ckpt.exists():
        if resume:
            resume_point(ckpt, config, robots, data_digest)  # raises on any mismatch
            saved = load_training_state(ckpt)
        else:
            # Starting afresh: an old checkpoint must not be resumed later by mistake.
            remove_training_state(ckpt)
    saved_meta = saved[1] if saved else {}
    torch.manual_seed(config.seed)
    names = robots.names
    hyper = _config_record(config)
    if held_out is not None:
        val_idx = sorted(set(held_out))
        train_idx = [i for i in range(len(demos)) if i not in set(val_idx)]
    else:
        train_idx, val_idx = split_demonstrations(demos, config)
    if config.predictor in HEAD_KINDS:
        # A closed-form head has no steps to choose: it fits on every demonstration it may see (a fold's
        # training part when `held_out` is given) and chooses its own settings by leave-one-out there.
        seen = [demos[i] for i in train_idx] if held_out is not None else demos
        return _train_head(seen, robots, config, data_digest, on_eval, start, [d.task for d in demos if d not in seen])
    # Normalise by the training demonstrations only, so validation stays unseen.
    normalizers, constant = fit_normalizers([demos[i] for i in train_idx], names, config)
    train_data = DemonstrationTensors(
        [demos[i] for i in train_idx], names, normalizers, config.grid_size, config.mixup_neighbours
    )
    val_data = (
        DemonstrationTensors([demos[i] for i in val_idx], names, normalizers, config.grid_size) if val_idx else None
    )
    network = _network(robots, config).to(device)
    durations = {n: float(np.mean([d.trajectories[n].duration for d in demos])) for n in names}
    train_demos = [demos[i] for i in train_idx]
    head = _residual_head(config, train_demos, robots)
    role = "residual" if head is not None else "alone"
    residual = (
        ResidualTargets(head, len(train_demos), names, normalizers, config.grid_size) if head is not None else None
    )

    def with_head(net: CorrespondenceNetwork, norms: list[Normalizer]) -> CorrespondenceModel:
        return CorrespondenceModel(robots, net, norms, durations, config.method, head=head, head_role=role)

    validation_error = None
    if head is not None and val_idx:
        val_demos, val_grid = [demos[i] for i in val_idx], np.linspace(0.0, 1.0, config.grid_size)
        val_scales = state_scales(train_demos, names, val_grid)

        def validation_error(net: CorrespondenceNetwork) -> float:
            return held_out_scores(
                with_head(net, normalizers), val_demos, val_scales, config.eval_observations, val_grid
            ).error

    earlier_seconds = float(saved_meta.get("seconds", 0.0))

    def checkpointer(stage_normalizers: list[Normalizer], select: dict | None) -> Checkpointer | None:
        if ckpt is None:
            return None

        def write(tensors: dict[str, torch.Tensor], record: dict) -> None:
            for name, norm in zip(names, stage_normalizers):
                tensors[f"norm.{name}.mean"] = torch.tensor(norm.mean, dtype=torch.float64)
                tensors[f"norm.{name}.std"] = torch.tensor(norm.std, dtype=torch.float64)
            save_training_state(
                ckpt,
                tensors,
                {
                    **record,
                    "select": select,
                    "config": hyper,
                    "data_digest": data_digest,
                    "robots": robots.to_dict(),
                    "seconds": earlier_seconds + time.perf_counter() - start,
                    "torch": torch.__version__,
                },
            )

        return write

    def check_normalizers(stage_normalizers: list[Normalizer]) -> None:
        # Same data gives the same normalisation; a difference means the code computing it changed.
        assert saved is not None  # only called on a resumed training
        tensors = saved[0]
        for name, norm in zip(names, stage_normalizers):
            if not (
                np.array_equal(tensors[f"norm.{name}.mean"].numpy(), norm.mean)
                and np.array_equal(tensors[f"norm.{name}.std"].numpy(), norm.std)
            ):
                raise CheckpointMismatch(
                    f"{ckpt}: normalisation of '{name}' differs from the checkpoint's "
                    f"(another version of corr_transfer?): resuming would mix two trainings"
                )

    live = None
    if on_eval is not None:

        def live(step: int, net: CorrespondenceNetwork) -> None:
            on_eval(step, with_head(net, normalizers))

    resumed_from = {"stage": saved_meta["stage"], "step": int(saved_meta["step"])} if saved else None
    std_scale: dict[str, float] = {}
    if saved and saved_meta["stage"] == "refit":
        # The selection finished before the kill: its outcome is in the checkpoint.
        select = saved_meta["select"]
        best_step, best_err, history = int(select["best_step"]), float(select["best_err"]), select["history"]
        std_scale = dict(select.get("std_scale") or {})
        best_state = None
    else:
        if saved:
            check_normalizers(normalizers)
        select_step = on_step
        if stop_at is not None:

            def select_step(total: int, status: dict) -> bool:
                return status["step"] < stop_at and (on_step is None or on_step(total, status))

        best_state, best_step, best_err, history = _fit(
            network,
            train_data,
            config,
            config.steps,
            val_data,
            progress,
            f"train {config.method}",
            select_step,
            live,
            resume=saved,
            on_checkpoint=checkpointer(normalizers, None),
            residual=residual,
            validation_error=validation_error,
        )
        if config.calibrate_std and val_idx:
            network.load_state_dict(best_state)
            chosen = with_head(network, normalizers)
            std_scale = std_calibration(
                chosen,
                [demos[i] for i in val_idx],
                [demos[i] for i in train_idx],
                config.eval_observations,
                config.grid_size,
            )
    stopped = history["step"][-1] if history["step"] else 0
    if val_idx:
        reason = (
            f"kept step {best_step} of {stopped}: lowest held-out transfer error "
            f"({best_err:.4g}, normalised MSE) on {len(val_idx)} demonstration(s) not trained on"
        )
    else:
        why = (
            "none held out (validation_fraction 0)"
            if config.validation_fraction == 0
            else f"only {len(demos)} demonstration(s), too few to hold any out"
        )
        reason = f"kept the final step {best_step}: {why}"
    if config.refit and val_idx:
        # Same number of steps on all the data: the held-out ones were only for choosing.
        normalizers, constant = fit_normalizers(demos, names, config)
        all_data = DemonstrationTensors(demos, names, normalizers, config.grid_size, config.mixup_neighbours)
        head = _residual_head(config, demos, robots)
        residual = ResidualTargets(head, len(demos), names, normalizers, config.grid_size) if head is not None else None
        network = _network(robots, config).to(device)
        torch.manual_seed(config.seed)
        refit_resume = saved if saved and saved_meta["stage"] == "refit" else None
        if refit_resume:
            check_normalizers(normalizers)
        select = {"best_step": best_step, "best_err": best_err, "history": history, "std_scale": std_scale}
        best_state, _, _, refit_history = _fit(
            network,
            all_data,
            config,
            max(best_step, config.eval_every),
            None,
            progress,
            "refit on all",
            on_step,
            stage="refit",
            resume=refit_resume,
            on_checkpoint=checkpointer(normalizers, select),
            residual=residual,
        )
        history["refit_loss"] = refit_history["loss"]
        reason += f"; then refit on all {len(demos)} demonstrations for {max(best_step, config.eval_every)} steps"
    assert best_state is not None  # set by the selection stage, or by the refit
    network.load_state_dict(best_state)
    network.cpu()  # a model, and its file, hold CPU tensors whichever device trained it
    if resumed_from:
        reason += f" (resumed from a checkpoint at {resumed_from['stage']} step {resumed_from['step']})"
    elapsed = earlier_seconds + time.perf_counter() - start
    summary = {
        "method": config.method,
        "steps_run": stopped,
        "kept_step": best_step,
        "selection": reason,
        "final_loss": history["loss"][-1] if history["loss"] else float("nan"),
        "held_out_error": best_err if val_idx else None,
        "train_demos": [demos[i].task for i in train_idx],
        "validation_demos": [demos[i].task for i in val_idx],
        "seconds": elapsed,
        "data_digest": data_digest,
        "resumed_from": resumed_from,
        "constant_dimensions": _constant_names(robots, constant),  # as the kept normalisers took them
        "std_scale": std_scale or None,
        "device": str(device),
    }
    if head is not None:
        summary["predictor"] = config.predictor
        summary["head"] = describe_head(head)
    model = calibrated(
        CorrespondenceModel(
            robots, network, normalizers, durations, config.method, hyper, summary, head=head, head_role=role
        ),
        std_scale,
    )
    return TrainResult(model, history, summary)
