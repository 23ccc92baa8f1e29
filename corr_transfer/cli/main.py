"""The `corr-transfer` command: demo, train, transfer, inspect, repair (spellings are a contract: docs/design.md).

Over 400 lines because it holds one argparse parser for all subcommands; each subcommand's work is in
the core, called from a short handler here.

Torch and the bag readers load inside the handlers, after the arguments and files are checked: a typo or
a missing file is answered in a fraction of a second, not after torch's import (test_cli checks that
these checks import neither).
"""

from __future__ import annotations

import argparse
import functools
import importlib.metadata
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from corr_transfer import settings
from corr_transfer.data.conditioning import nearest_indices, parse_names, parse_phases, parse_weights
from corr_transfer.model import presets
from corr_transfer.model.choices import DEVICES
from corr_transfer.model.config import SearchConfig, TrainConfig
from corr_transfer.model.model_file import read_metadata
from corr_transfer.model.transfer_settings import TransferParameters
from corr_transfer.robots import load_robot_set

COMMAND_GROUP = "corr_transfer.commands"
# Errors a user can cause; they get one line and exit status 2, never a traceback. Every such error of
# the core subclasses ValueError (SettingsError, DeviceError, RobotSetError, DatasetError, BagError,
# DemonstrationError, ModelFileError, ConditioningError, ...), so naming it imports none of their modules.
USER_ERRORS = (ValueError, FileNotFoundError, FileExistsError)


class CliError(Exception):
    pass


def loss_curve_path(model_path: Path) -> Path:
    return model_path.with_name(model_path.stem + ".loss.png")


def resolve_settings(args: argparse.Namespace) -> tuple[dict, TrainConfig | None, SearchConfig]:
    """(the training settings the user fixed, the config of a fixed recipe or None for auto, the search's
    settings): defaults < recipe < --config FILE < flags and --set, checked before any data is read."""
    from_file = settings.read_yaml(args.config, TrainConfig, SearchConfig) if args.config else {}
    flags = {**settings.given_flags(args, TrainConfig), **settings.given_flags(args, SearchConfig)}
    assigned = settings.parse_assignments(args.set or [], TrainConfig, SearchConfig)
    return presets.resolve_settings(args.recipe, from_file, flags, assigned)


def cmd_train(args: argparse.Namespace) -> int:
    if args.threads is not None and args.threads < 1:
        raise CliError(f"--threads must be at least 1, got {args.threads}")
    fixed, config, search = resolve_settings(args)
    resolved = config or settings.build(TrainConfig, fixed)
    robots = load_robot_set(args.robots)
    out = Path(args.out)
    if out.is_dir():
        raise CliError(f"--out {out} is a folder; give a model file path (e.g. model.safetensors)")
    from corr_transfer.data.dataset import dataset_digest, read_dataset

    demos = read_dataset(args.data_dir, robots)  # its errors too come before torch's import
    import torch

    from corr_transfer.model.checkpoint import (
        TrainingCheckpointError,
        remove_stale_temporaries,
        remove_training_state,
        save_model,
        training_checkpoint_path,
    )
    from corr_transfer.model.device import resolve_device
    from corr_transfer.model.search import search_and_train
    from corr_transfer.model.training import CheckpointMismatch, constant_dimensions_note, resume_point, train
    from corr_transfer.plots import plot_training

    if args.threads is not None:
        torch.set_num_threads(args.threads)
    resolve_device(resolved.device)
    method = resolved.method
    how = (
        f"recipe {args.recipe}"
        if config
        else (
            f"settings chosen by {search.folds}-fold cross-validation (budget {search.search_budget:g} s, "
            f"at most {search.search_trials} trials)"
        )
    )
    print(
        f"training '{method}' on {len(demos)} paired demonstrations of {len(robots)} robots "
        f"({', '.join(robots.names)}) from {args.data_dir}, {how}",
        file=sys.stderr,
    )
    digest = dataset_digest(demos, robots)
    ckpt = training_checkpoint_path(out)
    for stale in remove_stale_temporaries(out):
        print(f"removed {stale}, left by an interrupted run", file=sys.stderr)
    if args.resume and config is not None:
        try:
            point = resume_point(ckpt, config, robots, digest)
        except (CheckpointMismatch, TrainingCheckpointError) as exc:
            raise CliError(f"{exc}; --no-resume starts afresh (replacing it)") from None
        if point is not None:
            print(f"resuming from the checkpoint at {point['stage']} step {point['step']} ({ckpt})", file=sys.stderr)
    elif ckpt.exists() and not args.resume:
        print(f"starting afresh (--no-resume): replacing the checkpoint {ckpt}", file=sys.stderr)
    try:
        if config is None:
            result = search_and_train(
                demos,
                robots,
                search,
                fixed,
                progress=not args.quiet,
                data_digest=digest,
                checkpoint=ckpt,
                resume=args.resume,
            )
        else:
            result = train(
                demos, robots, config, progress=not args.quiet, data_digest=digest, checkpoint=ckpt, resume=args.resume
            )
    except CheckpointMismatch as exc:
        raise CliError(f"{exc}; --no-resume starts afresh (replacing it)") from None
    except KeyboardInterrupt:
        if ckpt.exists():
            print(f"checkpoint kept in {ckpt}: the same command resumes from it", file=sys.stderr)
        raise
    save_model(result.model, out)
    remove_training_state(ckpt)  # after the model is in place, so a kill in between can still resume
    curve = plot_training(result.history, loss_curve_path(out), title=f"{method}: {out.name}")
    s = result.summary
    held = f"{s['held_out_error']:.4g}" if s["held_out_error"] is not None else "n/a"
    print(
        f"model      {out}\n"
        f"loss curve {curve}\n"
        f"method     {s['method']}, {s['steps_run']} steps in {s['seconds']:.1f} s, "
        f"final loss {s['final_loss']:.4g}\n"
        f"held-out   transfer error {held}\n"
        f"kept       {s['selection']}"
    )
    if "search" in s:
        print("search     " + search_summary(s["search"]).replace("\n", "\n           "))
    if note := constant_dimensions_note(s):
        print(f"constant   {note}")
    return 0


def search_summary(record: dict, every_trial: bool = False) -> str:
    """A few lines on a search record: trials run, the winner and its settings (and each trial)."""
    states = [t["state"] for t in record["trials"]]
    counts = ", ".join(f"{states.count(s)} {s.lower()}" for s in sorted(set(states)))
    winner = record["winner"]
    choice = record.get("choice")  # records written before the closed-form heads have none
    lines = [
        f"{len(states)} trials ({counts}) in {record['seconds']:.0f} s of a {record['budget_s']:g} s budget, "
        f"{record['folds']}-fold; study {record['study']}" + (f" in {record['storage']}" if record["storage"] else ""),
    ]
    if choice:
        lines.append(
            f"chose {choice['chosen']} ({choice['rule']}): "
            + ", ".join(f"{k} {v:.4g}" for k, v in sorted(choice["scores"].items(), key=lambda kv: kv[1]))
        )
    if choice and (loo := choice.get("loo")):  # records written before the closed forms' leave-one-out have none
        lines.append(
            "leave-one-out: "
            + ", ".join(f"{k} {v:.4g}" for k, v in sorted(loo["scores"].items(), key=lambda kv: kv[1]))
            + f" (the mix's weight on the head {loo['weight']:g})"
        )
    lines += [
        f"winner: trial {winner['number']}"
        + (f" (preset {winner['preset']})" if winner.get("preset") else "")
        + f", score {winner['score']:.4g}, stopped at step {winner['best_step']}",
        "its settings: "
        + (", ".join(f"{k}={v}" for k, v in sorted((winner["settings"] or {}).items())) or "the defaults"),
    ]
    if confirmation := record.get("confirmation"):
        scored = "; ".join(
            f"trial {e['number']} {e['first']:.4g} / {e['second']:.4g} -> {e['combined']:.4g}"
            for e in confirmation["trials"]
        )
        chosen = next(e for e in confirmation["trials"] if e["number"] == confirmation["winner"])
        lines.append(
            f"second split (first / second -> mean): {scored}; the winner refits to step {chosen['best_step']}"
        )
    if every_trial:
        lines.append(f"{'trial':>5}  {'state':<8} {'score':>9} {'seconds':>7}  preset / settings")
        for t in record["trials"]:
            score = f"{t['score']:.4g}" if t["score"] is not None else "-"
            what = t.get("preset") or ", ".join(f"{k}={v}" for k, v in sorted((t.get("settings") or {}).items()))
            lines.append(f"{t['number']:>5}  {t['state']:<8} {score:>9} {t.get('seconds') or 0:>7}  {what}")
    return "\n".join(lines)


def cmd_inspect(args: argparse.Namespace) -> int:
    meta = read_metadata(args.model)
    if args.json:
        print(json.dumps(meta, indent=2, default=str))
        return 0
    info = meta.get("info", {})
    robots = meta["robots"]["robots"]
    print(
        f"model       {args.model}\n"
        f"method      {meta['method']}\n"
        f"robots      " + ", ".join(f"{r['name']} ({r['kind']})" for r in robots) + "\n"
        "durations   " + ", ".join(f"{k} {v:.2f} s" for k, v in meta["durations"].items())
    )
    if head := meta.get("head"):
        role = "the network adds its residual" if head.get("role") == "residual" else "the network is not used"
        print(f"predictor   {info.get('head') or head.get('kind')}; {role}")
        for added in (head.get("settings") or {}).get("added") or []:  # robots added by `extend`
            print(
                f"added       {added['robot']}: its weights regressed on the head's common latent given "
                f"{', '.join(added.get('selection', {}).get('paired_with') or [])} (ridge {added['ridge']:.3g} by "
                f"leave-one-out, std scale {added['std_scale']:.3g})"
            )
    if info:
        print(
            f"trained     {info.get('steps_run')} steps in {info.get('seconds', 0):.1f} s on "
            f"{len(info.get('train_demos') or [])} demonstrations; {info.get('selection')}"
        )
    hyper = meta.get("hyperparameters", {})
    print("settings    (resolved; * differs from the defaults)")
    defaults = settings.record(TrainConfig())
    for name, value in hyper.items():
        mark = "*" if defaults.get(name, value) != value else " "
        print(f"  {mark} {name:<26} {value}")
    if "search" in info:
        print("search      " + search_summary(info["search"], every_trial=True).replace("\n", "\n            "))
    return 0


def cmd_transfer(args: argparse.Namespace) -> int:
    expected = load_robot_set(args.robots) if args.robots else None
    names = [r["name"] for r in read_metadata(args.model[0])["robots"]["robots"]]
    for path in args.model[1:]:
        read_metadata(path)  # missing or foreign files are refused here, before torch loads
    sources = parse_names(args.source)
    for name in sources:
        if name not in names:
            raise CliError(f"unknown source robot '{name}' (model has {', '.join(names)})")
    if len(sources) == len(names):
        raise CliError(f"--source names every robot of the model ({', '.join(sources)}): none is left to generate")
    weights = parse_weights(args.source_weights)
    bag = Path(args.bag)
    if not (bag / "metadata.yaml").is_file():
        raise CliError(f"--bag {bag}: not a rosbag2 bag folder (no metadata.yaml)")
    wanted = parse_phases(args.condition_phases)
    from corr_transfer.data.bag_writer import STD_NODE, std_topic
    from corr_transfer.data.dataset import DatasetError, read_robot
    from corr_transfer.data.limits import check_trajectories
    from corr_transfer.data.trajectory import write_commands_bag
    from corr_transfer.model.correspondence import blend_text, check_weights, generate_from
    from corr_transfer.model.ensemble import load_models

    if weights is not None:
        check_weights(weights, sources, "--weights")
    model = load_models(args.model, expected, device=args.device)
    recordings, observations = {}, {}
    for name in sources:  # each source's phase runs from its own first to its last message
        try:
            recordings[name] = recording = read_robot(bag, model.robots[name]).trajectory
        except DatasetError as exc:
            raise CliError(f"{exc}") from None
        idx = nearest_indices(recording.phases, wanted)
        observations[name] = (recording.phases[idx], recording.states[idx])
    blend = weights if len(sources) > 1 else None  # one source: p = 1
    generated = generate_from(model, observations, points=args.points, weights=blend)
    # The same check transfer_node makes before publishing: what goes into the bag may be executed.
    checks = check_trajectories(model.robots, generated, args.limit_policy)
    trajectories = {name: c.trajectory for name, c in checks.items() if c.trajectory is not None}
    if not trajectories:
        raise CliError(
            "every generated trajectory was refused: " + "; ".join(f"{name} {c.note}" for name, c in checks.items())
        )
    out = Path(args.out)
    start = min(float(r.stamps[0]) for r in recordings.values())
    # Each command with its std on the topic transfer_node publishes it on, so offline users get it too.
    write_commands_bag(out, model.robots, trajectories, start, overwrite=args.force, std_node=STD_NODE)
    for name, check in checks.items():
        target, traj = model.robots[name], check.trajectory
        if traj is not None:
            print(
                f"{name:>12}: {len(traj.times)} points over {traj.duration:.2f} s on {target.command_topic} "
                f"({target.command_type}), mean std {float(np.mean(traj.std)):.3g} on {std_topic(name)}"
            )
        if check.note:
            print(f"{name:>12}: {check.note}", file=sys.stderr)
    used = " and ".join(f"{len(observations[n][0])} of {len(recordings[n].phases)} '{n}'" for n in sources)
    shares = f" ({blend_text(observations, blend, '--weights')})" if len(sources) > 1 else ""
    print(f"conditioned on {used} messages{shares}; wrote {out}")
    return 0


def cmd_extend(args: argparse.Namespace) -> int:
    out = Path(args.out)
    if out.exists() and not args.force:
        raise CliError(f"--out {out} exists (give --force to overwrite it)")
    read_metadata(args.model)  # a missing or foreign file is refused before torch loads
    paired = load_robot_set(args.robots)
    from corr_transfer.data.dataset import read_dataset
    from corr_transfer.model.checkpoint import load_model, save_model
    from corr_transfer.model.extend import extend_config, extend_model

    model = load_model(args.model)
    changes = {k: v for k, v in (("steps", args.steps), ("seed", args.seed)) if v is not None}
    config = extend_config(model, changes, {"device": args.device})
    demos = read_dataset(args.bags, paired)
    how = (
        "its weights regressed on the head's common latent, the head's old robots kept as they are"
        if model.head is not None
        else "the model's weights stay frozen"
    )
    print(
        f"adding '{args.robot}' to {args.model} ({', '.join(model.robots.names)}) from {len(demos)} demonstrations "
        f"pairing it with {', '.join(n for n in paired.names if n != args.robot)}; {how}",
        file=sys.stderr,
    )
    result = extend_model(model, demos, paired, args.robot, config, progress=not args.quiet)
    save_model(result.model, out)
    print(f"wrote {out}: robots {', '.join(result.model.robots.names)}; {result.summary['selection']}", file=sys.stderr)
    return 0


def cmd_repair(args: argparse.Namespace) -> int:
    """Make crashed recordings readable (corr_transfer/data/repair.py): 0 when every bag is readable."""
    from corr_transfer.data.repair import repair

    outcomes = [o for path in args.bag for o in repair(path, force=args.force)]
    for outcome in outcomes:
        print(f"{outcome.status}: {outcome.text}", file=sys.stdout if outcome.ok else sys.stderr)
    return 0 if all(o.ok for o in outcomes) else 1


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


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    start = time.perf_counter()
    try:
        code = args.func(args)
    except (CliError, *USER_ERRORS) as exc:
        print(f"corr-transfer {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"corr-transfer {args.command}: interrupted", file=sys.stderr)
        return 130
    if args.command not in ("demo", "inspect"):
        print(f"done in {time.perf_counter() - start:.1f} s", file=sys.stderr)
    return code


if __name__ == "__main__":
    sys.exit(main())
