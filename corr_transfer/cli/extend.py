"""`corr-transfer extend`: add a robot to a trained model (model/extend.py)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from corr_transfer.cli.errors import CliError
from corr_transfer.model.model_file import read_metadata
from corr_transfer.robots import load_robot_set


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
