"""Every training setting, defined once: name, type, default, allowed range, one line of help.

`corr-transfer train`'s flags, the trainer node's ROS parameters and the YAML presets under
config/train/ are all derived from these classes (corr_transfer.settings); none is kept by hand.

The defaults are the starting point of `--recipe auto`'s search and what `--recipe defaults`
trains. Where the paper states a value (network sizes, the mean pooling, the phase alone as the
decoder's input, p drawn uniformly) the default is the paper's; the rest are documented in
docs/method.md with where each came from.
"""

from __future__ import annotations

import shlex
from pathlib import Path
from typing import Any, Literal, get_args

from pydantic import BaseModel, ConfigDict, Field, field_validator

from corr_transfer import settings
from corr_transfer.model.choices import DECODER_LAYERS, ENCODER_LAYERS, Aggregation, Device, Method
from corr_transfer.model.normalization import Normalization

Layers = tuple[int, ...]
# What predicts: the paper's network alone, a closed-form head alone (or the head's and the GP's predictions
# mixed), or the network on the head's residual.
PredictorKind = Literal["network", "head", "gp", "mix", "head+network"]
PREDICTORS: tuple[str, ...] = get_args(PredictorKind)


class TrainConfig(BaseModel):
    """One training's settings (immutable: `replace` gives a checked copy)."""

    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True)

    predictor: PredictorKind = Field(
        "network",
        description="network: the paper's blended CNMP alone; head: the multi-robot linear-Gaussian model "
        "(closed form, model/linear_gaussian.py); gp: Gaussian-process regression from the source's observations; "
        "mix: the head's and the GP's predictions mixed by a weight chosen by leave-one-out "
        "(model/closed_form_mix.py); "
        "head+network: the blended CNMP trained on the head's cross-fitted residual",
    )
    method: Method = Field(
        "blend",
        description="blend: the paper's convex combination; binary: p one-hot; acnmp: separate latents "
        "with an alignment loss",
    )
    steps: int = Field(2000, ge=1, le=1_000_000, description="training steps")
    seed: int = Field(0, ge=0, le=2**31 - 1, description="random seed")
    batch_size: int = Field(32, ge=1, le=4096, description="demonstrations (or mixtures) per gradient step")
    learning_rate: float = Field(1e-3, gt=0, le=1.0, description="Adam's learning rate")
    lr_decay: float = Field(
        0.0,
        ge=0,
        le=1,
        description="lower the learning rate to 0 by a half cosine over this final share of the steps (0: constant)",
    )
    max_observations: int = Field(10, ge=1, le=1000, description="most observations an encoder sees per sample")
    targets_per_sample: int = Field(10, ge=1, le=1000, description="target phases per sample and robot")
    grid_size: int = Field(128, ge=8, le=4096, description="phases each demonstration is resampled on")
    acnmp_lambda: float = Field(1.0, ge=0, le=1000, description="weight of the latent alignment loss (acnmp only)")
    eval_every: int = Field(
        100,
        ge=1,
        le=1_000_000,
        description="steps between evaluations on the held-out demonstrations (and checkpoints)",
    )
    eval_observations: int = Field(
        5, ge=1, le=1000, description="observations per source robot when the held-out transfer error is measured"
    )
    validation_fraction: float = Field(
        0.2,
        ge=0,
        lt=1,
        description="share of demonstrations held out to choose the step kept (0: train on all and keep the last step)",
    )
    min_demos_for_validation: int = Field(
        4, ge=2, le=1000, description="fewer demonstrations than this: none is held out"
    )
    device: Device = Field(
        "auto",
        description="where training runs: auto (CUDA when torch sees a GPU, else the CPU), cpu or cuda; "
        "the batches are the same on every device, the results equal to float rounding",
    )
    calibrate_std: bool = Field(
        True,
        description="scale each robot's predicted std so that 95 % of the points "
        "of the demonstrations held out to choose the step (or the search's folds) lie "
        "within 2 std (false: the likelihood's own std, the paper's)",
    )
    refit: bool = Field(
        True, description="after choosing the step count on held-out data, retrain on all demonstrations"
    )
    mixup: float = Field(
        1.0, ge=0, le=1, description="share of training samples that mix paired demonstrations (0: none)"
    )
    mixup_parts: int = Field(2, ge=1, le=16, description="demonstrations per mixture")
    mixup_neighbours: int = Field(
        0, ge=0, le=1000, description="mix each demonstration only with its K nearest (0: with any)"
    )
    mse_warmup: int = Field(
        500,
        ge=0,
        le=1_000_000,
        description="first steps fit the means by squared error "
        "before the Gaussian likelihood (0: likelihood from the start; at least steps: squared "
        "error throughout)",
    )
    isolate_std: bool = Field(
        False,
        description="while the means fit by squared error, train the standard "
        "deviations on their own output weights only, so they cannot pull the means",
    )
    encoder_layers: Layers = Field(
        ENCODER_LAYERS, description="each encoder's layer sizes, the last being the latent's (default: the paper's)"
    )
    decoder_layers: Layers = Field(
        DECODER_LAYERS, description="each decoder's hidden layer sizes (default: the paper's)"
    )
    aggregation: Aggregation = Field(
        "mean",
        description="how each encoder pools its observations: mean (the paper's) or weighted (by a learned "
        "score per observation)",
    )
    phase_features: int = Field(
        0,
        ge=0,
        le=16,
        description="give the decoders sin and cos of the phase at F "
        "frequencies besides the phase (0: the phase alone, the paper's)",
    )
    linear_paths: int = Field(
        0,
        ge=0,
        le=64,
        description="a linear path beside each encoder and decoder, its "
        "weights varying with the phase over K bumps, so the network can represent a linear "
        "regression (0: none, the paper's)",
    )
    normalization: Normalization = Field(
        "state",
        description="state: each dimension's mean and std; task: deviations from the mean demonstration, "
        "scaled by the spread between demonstrations; centred: deviations from the mean demonstration at each "
        "dimension's overall scale",
    )

    @field_validator("encoder_layers", "decoder_layers")
    @classmethod
    def _layer_sizes(cls, sizes: Layers) -> Layers:
        if not sizes or min(sizes) < 1:
            raise ValueError(f"one or more layer sizes of at least 1, got {list(sizes)}")
        return sizes

    def replace(self, **changes: Any) -> TrainConfig:
        """A copy with `changes`, checked like any other (SettingsError names a bad key)."""
        return settings.build(TrainConfig, settings.record(self), changes)


class SearchConfig(BaseModel):
    """How `--recipe auto` searches (model/search.py)."""

    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True)

    search_budget: float = Field(
        300.0,
        gt=0,
        le=7 * 24 * 3600,
        description="seconds the settings search may take "
        "before the refit (once a trial has completed, a trial past it is ended)",
    )
    search_trials: int = Field(
        24,
        ge=1,
        le=100_000,
        description="most trials the search runs (this process's; with a shared study, the study's total)",
    )
    folds: int = Field(3, ge=2, le=50, description="cross-validation folds over whole demonstrations")
    search_confirm: int = Field(
        3,
        ge=0,
        le=100,
        description="the best this many trials are scored again on a second, differently seeded fold split "
        "and the winner is the best on both splits' mean, once twice as many trials have completed (0 or 1: "
        "never); its time is kept out of the budget's trials",
    )
    search_jobs: int = Field(
        2,
        ge=1,
        le=256,
        description="processes that train a trial's folds side by side (at "
        "most one per fold; the results do not depend on it)",
    )
    study_storage: str = Field(
        "",
        description="an Optuna storage URL (e.g. sqlite:///study.db) so that several "
        "processes or machines work on one study ('': in memory)",
    )
    study_name: str = Field(
        "", description="the study's name in that storage ('': one derived from the data, the robot set and the method)"
    )


def train_command(
    config: TrainConfig,
    data_dir: str | Path,
    robots_file: str | Path,
    out: str | Path,
    threads: int | None = None,
    recipe: str = "defaults",
) -> str:
    """The `corr-transfer train` command line (shell-quoted) that trains exactly `config` from the bags in
    data_dir: a fixed recipe with every setting that differs from the defaults as a flag."""
    parts = [
        "corr-transfer",
        "train",
        str(data_dir),
        "--robots",
        str(robots_file),
        "--out",
        str(out),
        "--recipe",
        recipe,
        *settings.flags_for(settings.changed(config), TrainConfig),
    ]
    if threads is not None:
        parts += ["--threads", str(threads)]
    return shlex.join(parts)
