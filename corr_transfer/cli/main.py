"""The `corr-transfer` command: demo, train, transfer, inspect, repair (spellings are a contract: docs/design.md).

Torch and the bag readers load inside the handlers, after the arguments and files are checked: a typo or
a missing file is answered in a fraction of a second, not after torch's import (test_cli checks that
these checks import neither).

The parser is built in cli/parser.py; each subcommand's handler is in a module of its own (cli/train.py,
transfer.py, inspect_model.py, extend.py, repair.py), calling the core; `demo` comes from the demo package.
"""

from __future__ import annotations

import sys
import time

from corr_transfer.cli.errors import USER_ERRORS, CliError
from corr_transfer.cli.parser import COMMAND_GROUP, add_device_flag, add_plugin_commands, build_parser, mirror_flag
from corr_transfer.cli.search_summary import search_summary
from corr_transfer.cli.train import loss_curve_path, resolve_settings

# Importers of this module (tests, benchmarks, docs/make_cli_reference.py) also take these from it.
__all__ = [
    "COMMAND_GROUP",
    "USER_ERRORS",
    "CliError",
    "add_device_flag",
    "add_plugin_commands",
    "build_parser",
    "loss_curve_path",
    "main",
    "mirror_flag",
    "resolve_settings",
    "search_summary",
]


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
