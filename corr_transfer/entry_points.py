"""The console scripts (setup.py): pin the CPU kernels, then run the command.

corr_transfer.kernels.pin_cpu_kernels must run before numpy or torch load, and importing a
library should not change the process, so no module of corr_transfer does it on import: these
functions do it first thing, then import the command's module and run its main.
"""

from __future__ import annotations

import importlib

from corr_transfer.kernels import pin_cpu_kernels


def _run(module: str) -> int | None:
    pin_cpu_kernels()
    return importlib.import_module(module).main()


def corr_transfer() -> int | None:
    return _run("corr_transfer.cli.main")


def recorder_node() -> int | None:
    return _run("corr_transfer.nodes.recorder_node")


def trainer_node() -> int | None:
    return _run("corr_transfer.nodes.trainer_node")


def transfer_node() -> int | None:
    return _run("corr_transfer.nodes.transfer_node")


def bridge_node() -> int | None:
    return _run("corr_transfer.nodes.bridge_node")
