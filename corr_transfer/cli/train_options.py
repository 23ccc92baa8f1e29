"""`corr-transfer train`'s training options: one table from flags to TrainConfig fields.

The same table parses a command line into a TrainConfig and writes a TrainConfig back
as the command line that trains it, so the demo can print, for each of its trainings,
the command that trains the same model from a user's bags.
"""

from __future__ import annotations

import argparse
import shlex
from collections.abc import Callable
from dataclasses import dataclass, fields
from pathlib import Path

from corr_transfer.model.methods import METHODS
from corr_transfer.model.network import AGGREGATIONS
from corr_transfer.model.normalization import NORMALIZATIONS
from corr_transfer.model.training import TrainConfig

_DEFAULTS = TrainConfig()


def parse_layers(text: str) -> tuple[int, ...]:
    """'64,64,16' -> (64, 64, 16): hidden layer sizes, each at least 1."""
    try:
        sizes = tuple(int(part) for part in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}' is not a comma-separated list of layer sizes (e.g. 64,64,16)"
                                         ) from None
    if not sizes or min(sizes) < 1:
        raise argparse.ArgumentTypeError(f"'{text}': every layer size must be at least 1")
    return sizes


def _layers_text(sizes: tuple[int, ...]) -> str:
    return ",".join(str(size) for size in sizes)


@dataclass(frozen=True)
class TrainOption:
    flag: str
    field: str
    help: str
    type: Callable | None = None  # None: a --flag/--no-flag switch
    choices: tuple[str, ...] | None = None
    metavar: str | None = None
    text: Callable[[object], str] = str  # a value as it is written on the command line


OPTIONS = (
    TrainOption("--steps", "steps", "training steps", int, metavar="N"),
    TrainOption("--seed", "seed", "random seed", int, metavar="S"),
    TrainOption("--method", "method", "blend: the paper's convex combination; binary: p one-hot; acnmp: separate "
                "latents with an alignment loss", str, METHODS),
    TrainOption("--acnmp-lambda", "acnmp_lambda", "weight of the latent alignment loss (acnmp only)", float,
                metavar="LAMBDA"),
    TrainOption("--normalization", "normalization",
                "state: each dimension's mean and std; task: deviations from the mean demonstration, scaled by the "
                "spread between demonstrations (better when tasks differ by little against a large shared motion, "
                "as in experiment B); centred: deviations from the mean demonstration at each dimension's overall "
                "scale (experiment A)", str, NORMALIZATIONS),
    TrainOption("--mixup", "mixup", "share of training samples that mix paired demonstrations (0: none)", float,
                metavar="SHARE"),
    TrainOption("--mixup-neighbours", "mixup_neighbours", "mix each demonstration only with its K nearest (0: with "
                "any)", int, metavar="K"),
    TrainOption("--mse-warmup", "mse_warmup", "first steps fit the means by squared error before the Gaussian "
                "likelihood (0: likelihood from the start; at least --steps: squared error throughout, as "
                "experiment A)", int, metavar="STEPS"),
    TrainOption("--isolate-std", "isolate_std", "while the means fit by squared error, train the standard "
                "deviations by their likelihood on their own output weights only, so it cannot pull the means "
                "(experiment A)"),
    TrainOption("--aggregation", "aggregation", "how each encoder pools its observations: mean (the paper's) or "
                "weighted (by a learned score per observation; better in experiment B)", str, AGGREGATIONS),
    TrainOption("--phase-features", "phase_features", "give the decoders sin and cos of the phase at F "
                "frequencies besides the phase (0: the phase alone, the paper's; better in experiment C)", int,
                metavar="F"),
    TrainOption("--linear-paths", "linear_paths", "a linear path beside each encoder and decoder, its weights "
                "varying with the phase over K bumps, so that the network can represent the linear regression a "
                "ProMP makes (0: none, the paper's; better in experiment A)", int, metavar="K"),
    TrainOption("--encoder-layers", "encoder_layers", "each encoder's layer sizes, the last being the latent's; "
                "the default is the paper's", parse_layers, metavar="N,N,...", text=_layers_text),
    TrainOption("--decoder-layers", "decoder_layers", "each decoder's hidden layer sizes; the default is the paper's",
                parse_layers, metavar="N,N,...", text=_layers_text),
    TrainOption("--batch-size", "batch_size", "demonstrations (or mixtures) per gradient step", int, metavar="N"),
    TrainOption("--learning-rate", "learning_rate", "Adam's learning rate", float, metavar="LR"),
    TrainOption("--lr-decay", "lr_decay", "lower the learning rate to 0 by a half cosine over this final share of "
                "the steps (0: constant; the demo uses 0.15-0.25)", float, metavar="SHARE"),
    TrainOption("--validation-fraction", "validation_fraction", "share of demonstrations held out to choose the "
                "step kept (0: train on all and keep the last step)", float, metavar="SHARE"),
    TrainOption("--eval-every", "eval_every", "steps between evaluations on the held-out demonstrations (and "
                "checkpoints)", int, metavar="N"),
    TrainOption("--refit", "refit", "after choosing the step count on held-out data, retrain on all "
                "demonstrations"),
)
_FIELDS = {f.name for f in fields(TrainConfig)}
assert all(option.field in _FIELDS for option in OPTIONS), "a train option names no TrainConfig field"


def _default_text(option: TrainOption) -> str:
    return option.text(getattr(_DEFAULTS, option.field))


def add_train_options(parser: argparse.ArgumentParser) -> None:
    for option in OPTIONS:
        helptext = f"{option.help} (default: {_default_text(option)})"
        if option.type is None:
            parser.add_argument(option.flag, dest=option.field, action=argparse.BooleanOptionalAction,
                                default=getattr(_DEFAULTS, option.field), help=helptext)
        else:
            parser.add_argument(option.flag, dest=option.field, type=option.type, choices=option.choices,
                                metavar=option.metavar, default=getattr(_DEFAULTS, option.field), help=helptext)


def parameter_default(option: TrainOption) -> bool | int | float | str | list[int]:
    """The option's default as a ROS parameter value (trainer_node): layer sizes as a list of ints."""
    value = getattr(_DEFAULTS, option.field)
    return list(value) if isinstance(value, tuple) else value


def field_value(option: TrainOption, value: object) -> object:
    """A ROS parameter's value as the option's TrainConfig field: layer sizes as a tuple. (rclpy has
    already refused a value of another type than the default's, naming the parameter.)"""
    if isinstance(getattr(_DEFAULTS, option.field), tuple):
        return tuple(int(v) for v in value)
    return value


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    """The TrainConfig a parsed command line asks for; unchecked (TrainConfig.check says what is wrong)."""
    return TrainConfig(**{option.field: getattr(args, option.field) for option in OPTIONS})


def train_flags(config: TrainConfig) -> list[str]:
    """The options that make `corr-transfer train` use `config` (those at their default are left out).

    Raises ValueError for a setting the command line cannot express (such as eval_every), so a
    printed command is never silently a different training.
    """
    changed = {f.name for f in fields(TrainConfig) if getattr(config, f.name) != getattr(_DEFAULTS, f.name)}
    if missing := sorted(changed - {option.field for option in OPTIONS}):
        raise ValueError("corr-transfer train has no option for "
                         + ", ".join(f"{name} (= {getattr(config, name)})" for name in missing))
    flags: list[str] = []
    for option in OPTIONS:
        if option.field not in changed:
            continue
        value = getattr(config, option.field)
        if option.type is None:
            flags.append(option.flag if value else "--no-" + option.flag[2:])
        else:
            flags += [option.flag, option.text(value)]
    return flags


def train_command(config: TrainConfig, data_dir: str | Path, robots_file: str | Path, out: str | Path,
                  threads: int | None = None) -> str:
    """The `corr-transfer train` command line (shell-quoted) that trains `config` on the bags in data_dir."""
    parts = ["corr-transfer", "train", str(data_dir), "--robots", str(robots_file), "--out", str(out),
             *train_flags(config)]
    if threads is not None:
        parts += ["--threads", str(threads)]
    return shlex.join(parts)
