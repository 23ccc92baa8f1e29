"""`corr-transfer train`: fit a model on a folder of demonstration bags (a fixed recipe or a settings search)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from corr_transfer import settings
from corr_transfer.cli.errors import CliError
from corr_transfer.cli.search_summary import search_summary
from corr_transfer.model import presets
from corr_transfer.model.config import SearchConfig, TrainConfig
from corr_transfer.robots import load_robot_set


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
