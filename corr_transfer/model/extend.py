"""Add a robot to a trained model without retraining what works.

The new robot's encoder and decoder are trained against the frozen common latent: the existing
robots' encoders give the latents of the paired demonstrations, and their decoders (also frozen)
decode whatever latent the new encoder gives. Each step blends, as the method does, the existing
robots' latents (random convex weights over those the demonstrations pair with the new robot) with
the new robot's own latent (a random share p); every paired robot's decoder is then fitted to its
targets. So the new decoder learns to read the common latent, and the new encoder to write it.
Every existing weight is left as it was, bit for bit: transfers among the old robots are unchanged.

The step kept is the one with the lowest held-out transfer error between the new robot and the
robots it is paired with (both directions), on a seeded share of the demonstrations.

A model that predicts with its linear-Gaussian head alone (predictor "head") is extended in closed form
instead (model/head_extend.py): the new robot's basis weights are regressed on the head's common latent
(its posterior given the paired old robots' demonstration of each task), so it joins the head's joint
Gaussian; the head's old robots, and so every transfer among them, are left exactly as they were. Its
network, unused, grows a fresh part for the new robot so that the file keeps one layout. A model whose
network adds to its head (head+network) or whose predictor is the GP is refused, saying why.
"""

from __future__ import annotations

import copy
import time
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import torch

from corr_transfer import settings
from corr_transfer.data.demonstration import Demonstration
from corr_transfer.model.batches import DemonstrationTensors
from corr_transfer.model.callbacks import TrainingCallbacks
from corr_transfer.model.closed_form_mix import MixedHead
from corr_transfer.model.config import TrainConfig
from corr_transfer.model.correspondence import CorrespondenceModel
from corr_transfer.model.device import device_of, resolve_device
from corr_transfer.model.evaluation import evenly_spaced
from corr_transfer.model.head_extend import ExtendedHead, extend_head
from corr_transfer.model.linear_gaussian import HeadError, LinearGaussianHead
from corr_transfer.model.methods import blend_weights, gaussian_nll
from corr_transfer.model.network import CorrespondenceNetwork
from corr_transfer.model.training import fit_normalizers, learning_rate_at, split_demonstrations
from corr_transfer.progress import progress_bar
from corr_transfer.robots import Robot, RobotSet, robot_set_from_dict

ALIGNMENT_WEIGHT = 1.0  # of the new latent's squared distance to the paired demonstration's common latent


class ExtendError(ValueError):
    """The model cannot be extended with this robot and these demonstrations."""


@dataclass
class ExtendResult:
    model: CorrespondenceModel
    history: dict[str, list[float]]
    summary: dict


def extended_robot_set(old: RobotSet, new: Robot, paired: RobotSet) -> RobotSet:
    """The model's robots, then `new`. Every other robot of `paired` (the demonstrations' robot set) must
    be one of the model's, defined the same way: the frozen encoders only understand what they were
    trained on."""
    if new.name in old:
        raise ExtendError(f"the model already has a robot '{new.name}'")
    for robot in paired:
        if robot.name == new.name:
            continue
        if robot.name not in old:
            raise ExtendError(
                f"robot '{robot.name}' of the demonstrations' robot set is neither in the model "
                f"({', '.join(old.names)}) nor the one added ('{new.name}')"
            )
        if robot.to_dict() != old[robot.name].to_dict():
            raise ExtendError(
                f"robot '{robot.name}' is defined differently from the model's: {robot.to_dict()} against "
                f"{old[robot.name].to_dict()}"
            )
    data = old.to_dict()
    data["robots"] = [*data["robots"], new.to_dict()]
    return robot_set_from_dict(data, "the extended robot set")


def _grown_network(old: CorrespondenceNetwork, new_state_size: int) -> CorrespondenceNetwork:
    """The old network with one more robot appended: its weights copied, the new robot's drawn afresh."""
    sizes = [*old.state_sizes, new_state_size]
    encoder = [m.out_features for m in old.encoder(0) if isinstance(m, torch.nn.Linear)]
    decoder = [m.out_features for m in old.decoder(0) if isinstance(m, torch.nn.Linear)][:-1]
    grown = CorrespondenceNetwork(sizes, encoder, decoder, old.aggregation, old.phase_features, old.linear_paths)
    new_index = len(sizes) - 1
    missing, unexpected = grown.load_state_dict(old.state_dict(), strict=False)
    if unexpected or any(f".{new_index}." not in key for key in missing):
        raise ExtendError(f"the model's network does not fit a grown copy: missing {missing}, unexpected {unexpected}")
    return grown


def _new_robot_parameters(network: CorrespondenceNetwork, index: int) -> list[torch.nn.Parameter]:
    """The parameters that belong to robot `index` alone (its encoder, decoder, scorer, linear paths)."""
    params = [*network.encoders[index].parameters(), *network.decoders[index].parameters()]
    if network.aggregation == "weighted":
        params += list(network.scorers[index].parameters())
    if network.linear_paths:
        params += [network.encoder_paths[index], network.decoder_paths[index]]
    return params


def _pair_error(
    network: CorrespondenceNetwork, data: DemonstrationTensors, indices: list[int], new: int, observations: int
) -> float:
    """Normalised transfer MSE on `data`, from the new robot to each paired old one and back."""
    network.eval()
    device = device_of(network)
    idx = evenly_spaced(data.grid_size, observations)
    phases = data.phases.unsqueeze(0).expand(data.count, -1).to(device)
    mask = torch.ones(data.count, len(idx), device=device)
    errors = []
    with torch.inference_mode():
        for s_pos, s in enumerate(indices):
            obs = torch.cat([data.phases[idx].expand(data.count, -1).unsqueeze(-1), data.states[s_pos][:, idx]], -1)
            latent = network.encode(s, obs.to(device), mask)
            for t_pos, t in enumerate(indices):
                if t != s and new in (s, t):
                    mean, _ = network.decode(t, latent, phases)
                    errors.append(float((mean.cpu() - data.states[t_pos]).square().mean()))
    return float(np.mean(errors))


def extend_config(model: CorrespondenceModel, *changes: dict[str, Any]) -> TrainConfig:
    """The settings an extension of `model` trains with: the model's own, but not its device (where a
    model was trained says nothing of where it is extended), with each of `changes` over them in turn."""
    known = {k: v for k, v in model.hyperparameters.items() if k in TrainConfig.model_fields and k != "device"}
    return settings.build(TrainConfig, known, *changes)


def extend_model(
    model: CorrespondenceModel,
    demos: list[Demonstration],
    paired: RobotSet,
    new_robot: str,
    config: TrainConfig | None = None,
    progress: bool = True,
    callbacks: TrainingCallbacks | None = None,
) -> ExtendResult:
    """Train robot `new_robot` of `paired` (the demonstrations' robot set: the new robot and the model's
    robots it is paired with) into `model`; `config` defaults to the model's own training settings.
    The result is a new model (the given one is not changed). `callbacks` hear of every evaluation (stage
    "extend"); their should_stop() ends the training there."""
    start = time.perf_counter()
    if new_robot not in paired:
        raise ExtendError(f"robot '{new_robot}' is not in the demonstrations' robot set ({', '.join(paired.names)})")
    robots = extended_robot_set(model.robots, paired[new_robot], paired)
    old_names = [n for n in paired.names if n != new_robot]  # at least one: a robot set has two or more
    if len(demos) < 2:
        raise ExtendError(f"need at least 2 paired demonstrations, got {len(demos)}")
    if config is None:
        config = extend_config(model)
    if model.head is not None:
        return _extend_head(model, demos, paired, new_robot, robots, old_names, config, start)
    names = [*old_names, new_robot]
    indices = [robots.index(n) for n in names]
    new = robots.index(new_robot)
    device = resolve_device(config.device)
    torch.manual_seed(config.seed)
    network = _grown_network(model.network, paired[new_robot].state_size).to(device)
    for p in network.parameters():
        p.requires_grad_(False)
    trained = _new_robot_parameters(network, new)
    for p in trained:
        p.requires_grad_(True)
    # The old robots keep the model's normalisation (their encoders were trained on it); the new one's is
    # fitted on the demonstrations held for training, as train() does.
    train_idx, val_idx = split_demonstrations(demos, config)
    new_norm, _ = fit_normalizers([demos[i] for i in train_idx], [new_robot], config)
    normalizers = [*model.normalizers, replace(new_norm[0], std_scale=1.0)]
    norms = [normalizers[i] for i in indices]
    train_data = DemonstrationTensors([demos[i] for i in train_idx], names, norms, config.grid_size)
    val_data = DemonstrationTensors([demos[i] for i in val_idx], names, norms, config.grid_size) if val_idx else None

    generator = torch.Generator().manual_seed(config.seed)
    optimizer = torch.optim.Adam(trained, lr=config.learning_rate)
    history: dict[str, list[float]] = {"step": [], "loss": [], "val_step": [], "val_error": []}
    best_state, best_step, best_err, running = None, 0, float("inf"), 0.0
    old_count = len(old_names)
    bar = progress_bar(range(1, config.steps + 1), desc=f"extend with {new_robot}", disable=not progress, unit="step")
    for step in bar:
        network.train()
        for group in optimizer.param_groups:
            group["lr"] = learning_rate_at(step, config.steps, config.learning_rate, config.lr_decay)
        batch = train_data.sample(
            config.batch_size,
            config.max_observations,
            config.targets_per_sample,
            generator,
            config.mixup,
            config.mixup_parts,
        ).to(device)
        with torch.no_grad():
            old = torch.stack([network.encode(indices[k], batch.obs[k], batch.masks[k]) for k in range(old_count)], 1)
            old_latent = network.blend(old, blend_weights("blend", batch.size, old_count, generator).to(device))
        share = torch.rand(batch.size, 1, generator=generator).to(device)
        new_latent = network.encode(new, batch.obs[-1], batch.masks[-1])
        latent = share * new_latent + (1 - share) * old_latent
        # The paired demonstration's place in the common latent is known (the frozen encoders give it): the
        # new encoder is pulled there directly, besides through what the decoders make of its latent.
        loss = ALIGNMENT_WEIGHT * (new_latent - old_latent).square().sum(dim=-1).mean()
        for k, r in enumerate(indices):
            mean, std = network.decode(r, latent, batch.target_phases)
            if step <= config.mse_warmup:
                loss = loss + gaussian_nll(mean.detach(), std, batch.targets[k])
                loss = loss + 0.5 * (batch.targets[k] - mean).square().sum(dim=-1).mean()
            else:
                loss = loss + gaussian_nll(mean, std, batch.targets[k])
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        running += float(loss.detach())
        if step % config.eval_every == 0 or step == config.steps:
            count = step - (history["step"][-1] if history["step"] else 0)
            history["step"].append(step)
            history["loss"].append(running / count)
            running = 0.0
            status = {"step": step, "loss": history["loss"][-1], "stage": "extend"}
            if val_data is not None:
                err = _pair_error(network, val_data, indices, new, config.eval_observations)
                history["val_step"].append(step)
                history["val_error"].append(err)
                status["val_error"] = err
                if err < best_err:
                    best_state, best_step, best_err = copy.deepcopy(network.state_dict()), step, err
            if callbacks is not None:
                callbacks.on_evaluation(config.steps, status)
                if callbacks.should_stop():
                    break
    if best_state is None:
        best_step = int(history["step"][-1])
    else:
        network.load_state_dict(best_state)
    for p in network.parameters():
        p.requires_grad_(False)
    network.cpu()  # a model, and its file, hold CPU tensors whichever device trained it
    durations = {**model.durations, new_robot: float(np.mean([d.trajectories[new_robot].duration for d in demos]))}
    summary = {
        "added_robot": new_robot,
        "paired_with": old_names,
        # As train()'s summary has them, so that what reports a training reports an extension alike.
        "steps_run": int(history["step"][-1]) if history["step"] else 0,
        "final_loss": history["loss"][-1] if history["loss"] else float("nan"),
        "resumed_from": None,
        "kept_step": best_step,
        "held_out_error": best_err if val_idx else None,
        "selection": (
            f"kept step {best_step}: lowest held-out transfer error between '{new_robot}' and "
            f"{', '.join(old_names)} ({best_err:.4g}, normalised MSE) on {len(val_idx)} demonstration(s)"
            if val_idx
            else f"kept the final step {best_step}: too few demonstrations to hold any out"
        ),
        "train_demos": [demos[i].task for i in train_idx],
        "validation_demos": [demos[i].task for i in val_idx],
        "seconds": time.perf_counter() - start,
        "std_scale": None,
    }
    info = {**model.info, "lineage": [*model.info.get("lineage", []), {"added": new_robot, **summary}]}
    extended = CorrespondenceModel(robots, network, normalizers, durations, model.method, model.hyperparameters, info)
    return ExtendResult(extended, history, summary)


def _extend_head(
    model: CorrespondenceModel,
    demos: list[Demonstration],
    paired: RobotSet,
    new_robot: str,
    robots: RobotSet,
    old_names: list[str],
    config: TrainConfig,
    start: float,
) -> ExtendResult:
    """extend_model for a model that predicts with its linear-Gaussian head alone (module docstring)."""
    if isinstance(model.head, MixedHead):
        raise ExtendError(
            "extend supports the linear-Gaussian head (predictor head) and the network; this model predicts with "
            "the mix of the head and the GP (predictor mix), whose GP has no common latent to regress a new robot "
            "on: train a model with the new robot instead (corr-transfer train)"
        )
    if not isinstance(model.head, LinearGaussianHead | ExtendedHead):
        raise ExtendError(
            f"the model predicts with a {type(model.head).__name__} (the GP), which is fitted on every robot's "
            "demonstrations together and has no common latent to regress a new robot on: train a model with "
            "the new robot instead (corr-transfer train), or extend a model whose predictor is head or network"
        )
    if model.head_role != "alone":
        raise ExtendError(
            "the model's network adds its residual to its linear-Gaussian head (predictor head+network); "
            "extending such a model is not supported: train one with the new robot (corr-transfer train), or "
            "extend a model whose predictor is head or network"
        )
    try:
        head = extend_head(model.head, demos, robots, new_robot)
    except HeadError as exc:
        raise ExtendError(str(exc)) from None
    torch.manual_seed(config.seed)
    network = _grown_network(model.network, paired[new_robot].state_size)  # unused: keeps the file's layout
    for p in network.parameters():
        p.requires_grad_(False)
    new_norm, _ = fit_normalizers(demos, [new_robot], config)
    normalizers = [*model.normalizers, replace(new_norm[0], std_scale=1.0)]
    added = head.added[-1]
    selection = (
        f"regressed '{new_robot}''s weights on the head's common latent given {', '.join(old_names)}: ridge "
        f"{added.ridge:.3g} by leave-one-out over {len(demos)} demonstrations (error "
        f"{added.selection['loo_error']:.4g}, scaled MSE); std scale {added.std_scale:.3g}"
    )
    summary = {
        "added_robot": new_robot,
        "paired_with": old_names,
        "predictor": "head",
        "steps_run": 0,
        "final_loss": float("nan"),
        "resumed_from": None,
        "kept_step": 0,
        "held_out_error": added.selection["loo_error"],
        "selection": selection,
        "train_demos": [d.task for d in demos],
        "validation_demos": [],
        "seconds": time.perf_counter() - start,
        "std_scale": added.std_scale,
    }
    info = {**model.info, "lineage": [*model.info.get("lineage", []), {"added": new_robot, **summary}]}
    extended = CorrespondenceModel(
        robots, network, normalizers, head.durations, model.method, model.hyperparameters, info, head, "alone"
    )
    return ExtendResult(extended, {"step": [], "loss": [], "val_step": [], "val_error": []}, summary)
