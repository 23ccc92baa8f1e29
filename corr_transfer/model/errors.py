"""The model's errors a user can cause (a bad model file or checkpoint, a device this machine lacks,
observations a model cannot condition on), kept free of torch so that the CLI can name them without
importing it. Each subclasses ValueError; the modules that raise them re-export them."""

from __future__ import annotations


class ModelFileError(ValueError):
    """A model file is missing, damaged, not a model, or for another robot set."""


class TrainingCheckpointError(ValueError):
    """A training checkpoint is damaged, not a checkpoint, or of another format version."""


class DeviceError(ValueError):
    """The device asked for is not one this machine's torch can use."""


class ConditioningError(ValueError):
    """Observations cannot condition the model (unknown robot, wrong shape, non-finite)."""


class HeadError(ValueError):
    """The linear-Gaussian head cannot be fitted or conditioned as asked (too few demonstrations, bad
    observations)."""
