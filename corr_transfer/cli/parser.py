"""The argparse parser of `corr-transfer`: every subcommand's flags, each bound to its handler (cli/*.py),
and the subcommands other packages add through the entry-point group COMMAND_GROUP."""

from __future__ import annotations

import argparse
import functools
import importlib.metadata
from typing import Any

from corr_transfer import settings
from corr_transfer.cli.extend import cmd_extend
from corr_transfer.cli.inspect_model import cmd_inspect
from corr_transfer.cli.repair import cmd_repair
from corr_transfer.cli.train import cmd_train
from corr_transfer.cli.transfer import cmd_transfer
from corr_transfer.model.choices import DEVICES
from corr_transfer.model.config import SearchConfig, TrainConfig
from corr_transfer.model.transfer_settings import TransferParameters

COMMAND_GROUP = "corr_transfer.commands"


def add_plugin_commands(sub: argparse._SubParsersAction) -> None:
    """Subcommands other packages register under the entry-point group COMMAND_GROUP (setup.py: the demo's),
    each a function that adds its parser; found through the installed metadata, so the CLI imports none of
    them. A package installed twice (pip's editable install and colcon's) lists its commands twice: once each."""
    found = {ep.name: ep for ep in importlib.metadata.entry_points(group=COMMAND_GROUP)}
    for name in sorted(found):
        found[name].load()(sub)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="corr-transfer",
        description=(
            "Learn correspondences between robots of different bodies from paired demonstrations "
            "and transfer new tasks between them (Aktas et al., RA-L 2024)."
        ),
    )
    sub = parser.add_subparsers(dest="command", required=True)

    add_plugin_commands(sub)

    tr = sub.add_parser("train", help="fit a model on a folder of MCAP demonstration bags")
    tr.add_argument("data_dir", metavar="DATA_DIR")
    tr.add_argument("--robots", required=True, metavar="ROBOTS.yaml", help="robot-set file")
    tr.add_argument("--out", required=True, metavar="MODEL", help="model file to write (.safetensors)")
    tr.add_argument(
        "--recipe",
        default="auto",
        metavar="auto|NAME|FILE",
        help="auto: choose the settings by cross-validation over the demonstrations (those you set "
        "are kept); NAME: a preset of config/train/ (defaults, paper, ...); FILE: a YAML preset "
        "(default: %(default)s)",
    )
    tr.add_argument(
        "--config",
        default=None,
        metavar="FILE",
        help="YAML file of settings (training and search); overrides the recipe, flags override it",
    )
    tr.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="one setting, as in a --config file (repeatable); overrides --config",
    )
    settings.add_flags(
        tr.add_argument_group("training settings (docs/cli.md; a given one is not searched)"), TrainConfig
    )
    settings.add_flags(tr.add_argument_group("settings search (--recipe auto)"), SearchConfig)
    tr.add_argument(
        "--resume",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="continue from the checkpoint MODEL.training that an interrupted run left (it must be "
        "for the same settings and data); --no-resume starts afresh (default: %(default)s)",
    )
    tr.add_argument(
        "--threads",
        type=int,
        default=None,
        metavar="N",
        help="torch CPU threads (default: torch's own choice); the thread count changes the last "
        "bits of the sums, so the same model needs the same count",
    )
    tr.add_argument("--quiet", action="store_true", help="no progress bar")
    tr.set_defaults(func=cmd_train)

    tf = sub.add_parser(
        "transfer", help="generate every other robot's trajectory from a bag of a source robot (or of several)"
    )
    tf.add_argument(
        "model",
        metavar="MODEL",
        nargs="+",
        help="model file; several (e.g. one per training seed): their average (model/ensemble.py)",
    )
    tf.add_argument(
        "--source",
        required=True,
        metavar="NAME[,NAME...]",
        help="the robot observed in BAG; several, comma-separated: their latents blend (--weights) and every "
        "other robot is generated",
    )
    mirrored = functools.partial(mirror_flag, tf)  # a flag that sets what a transfer_node parameter does
    mirrored(
        "--weights",
        "source_weights",
        metavar="NAME=W,...",
        help="blend weights of several sources, one positive number each (normalised to sum 1); empty: each "
        "source's share of the messages conditioned on",
    )
    tf.add_argument("--bag", required=True, metavar="BAG")
    mirrored("--times", "condition_phases", metavar="T1,T2,...")
    tf.add_argument(
        "--out",
        required=True,
        metavar="OUT_BAG",
        help="the bag written: each generated robot's command on its command_topic, and its standard deviation "
        "on /transfer_node/<robot>/std (std_msgs/Float64MultiArray, as transfer_node publishes them)",
    )
    tf.add_argument(
        "--robots", default=None, metavar="ROBOTS.yaml", help="check that the model was trained on this robot set"
    )
    mirrored("--points", "points", metavar="POINTS", in_range=True)
    mirrored("--limits", "limit_policy")
    mirrored(
        "--device",
        "device",
        help="where inference runs: auto (CUDA when torch sees a GPU, else the CPU), cpu or cuda",
    )
    tf.add_argument("--force", action="store_true", help="overwrite OUT_BAG if it exists")
    tf.set_defaults(func=cmd_transfer)

    ins = sub.add_parser("inspect", help="what a model file holds: robots, resolved settings, search record")
    ins.add_argument("model", metavar="MODEL")
    ins.add_argument("--json", action="store_true", help="the whole metadata record as JSON")
    ins.set_defaults(func=cmd_inspect)

    ext = sub.add_parser(
        "extend",
        help="add a robot to a trained model: train only its encoder and decoder against the frozen common "
        "latent (every existing weight kept bit for bit); a model that predicts with its linear-Gaussian head: "
        "regress the new robot's weights on the head's common latent (old transfers bit-identical)",
    )
    ext.add_argument("model", metavar="MODEL")
    ext.add_argument("--robot", required=True, metavar="NEW", help="the robot to add (a robot of --robots)")
    ext.add_argument(
        "--bags",
        required=True,
        metavar="BAGS",
        help="folder of bags pairing the new robot with at least one of the model's robots",
    )
    ext.add_argument(
        "--robots",
        required=True,
        metavar="ROBOTS.yaml",
        help="robot set of those bags: the new robot and the model's robots it is paired with (defined as in "
        "the model)",
    )
    ext.add_argument("--out", required=True, metavar="MODEL2", help="the extended model file")
    ext.add_argument(
        "--steps", type=int, default=None, help="training steps (default: the model's own; a head model has none)"
    )
    ext.add_argument("--seed", type=int, default=None, help="random seed (default: the model's own)")
    add_device_flag(ext, "training")
    ext.add_argument("--force", action="store_true", help="overwrite MODEL2 if it exists")
    ext.add_argument("--quiet", action="store_true", help="no progress bar")
    ext.set_defaults(func=cmd_extend)

    rep = sub.add_parser(
        "repair",
        help="make crashed recordings readable (like `ros2 bag reindex`): a killed "
        "recorder's .partial bag, or a bag without metadata.yaml or cut short",
    )
    rep.add_argument(
        "bag",
        metavar="BAG",
        nargs="+",
        help="a bag folder, a .partial folder, or a folder of bags (each unfinished or damaged one "
        "in it is repaired; complete ones are left as they are)",
    )
    rep.add_argument(
        "--force",
        action="store_true",
        help="repair a bag under its final name even if its .mcap changed in the last seconds "
        "(by default taken as still being written); never use it on a bag being recorded",
    )
    rep.set_defaults(func=cmd_repair)
    return parser


def add_device_flag(parser: argparse.ArgumentParser, what: str) -> None:
    parser.add_argument(
        "--device",
        choices=DEVICES,
        default="auto",
        help=f"where {what} runs: auto (CUDA when torch sees a GPU, else the CPU), cpu or cuda (default: %(default)s)",
    )


def mirror_flag(parser: argparse.ArgumentParser, flag: str, parameter: str, **options: Any) -> None:
    """A `corr-transfer transfer` flag that sets what transfer_node's `parameter` sets: its default,
    choices, parsing and help come from the parameter's definition (TransferParameters; `options`:
    settings.add_flag's metavar, in_range, or a help of its own where the node's speaks of the node)."""
    spec = settings.spec(TransferParameters, parameter)
    settings.add_flag(parser, spec, flag, default=spec.default, **options)
