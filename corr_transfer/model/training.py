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

The loop itself is in training_loop.py, the check that a checkpoint fits in training_resume.py;
the losses and batches are in methods.py and batches.py.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from corr_transfer.data.demonstration import Demonstration
from corr_transfer.model.batches import DemonstrationTensors
from corr_transfer.model.callbacks import TrainingCallbacks
from corr_transfer.model.checkpoint import load_training_state, remove_training_state, save_training_state

# Re-exported (`X as X`) for the CLI, the node, benchmarks and tests that import them from here:
from corr_transfer.model.config import TrainConfig as TrainConfig
from corr_transfer.model.correspondence import CorrespondenceModel
from corr_transfer.model.device import resolve_device
from corr_transfer.model.evaluation import held_out_scores, state_scales
from corr_transfer.model.heads import HEAD_KINDS, describe_head, fit_head
from corr_transfer.model.linear_gaussian import LinearGaussianHead
from corr_transfer.model.network import CorrespondenceNetwork
from corr_transfer.model.normalization import CONSTANT_STD, Normalizer, constant_dimensions
from corr_transfer.model.residual import ResidualTargets, start_at_zero
from corr_transfer.model.std_calibration import calibrated, std_calibration
from corr_transfer.model.training_loop import Checkpointer, fit_steps
from corr_transfer.model.training_loop import denormals_flushed as denormals_flushed
from corr_transfer.model.training_loop import learning_rate_at as learning_rate_at
from corr_transfer.model.training_resume import RUN_ONLY as RUN_ONLY
from corr_transfer.model.training_resume import CheckpointMismatch, _config_record, resume_point
from corr_transfer.model.training_resume import checkpoint_differences as checkpoint_differences
from corr_transfer.robots import RobotSet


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
    callbacks: TrainingCallbacks | None,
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
    if callbacks is not None:
        callbacks.on_model(0, model)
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
    callbacks: TrainingCallbacks | None = None,
    data_digest: str = "",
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

    `callbacks` (model/callbacks.py) hear of every evaluation and of the model as it trains; their
    should_stop() ends the training early (the best model so far is kept).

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
        return _train_head(
            seen, robots, config, data_digest, callbacks, start, [d.task for d in demos if d not in seen]
        )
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
    if callbacks is not None:

        def live(step: int, net: CorrespondenceNetwork) -> None:
            callbacks.on_model(step, with_head(net, normalizers))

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
        best_state, best_step, best_err, history = fit_steps(
            network,
            train_data,
            config,
            config.steps,
            val_data,
            progress,
            f"train {config.method}",
            callbacks,
            live,
            resume=saved,
            stop_at=stop_at,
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
        best_state, _, _, refit_history = fit_steps(
            network,
            all_data,
            config,
            max(best_step, config.eval_every),
            None,
            progress,
            "refit on all",
            callbacks,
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
