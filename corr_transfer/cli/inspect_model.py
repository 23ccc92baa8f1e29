"""`corr-transfer inspect`: what a model file holds (robots, resolved settings, search record)."""

from __future__ import annotations

import argparse
import json

from corr_transfer import settings
from corr_transfer.cli.search_summary import search_summary
from corr_transfer.model.config import TrainConfig
from corr_transfer.model.model_file import read_metadata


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
