"""`corr-transfer demo`: the subcommand's flags and what it runs.

The CLI finds it through the entry-point group `corr_transfer.commands` (setup.py), so the CLI and
the demo, two adapters over the core, never import each other.
"""

from __future__ import annotations

import argparse


def add_to(subparsers: argparse._SubParsersAction) -> None:
    """Add the `demo` subcommand to the `corr-transfer` parser's subcommands."""
    demo = subparsers.add_parser(
        "demo", help="the main job on the embedded default: build data, train, transfer, score"
    )
    demo.add_argument("--quick", action="store_true", help="a short run (CI): fewer steps and test cases")
    demo.add_argument("--out", default="corr_transfer_report", help="report folder (default: %(default)s)")
    demo.add_argument("--cache", default=None, help="dataset cache folder (default: ~/.cache/corr_transfer)")
    demo.add_argument("--seed", type=int, default=None, help="training seed (default: 0)")
    demo.add_argument(
        "--seeds",
        default=None,
        metavar="0,1,2",
        help="run every section once per seed; the report gives each goal per seed",
    )
    demo.add_argument("--steps", type=int, default=None, help="training steps per model (default: by mode)")
    demo.add_argument(
        "--experiments", default=None, metavar="A,B,C,external", help="which sections to run (default: all; --quick: C)"
    )
    demo.add_argument("--no-progress", action="store_true", help="no progress bars")
    demo.add_argument(
        "--jobs",
        type=int,
        default=None,
        help="sections run in this many worker processes (default: one per CPU; 1: in this process)",
    )
    demo.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from corr_transfer.demo import run_demo

    return run_demo(args)
