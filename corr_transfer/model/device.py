"""Where training and inference run: `auto` (CUDA when torch sees a GPU, else the CPU), `cpu` or `cuda`.

Data stay on the CPU and are drawn there from the training's seeded generator, so a training draws
the same batches on any device and its results differ only by the device's float rounding; model
files hold CPU tensors, whichever device trained them.
"""

from __future__ import annotations

import torch

from corr_transfer.model.choices import DEVICES
from corr_transfer.model.errors import DeviceError


def resolve_device(name: str) -> torch.device:
    """The torch device for `name` (one of DEVICES); a clear error for CUDA where torch has none."""
    if name not in DEVICES:
        raise DeviceError(f"unknown device '{name}' (choose from {', '.join(DEVICES)})")
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        built = f"built with CUDA {torch.version.cuda}" if torch.version.cuda else "a CPU-only build"
        raise DeviceError(
            f"device 'cuda' was asked for, but torch {torch.__version__} ({built}) sees no CUDA device "
            "(use --device auto or cpu)"
        )
    return torch.device(name)


def device_of(module: torch.nn.Module) -> torch.device:
    """The device a module's parameters are on (the CPU for a module without any)."""
    for parameter in module.parameters():
        return parameter.device
    return torch.device("cpu")
