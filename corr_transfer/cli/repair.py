"""`corr-transfer repair`: make crashed recordings readable."""

from __future__ import annotations

import argparse
import sys


def cmd_repair(args: argparse.Namespace) -> int:
    """Make crashed recordings readable (corr_transfer/data/repair.py): 0 when every bag is readable."""
    from corr_transfer.data.repair import repair

    outcomes = [o for path in args.bag for o in repair(path, force=args.force)]
    for outcome in outcomes:
        print(f"{outcome.status}: {outcome.text}", file=sys.stdout if outcome.ok else sys.stderr)
    return 0 if all(o.ok for o in outcomes) else 1
